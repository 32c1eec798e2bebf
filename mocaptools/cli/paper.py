"""``mocaptools paper``: reproduce Figs. 4 to 8 of Reverdy et al. 2015 on given actors."""

from __future__ import annotations

from typing import Any

import click

from ..paper import DEFAULT_COUNTS, QUICK, PaperSettings
from . import options

_COUNTS = ",".join(map(str, DEFAULT_COUNTS))
_QUICK_COUNTS = ",".join(map(str, QUICK["marker_counts"]))

#: Options that take several values after one flag (``--rigs A.glb B.glb``); repeating the flag works too.
VARIADIC = ("--rigs", "--takes", "--rom")


class VariadicCommand(click.Command):
    """A command whose :data:`VARIADIC` options read every following value up to the next option."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        out: list[str] = []
        current: str | None = None
        for arg in args:
            if arg in VARIADIC:
                current = arg
                continue
            if current is not None and not arg.startswith("-"):
                out += [current, arg]
                continue
            if current is not None and out[-2:-1] != [current]:
                out.append(current)  # a flag with no value: let click report it
            current = None
            out.append(arg)
        if current is not None and out[-2:-1] != [current]:
            out.append(current)
        return super().parse_args(ctx, out)


def _numbers(kind: type, what: str):
    def convert(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[Any, ...] | None:
        if value is None:
            return None
        try:
            out = tuple(kind(v) for v in value.replace(" ", "").split(",") if v)
        except ValueError:
            raise click.BadParameter(f"expected comma-separated {what}, got {value!r}") from None
        if not out or any(v < 0 for v in out) or (kind is int and any(v < 1 for v in out)):
            raise click.BadParameter(f"expected comma-separated {what}, got {value!r}")
        return out

    return convert


@click.command(cls=VariadicCommand)
@click.option("--rigs", "rigs", multiple=True, type=click.Path(dir_okay=False),
              help="Actor rigs A B C D ... (same mesh topology), e.g. --rigs A.glb B.glb C.glb D.glb.")
@click.option("--sample", is_flag=True, help="Use 4 sample actors (make_sample_rig seeds 0-3) instead of rig files.")
@options.output_dir
@click.option("--solver", "solvers", multiple=True,
              help="Solver to run (repeat for several; default: every registered solver).")
@click.option("--takes", "takes", multiple=True, type=click.Path(dir_okay=False),
              help="Test take curve files (conformed to each rig); default: synthetic performances.")
@click.option("--rom", "roms", multiple=True, type=click.Path(dir_okay=False),
              help="ROM curve file(s): one for every actor or one per rig; default: a synthetic ROM per actor.")
@click.option("--rom-seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help=f"Length of the synthetic ROMs  [default: {PaperSettings.rom_seconds:g}, {QUICK['rom_seconds']:g} with --quick].")
@click.option("--markers", callback=_numbers(int, "marker counts"), default=None,
              help=f"K-means marker counts  [default: {_COUNTS}; {_QUICK_COUNTS} with --quick].")
@click.option("--jitter-mm", "jitters", callback=_numbers(float, "jitter levels in mm"), default="0,0.1,0.5",
              show_default=True, help="Marker jitter levels (mm, Gaussian per axis).")
@options.seed
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=2, show_default=True, help="Worker processes.")
@click.option("--quick", is_flag=True,
              help=f"CI-sized run: K-means sizes {_QUICK_COUNTS}, {QUICK['rom_seconds']:g} s ROMs, one "
                   f"{QUICK['take_seconds']:g} s synthetic take, GP subsample {QUICK['solver_params']['gp']['n_subsample']}, "
                   f"SOGP capacity {QUICK['solver_params']['sogp']['capacity']}.")
def paper(rigs, sample, output, solvers, takes, roms, rom_seconds, markers, jitters, seed, jobs, quick) -> None:
    """Reproduce the paper's Figs. 4 to 8 and write REPORT_DIR/report.md.

    STAR sets (Fig. 4), per-vertex error heat maps on the first actor
    (Fig. 5), MAN sets (Fig. 6), K-means from one actor vs from the
    other actors combined (Fig. 7, needs 3+ actors: skipped with a note
    otherwise) and STAR vs MAN vs K-means (Fig. 8), for every solver and
    jitter level. Each experiment is stored as it finishes: rerun the same
    command to resume an interrupted run.
    """
    from ..paper import make_inputs, run_paper

    given: dict[str, Any] = {"solvers": tuple(solvers), "jitters_mm": jitters, "seed": seed, "jobs": jobs}
    if markers:
        given["marker_counts"] = markers
    if rom_seconds:
        given["rom_seconds"] = rom_seconds
    settings = (PaperSettings.quick(**given) if quick else PaperSettings(**given)).checked()
    inputs = make_inputs(rigs, roms=roms, takes=takes, sample=sample, settings=settings)
    click.echo(f"paper: {len(inputs.actors)} actors, {len(inputs.takes)} test take(s), solvers "
               f"{', '.join(settings.solvers)}, jitter {', '.join(f'{j:g}' for j in settings.jitters_mm)} mm", err=True)
    with options.Progress("experiments", bar="cells", counts=True) as progress:
        run = run_paper(inputs, output, settings, progress=progress)
    for note in run.notes:
        click.echo(f"note: {note}", err=True)
    verdicts: dict[str, dict[str, int]] = {}
    for f in run.findings:
        verdicts.setdefault(f.key, {}).setdefault(f.verdict, 0)
        verdicts[f.key][f.verdict] += 1
    for key, v in verdicts.items():
        click.echo(f"  {key}: " + ", ".join(f"{n} {k}" for k, n in v.items()))
    failed = run.failed
    if failed:
        click.echo(f"{len(failed)} experiment(s) failed (rerun to retry them), e.g. {failed[0]}", err=True)
    click.echo(f"{run.n_cells} experiments: {run.computed} computed, {run.reused} reused in {run.seconds:.1f} s; "
               f"report: {run.report}")


__all__ = ["paper"]
