"""``mocaptools template``: placement sheets for gluing a layout on a face."""

from __future__ import annotations

from pathlib import Path

import click

from .. import io
from . import options


@click.command()
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.argument("layout_arg", metavar="LAYOUT")
@options.output_dir
@options.mesh
def template(rig_path: str, layout_arg: str, output: str, mesh: str | None) -> None:
    """Write LAYOUT's placement template for RIG into a folder.

    LAYOUT is a layout JSON file or the name of an empirical set. The folder
    gets the layout JSON with positions (mm) and distances to the nearest
    landmarks, a glTF with a sphere per marker, front and side PNG sheets and
    a static C3D of the neutral pose (one second at 100 Hz). The old order
    LAYOUT RIG still works this release (with a notice).
    """
    rig_path, layout_arg = options.rig_first("template", rig_path, layout_arg, "LAYOUT")
    from ..layout import Layout
    from ..layout.empirical import names, place
    from ..layout.template import write_template

    rig = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    path = Path(layout_arg)
    if not path.exists() and layout_arg in names():
        lay = place(layout_arg, rig)
        inputs: tuple[str, ...] = (rig_path,)
    else:
        lay = Layout.load(path)
        inputs = (rig_path, layout_arg)
    files = write_template(lay, rig, output, inputs=inputs)
    for f in files.all():
        click.echo(f"wrote {f}")


__all__ = ["template"]
