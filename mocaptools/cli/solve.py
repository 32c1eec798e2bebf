"""``mocaptools train``, ``predict`` and ``evaluate``: models from ROMs, weights from markers, errors.

Markers come from any format :mod:`mocaptools.io` reads markers from: C3D,
or an ``.npz`` of plain arrays (:mod:`mocaptools.io.npzfmt`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from .. import io
from ..errors import ReadError, SolveError, WriteError
from ..markers import MarkerTake
from ..names import read_mapping
from ..solve.model import DEFAULT_SOLVER
from ..solve.params import TYPICAL_NOISE_MM
from ..solve.prior import diagnose_rom
from . import options

GLTF = (".glb", ".gltf")


def _read_rig(path: str, mesh: str | None):
    return io.read_rig(path, **({"mesh": mesh} if mesh else {}))


def _refuse_overwrite(out: Path, inputs) -> None:
    for src in inputs:
        if src and Path(src).exists() and out.exists() and out.resolve() == Path(src).resolve():
            raise WriteError(f"{out}: refusing to overwrite an input file")


def read_markers(path: str | Path) -> MarkerTake:
    """A marker take from any format :mod:`mocaptools.io` reads markers from (C3D, ``.npz`` arrays)."""
    path = Path(path)
    if not path.exists():
        raise ReadError(f"{path}: no such file")
    return io.find("markers", path)(path)


@click.command("train")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.argument("layout_path", metavar="LAYOUT", type=click.Path())
@click.option("--rom", "rom_paths", multiple=True, required=True, type=click.Path(dir_okay=False),
              help="ROM weight curves (repeat to concatenate takes).")
@options.output
@click.option("--solver", type=options.registry_choice("mocaptools.solvers"), default=DEFAULT_SOLVER, show_default=True,
              help="prior (MAP: rig fit, ROM prior, smoothness; the most accurate), lsq (bounded least squares), "
                   "sogp (the paper's), gp (exact, subsample), ridge, or a plugin's.")
@options.params
@click.option("--jitter-mm", type=click.FloatRange(min=0), default=None,
              help=f"Gaussian noise (mm per axis) added to the training markers of learned solvers (sogp, gp, ridge), "
                   f"which otherwise amplify capture noise; default {TYPICAL_NOISE_MM:g} mm, typical of optical "
                   "facial capture. Rig-aware solvers (lsq, prior) estimate the noise from each take instead.")
@options.seed
@options.mesh
@options.mapping
def train(rig_path, layout_path, rom_paths, output, solver, params, jitter_mm, seed, mesh, mapping) -> None:
    """Train a marker → weight model on virtual markers of LAYOUT on RIG, driven by the ROM curves."""
    from ..layout import Layout
    from ..solve.model import save_model, train_model

    out = Path(output)
    if out.suffix.lower() != ".npz":
        raise WriteError(f"{out}: a model is written as .npz")
    rig = _read_rig(rig_path, mesh)
    layout = Layout.load(layout_path)
    table = read_mapping(mapping) if mapping else None
    roms = []
    for p in rom_paths:
        c = io.read_curves(p)
        c.meta.setdefault("source", str(p))
        roms.append(c.conform(rig.shape_names, table, source=str(p)))
    warning = diagnose_rom(np.vstack([c.weights for c in roms]), rig.shape_names).message(", ".join(map(str, rom_paths)))
    if warning:
        click.echo(f"warning: {warning}", err=True)
    model = train_model(rig, layout, roms, solver=solver, params=params, jitter_mm=jitter_mm,
                        seed=seed, rom_files=rom_paths, rig_path=str(rig_path))
    model.provenance["rig_mesh"] = rig.meta.get("mesh")
    save_model(model, out, inputs=(rig_path, layout_path, *rom_paths, mapping))
    frames = model.provenance["rom_frames"]
    click.echo(f"wrote {out}: {solver} model, {model.n_markers} markers → {len(model.shape_names)} shapes, "
               f"trained on {frames} ROM frames")


def _check_units(model, take: MarkerTake, source: str) -> None:
    """The sanity check ``solve`` makes: marker spacing like the model's layout (units, markers all at one point)."""
    from ..solve.model import check_spacing

    X = model.marker_array(take, source=str(source))
    check_spacing(X, model.neutral, str(source), str(take.meta.get("units", "m")))


@click.command("predict")
@click.argument("paths", metavar="MARKERS", nargs=-1, required=True, type=click.Path())
@click.option("--model", "model_path", type=click.Path(dir_okay=False), default=None, help="Trained model file (required).")
@options.output
@click.option("--missing", type=click.Choice(["error", "neutral"]), default="error", show_default=True,
              help="Learned solvers only: refuse missing markers, or read them at their neutral position.")
@click.option("--rig", "rig_path", type=click.Path(), default=None,
              help="Rig for glTF output (default: the rig file recorded in the model).")
@options.mesh
def predict(paths, model_path, output, missing, rig_path, mesh) -> None:
    """Solve the weight curves of MARKERS (.c3d or .npz arrays, rig coordinates) with the --model.

    The old spelling ``predict MODEL MARKERS`` still works this release (with a notice).
    """
    from ..solve.model import load_model

    if len(paths) == 2 and model_path is None:
        options.deprecated("predict MODEL MARKERS", "predict MARKERS --model MODEL")
        model_path, markers_path = paths
    elif len(paths) == 1 and model_path is not None:
        (markers_path,) = paths
    else:
        raise click.UsageError("expected MARKERS --model MODEL")

    out = Path(output)
    model = load_model(model_path)
    take = read_markers(markers_path)
    _check_units(model, take, markers_path)
    curves = model.predict_curves(take, missing=missing, source=str(markers_path))
    kwargs: dict[str, Any] = {}
    if out.suffix.lower() in GLTF:
        src = rig_path or model.rig_path
        if not src:
            raise WriteError(f"{out}: glTF output needs the rig: pass --rig")
        rig = _read_rig(src, mesh or (None if rig_path else model.provenance.get("rig_mesh")))
        model.check_rig(rig)
        kwargs["rig"] = rig
    _refuse_overwrite(out, (model_path, markers_path, rig_path, model.rig_path))
    io.write_curves(curves, out, **kwargs)
    missing_n = int(take.missing.sum())
    gaps = f", {missing_n} missing samples" if missing_n else ""
    click.echo(f"wrote {out}: {curves.n_frames} frames at {curves.fps:g} fps, {curves.n_shapes} shapes{gaps}")


@click.command("evaluate")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.option("--truth", "truth_path", required=True, type=click.Path(dir_okay=False), help="Ground-truth weight curves.")
@click.option("--estimate", "estimate_path", required=True, type=click.Path(dir_okay=False), help="Solved weight curves.")
@options.output_dir
@click.option("--layout", "layout_path", type=click.Path(dir_okay=False), default=None, help="Draw this layout's markers on the heat map.")
@click.option("--title", default=None, help="Report title (default: the estimate's file name).")
@options.mesh
@options.mapping
def evaluate(rig_path, truth_path, estimate_path, output, layout_path, title, mesh, mapping) -> None:
    """Compare solved curves with the truth on RIG: report.md, report.json and heatmap.png in the folder."""
    from ..evaluate import evaluate as run, write_report

    rig = _read_rig(rig_path, mesh)
    table = read_mapping(mapping) if mapping else None
    truth = io.read_curves(truth_path).conform(rig.shape_names, table, source=str(truth_path))
    estimate = io.read_curves(estimate_path).conform(rig.shape_names, table, source=str(estimate_path))
    if abs(truth.fps - estimate.fps) > 1e-6:
        raise SolveError(f"{estimate_path}: {estimate.fps:g} fps, the truth {truth_path} is at {truth.fps:g} fps")
    if truth.n_frames != estimate.n_frames:
        raise SolveError(f"{estimate_path}: {estimate.n_frames} frames, the truth {truth_path} has {truth.n_frames}")
    ev = run(rig, truth, estimate)
    markers = None
    if layout_path:
        from ..layout import Layout

        markers = Layout.load(layout_path).positions(rig)
    sources = {"rig": str(rig_path), "truth": str(truth_path), "estimate": str(estimate_path)}
    out = Path(output)
    paths = write_report(ev, rig, out, title=title or Path(estimate_path).name, sources=sources, markers=markers,
                         inputs=(rig_path, truth_path, estimate_path, layout_path, mapping))
    click.echo(f"per-vertex RMS {ev.vertex_rms_mm:.4f} mm, mesh RMSE (eq. 5) {ev.mesh_rmse_mm:.3f} mm, "
               f"weight RMSE {ev.weight_rmse:.5f} over {ev.n_frames} frames")
    click.echo(f"wrote {paths['markdown']}, {paths['json'].name}, {paths['heatmap'].name}")


__all__ = ["evaluate", "predict", "read_markers", "train"]
