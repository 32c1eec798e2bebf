"""``mocaptools demo``: the main job end to end on the bundled sample rig.

rig → ROM → layouts (K-means, greedy D-optimal, an empirical set) → placement
template → simulated capture (C3D) → trained solver → solved curves →
evaluation against the truth. Every file lands in the output folder; each
step's result is kept as soon as it is written, so an interrupted demo keeps
what it finished.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from . import options

STEPS = ("rig", "curves", "layouts", "template", "capture", "train", "solve", "evaluate")


@click.command()
@click.option("-o", "--output", "output", type=click.Path(file_okay=False), default="demo-out", show_default=True,
              help="Output folder.")
@click.option("--markers", "n_markers", type=int, default=20, show_default=True, help="Markers per optimised layout.")
@click.option("--rom-seconds", type=float, default=60.0, show_default=True, help="Length of the synthetic ROM.")
@click.option("--take-seconds", type=float, default=20.0, show_default=True, help="Length of the test performance.")
@click.option("--jitter-mm", type=float, default=0.1, show_default=True, help="Marker jitter of the simulated capture.")
@options.seed
def demo(output: str, n_markers: int, rom_seconds: float, take_seconds: float, jitter_mm: float, seed: int) -> None:
    """Run the whole pipeline on the bundled sample rig and write a report."""
    from ..pipeline import run_demo

    out = Path(output)
    summary = run_demo(out, n_markers=n_markers, rom_seconds=rom_seconds, take_seconds=take_seconds,
                       jitter_mm=jitter_mm, seed=seed, echo=click.echo)
    click.echo(f"\nreport: {out / 'report.md'}")
    click.echo(json.dumps(summary["results"], indent=1))
