"""``mocaptools review``: one HTML page to look at a solved session before it goes to the animators."""

from __future__ import annotations

from pathlib import Path

import click

from .. import io
from ..errors import ReadError, WriteError
from . import options


@click.command("review")
@click.argument("take_path", metavar="TAKE.c3d", type=click.Path())
@click.argument("solved_path", metavar="SOLVED.glb", type=click.Path())
@options.output
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None,
              help="The JSON report of solve --report: per-frame residual, flagged ranges and the summary.")
@click.option("--layout", "layout_path", type=click.Path(dir_okay=False), default=None,
              help="The layout the take was solved with (default: the one in the model the report names); "
                   "without one the markers are drawn beside the face.")
def review(take_path, solved_path, output, report_path, layout_path) -> None:
    """Write a self-contained HTML page playing SOLVED.glb on its rig over the stabilised markers of TAKE.c3d."""
    from ..layout import Layout
    from ..review import build_review, layout_from_report, write_page
    from .solve import read_markers

    out = Path(output)
    if out.suffix.lower() not in (".html", ".htm"):
        raise WriteError(f"{out}: the review page is written as .html")
    inputs = tuple(p for p in (take_path, solved_path, report_path, layout_path) if p)
    io.check_not_input(out, *inputs)
    solved = Path(solved_path)
    if not solved.exists():
        raise ReadError(f"{solved}: no such file")
    if solved.suffix.lower() != ".glb":
        raise ReadError(f"{solved}: the solved animation must be a .glb (as solve -o take.glb writes it)")
    with options.Progress("review") as progress:
        take = read_markers(take_path)
        rig = io.read_rig(solved)
        curves = io.read_curves(solved)
        report = io.read_json(report_path, "solve report") if report_path else None
        layout = Layout.load(layout_path) if layout_path else None
        if layout is None and report is not None:
            layout = layout_from_report(report, Path(report_path))
        progress("frames", 0, 2 * take.n_frames)
        data = build_review(take, rig, curves, layout=layout, report=report,
                            report_path=Path(report_path) if report_path else None, title=Path(take_path).name)
        progress("frames", take.n_frames, 2 * take.n_frames)  # stabilised; then encoded and written
        write_page(data, solved, out, inputs=inputs)
        progress("frames", 2 * take.n_frames, 2 * take.n_frames)
    size = out.stat().st_size / 1e6
    where = "beside the face (no layout)" if data.beside else "over the face"
    click.echo(f"wrote {out}: {data.n_frames} frames at {data.rate:g} Hz, {len(data.labels)} markers {where}, "
               f"{len(data.ranges)} flagged ranges, {size:.1f} MB")


__all__ = ["review"]
