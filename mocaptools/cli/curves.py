"""``mocaptools curves``: synthesise and convert weight curves."""

from __future__ import annotations

import click

from .. import io
from ..names import read_mapping
from . import options


@click.group()
def curves() -> None:
    """Synthesise range-of-motion and test takes; convert between curve formats."""


def _synth(kind: str, rig_path: str, output: str, seconds: float, fps: float, seed: int, mesh: str | None) -> None:
    from .. import synth

    if seconds <= 0 or fps <= 0:
        raise click.BadParameter("--seconds and --fps must be positive")
    r = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    make = synth.rom if kind == "rom" else synth.performance
    c = make(r.shape_names, seconds=seconds, fps=fps, seed=seed)
    c.meta["rig"] = r.name
    io.write_curves(c, output, rig=r)
    click.echo(f"wrote {output}: {c.n_frames} frames at {c.fps:g} fps, {c.n_shapes} shapes ({kind}, seed {seed})")


_common = [
    click.argument("rig_path", metavar="RIG", type=click.Path()),
    options.output,
    click.option("--fps", type=float, default=30.0, show_default=True, help="Frame rate."),
    options.seed,
    options.mesh,
]


def _apply(decorators):
    def wrap(f):
        for d in reversed(decorators):
            f = d(f)
        return f

    return wrap


@curves.command("rom")
@_apply(_common)
@click.option("--seconds", type=float, default=100.0, show_default=True, help="Length of the take.")
def rom(rig_path, output, fps, seed, mesh, seconds) -> None:
    """A synthetic range-of-motion take for RIG (paper §4.2): .json, .csv or .glb."""
    _synth("rom", rig_path, output, seconds, fps, seed, mesh)


@curves.command("take")
@_apply(_common)
@click.option("--seconds", type=float, default=20.0, show_default=True, help="Length of the take.")
def take(rig_path, output, fps, seed, mesh, seconds) -> None:
    """A synthetic expressive test performance for RIG (speech, expressions, blinks)."""
    _synth("take", rig_path, output, seconds, fps, seed, mesh)


@curves.command("convert")
@click.argument("source", type=click.Path(dir_okay=False))
@click.argument("target", type=click.Path(dir_okay=False))
@click.option("--rig", "rig_path", type=click.Path(), default=None, help="Rig to embed/conform to (required to write .glb).")
@options.mesh
@options.mapping
@click.option("--fps", type=float, default=None, help="Resample to this frame rate.")
@click.option("--flavour", type=click.Choice(["auto", "livelink", "table"]), default="auto", show_default=True,
              help="CSV flavour when writing .csv.")
def convert(source, target, rig_path, mesh, mapping, fps, flavour) -> None:
    """Convert curves between Live Link Face CSV, glTF animation (.glb/.gltf) and JSON."""
    c = io.read_curves(source)
    mp = read_mapping(mapping) if mapping else None
    r = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {})) if rig_path else None
    if r is not None:
        c = c.conform(r.shape_names, mp, source=source)
    if fps is not None:
        c = c.resample(fps)
    opts = {"rig": r, "mapping": mp}
    if target.lower().endswith(".csv"):
        opts["flavour"] = flavour
    io.check_not_input(target, source, rig_path, mapping)
    io.write_curves(c, target, **opts)
    click.echo(f"wrote {target}: {c.n_frames} frames at {c.fps:g} fps, {c.n_shapes} shapes")
