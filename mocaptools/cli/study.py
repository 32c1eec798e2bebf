"""``mocaptools study``: run (or resume) a robustness study from a TOML config."""

from __future__ import annotations

from pathlib import Path

import click

from ..errors import MocapError
from . import options


@click.command()
@click.argument("config", type=click.Path(dir_okay=False))
@options.output_dir
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Parallel worker processes (a [cluster] in the config uses its Dask workers instead).")
@click.option("--resume/--fresh", default=True, show_default=True,
              help="Reuse the finished cells, layouts and models in the output folder, or recompute everything.")
@click.option("--retry-failed", is_flag=True,
              help="On resume, recompute the cells (and layouts, models) that failed before instead of reusing their failure.")
@click.option("--check", is_flag=True, help="Only check the config and print the size of the sweep.")
def study(config: str, output: str, jobs: int, resume: bool, retry_failed: bool, check: bool) -> None:
    """Sweep layouts × marker counts × solvers × noise × actors × takes × seeds; write a report.

    Each cell's result is stored as it finishes; a killed study resumes
    where it stopped. Bad configs are refused before any work starts,
    with the line and the reason. One study at a time per output folder
    (a second is refused at once); exit code 1 when any cell failed.
    """
    from ..study import load_config, run_study
    from ..study.run import refuse_if_locked

    if not check:
        refuse_if_locked(Path(output))  # at once, before the config's rigs are built
    cfg = load_config(config)
    n = len(cfg.cells())
    click.echo(f"study {cfg.name!r}: {n} cells ({len(cfg.methods)} methods × {len(cfg.marker_counts)} marker counts × "
               f"{len(cfg.solvers)} solvers × {len(cfg.noise)} noise conditions × {len(cfg.actors)} actors × "
               f"{len(cfg.takes)} takes × {len(cfg.seeds)} seeds"
               + (f" × {len(cfg.trained_on)} layout sources" if len(cfg.trained_on) > 1 else "")
               + (f" × {len(cfg.model_rigs)} model rigs" if len(cfg.model_rigs) > 1 else "") + ")", err=True)
    if check:
        click.echo("config OK")
        return
    with options.Progress("cells", bar="cells", counts=True) as progress:
        run = run_study(cfg, output, jobs=jobs, fresh=not resume, progress=progress, retry_failed=retry_failed)
    failed = len(run.failed)
    click.echo(f"{run.n_cells} cells: {run.computed} computed, {run.reused} reused"
               + (f", {failed} failed" if failed else "") + f" in {run.seconds:.1f} s; "
               f"report: {run.root / 'report.md'}")
    if failed:
        first = run.failed[0].get("error", "unknown error")
        raise MocapError(f"{output}: {failed} of {run.n_cells} cells failed (first: {first}); "
                         "fix the cause and rerun with --retry-failed")


__all__ = ["study"]
