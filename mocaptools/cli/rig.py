"""``mocaptools rig``: inspect and import face rigs."""

from __future__ import annotations

import json

import click
import numpy as np

from .. import io
from . import options


@click.group()
def rig() -> None:
    """Inspect and import face rigs (glTF 2.0, OBJ folders)."""


@rig.command("info")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@options.mesh
@click.option("--threshold-mm", type=float, default=1.0, show_default=True, help="Displacement that counts as moving.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
def info(rig_path: str, mesh: str | None, threshold_mm: float, as_json: bool) -> None:
    """Vertices, triangles, shapes, landmarks, moving vertices, bounding box in mm."""
    r = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    lo, hi = r.bounds() * 1000.0
    moving = r.moving_vertices(threshold_mm / 1000.0)
    facts = {
        "file": rig_path,
        "name": r.name,
        "mesh": r.meta.get("mesh"),
        "vertices": r.n_vertices,
        "triangles": r.n_triangles,
        "shapes": r.n_shapes,
        "landmarks": {k: int(v.size) for k, v in r.landmarks.items()},
        "regions": {k: int(v.size) for k, v in r.regions.items()},
        "moving_vertices": int(moving.size),
        "moving_threshold_mm": threshold_mm,
        "max_motion_mm": float(r.motion_range().max() * 1000.0) if r.n_shapes else 0.0,
        "bbox_min_mm": np.round(lo, 2).tolist(),
        "bbox_max_mm": np.round(hi, 2).tolist(),
        "bbox_size_mm": np.round(hi - lo, 2).tolist(),
        "shape_names": r.shape_names,
    }
    if as_json:
        click.echo(json.dumps(facts, indent=1))
        return
    n_lm = sum(facts["landmarks"].values())
    click.echo(f"rig        {r.name or '-'} ({rig_path})")
    if facts["mesh"] is not None:
        click.echo(f"mesh       {facts['mesh']}")
    click.echo(f"vertices   {r.n_vertices:,}")
    click.echo(f"triangles  {r.n_triangles:,}")
    click.echo(f"shapes     {r.n_shapes}")
    lm_sets = ", ".join(f"{k}: {v}" for k, v in facts["landmarks"].items())
    click.echo(f"landmarks  {n_lm}" + (f" ({lm_sets})" if lm_sets else
                                        " (commands that need them carry them over: see 'rig landmarks')"))
    if facts["regions"]:
        click.echo("regions    " + ", ".join(f"{k}: {v:,}" for k, v in facts["regions"].items()))
    click.echo(f"moving     {moving.size:,} vertices move > {threshold_mm:g} mm (largest motion {facts['max_motion_mm']:.1f} mm)")
    size = facts["bbox_size_mm"]
    click.echo(f"bbox       {size[0]:.1f} x {size[1]:.1f} x {size[2]:.1f} mm "
               f"(min {facts['bbox_min_mm']}, max {facts['bbox_max_mm']})")
    click.echo("shape names " + ", ".join(r.shape_names))


@rig.command("landmarks")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@options.output
@options.mesh
@click.option("--force", is_flag=True, help="Carry landmarks over even when the rig has its own (they are replaced).")
def landmarks(rig_path: str, output: str, mesh: str | None, force: bool) -> None:
    """Carry the sample rig's 68 landmarks and regions over onto RIG (registration), written as a glTF rig.

    The output is the input file with the landmarks and regions in the face
    mesh's extras (every other mesh, the skin and the textures kept).
    Commands that need landmarks do this by themselves; the file saves the
    seconds it takes and lets you check the result.
    """
    from ..io.gltf import write_annotated_rig
    from ..landmarks import LANDMARKS, transfer_landmarks, with_landmarks

    io.check_not_input(output, rig_path)
    r = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    had = LANDMARKS in r.landmarks
    if had and not force:
        click.echo(f"{rig_path}: the rig has its own {LANDMARKS} landmarks; kept (--force replaces them)")
    else:
        r.landmarks.pop(LANDMARKS, None)
        t = transfer_landmarks(r)
        with_landmarks(r, t)
        click.echo(f"carried {LANDMARKS} over from the sample rig: {t.method}, scale {t.scale:.3f}, "
                   f"registered face {t.fit_mm:.2f} mm from the skin on average")
        click.echo("regions    " + ", ".join(f"{k}: {v.size:,}" for k, v in r.regions.items()))
    write_annotated_rig(r, output)
    click.echo(f"wrote {output}")


def _vertex_range(ctx, param, value: str | None):
    if value is None:
        return None
    try:
        a, b = value.split(":")
        start, stop = int(a or 0), int(b)
    except ValueError:
        raise click.BadParameter(f"expected START:STOP, got {value!r}") from None
    if not 0 <= start < stop:
        raise click.BadParameter(f"empty or negative range {value!r}")
    return (start, stop)


@rig.command("import-obj")
@click.argument("folder", type=click.Path(file_okay=False))
@options.output
@click.option("--vertices", callback=_vertex_range, default=None, metavar="START:STOP", help="Keep only this half-open vertex range (e.g. 0:11248).")
@click.option("--neutral", default=None, help="File name of the neutral OBJ (default: the one named *neutral*).")
@click.option("--scale", type=float, default=1.0, show_default=True, help="Metres per OBJ unit (ICT-FaceKit OBJs are in cm: 0.01).")
@click.option("--landmarks", type=click.Path(dir_okay=False), default=None, help="Sidecar JSON with landmark vertex ids.")
def import_obj(folder: str, output: str, vertices, neutral, scale: float, landmarks) -> None:
    """Import a folder of OBJ files (neutral + one per shape) as a glTF rig."""
    from ..io.obj import read_obj_folder

    r = read_obj_folder(folder, vertices=vertices, neutral=neutral, scale=scale, landmarks=landmarks)
    io.write_rig(r, output)
    click.echo(f"wrote {output}: {r.n_vertices:,} vertices, {r.n_triangles:,} triangles, {r.n_shapes} shapes")
