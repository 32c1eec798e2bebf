"""``mocaptools capture simulate``, ``mocaptools solve`` and ``mocaptools calibrate``: sessions in, curves out."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from .. import io
from ..errors import ReadError, WriteError
from ..io import staged
from . import options

CURVE_EXTENSIONS = (".glb", ".gltf", ".csv", ".json")


def _layout_arg(value: str, rig) -> Any:
    """A layout JSON file, or the name of a bundled empirical layout placed on the rig."""
    from ..layout import empirical
    from ..layout.core import Layout

    p = Path(value)
    if p.exists():
        return Layout.load(p)
    if value in empirical.names():
        return empirical.place(value, rig)
    raise ReadError(f"{value}: no such layout file, and not a bundled layout ({', '.join(empirical.names())})")


# -- capture simulate -------------------------------------------------------------
@click.group()
def capture() -> None:
    """Capture sessions: simulate noisy C3D takes from a rig, a layout and curves."""


@capture.command("simulate")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.argument("layout_arg", metavar="LAYOUT")
@click.argument("curves_path", metavar="CURVES", type=click.Path())
@options.output
@click.option("--jitter-mm", type=click.FloatRange(min=0), default=0.0, show_default=True, help="White noise σ per axis.")
@click.option("--drift-mm", type=click.FloatRange(min=0), default=0.0, show_default=True, help="Low-frequency drift σ per axis.")
@click.option("--drift-hz", type=click.FloatRange(min=0, min_open=True), default=0.5, show_default=True, help="Drift cut-off.")
@click.option("--misplacement-mm", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Marker offset along the skin, σ per tangent axis (scaled per region).")
@click.option("--gaps", "n_gaps", type=click.IntRange(min=0), default=0, show_default=True, help="Occlusion gaps.")
@click.option("--gap-frames", type=click.FloatRange(min=0, min_open=True), default=20.0, show_default=True,
              help="Mean gap length.")
@click.option("--dropouts", type=click.IntRange(min=0), default=0, show_default=True, help="Markers never seen.")
@click.option("--swaps", type=click.IntRange(min=0), default=0, show_default=True, help="Label swaps of neighbour markers.")
@click.option("--head-deg", type=click.FloatRange(min=0), default=0.0, show_default=True, help="Peak head rotation per axis.")
@click.option("--head-mm", type=click.FloatRange(min=0), default=0.0, show_default=True, help="Peak head translation per axis.")
@click.option("--rate", type=click.FloatRange(min=0, min_open=True), default=None, help="Capture rate, Hz (default: the curves' rate).")
@click.option("--truth", "truth_path", type=click.Path(), default=None,
              help="Also write the true curves at the capture rate (.glb, .csv or .json).")
@options.seed
@options.mesh
@options.mapping
def simulate_cmd(rig_path, layout_arg, curves_path, output, jitter_mm, drift_mm, drift_hz, misplacement_mm, n_gaps,
                 gap_frames, dropouts, swaps, head_deg, head_mm, rate, truth_path, seed, mesh, mapping) -> None:
    """Simulate a capture of RIG wearing LAYOUT (a layout file or a bundled name) performing CURVES, as a C3D file.

    What was simulated (every noise model and its settings, the seed, the
    rate, the rig, layout and curves) is written into the file's MOCAPTOOLS
    parameters.
    """
    from ..simulate import Drift, Dropout, Gaps, HeadMotion, Jitter, LabelSwap, Misplacement, simulate
    from ..io.c3d import write_markers
    from ..names import read_mapping

    out = Path(output)
    if out.suffix.lower() != ".c3d":
        raise WriteError(f"{out}: the simulated take is written as C3D (.c3d)")
    if truth_path is not None and Path(truth_path).suffix.lower() not in CURVE_EXTENSIONS:
        raise WriteError(f"{truth_path}: true curves are written as {', '.join(CURVE_EXTENSIONS)}")
    rig = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    layout = _layout_arg(layout_arg, rig)
    curves = io.read_curves(curves_path)
    noise: list[Any] = []
    if misplacement_mm:
        noise.append(Misplacement(misplacement_mm))
    if head_deg or head_mm:
        noise.append(HeadMotion(head_deg, head_mm))
    if jitter_mm:
        noise.append(Jitter(jitter_mm))
    if drift_mm:
        noise.append(Drift(drift_mm, drift_hz))
    if n_gaps:
        noise.append(Gaps(n_gaps, gap_frames))
    if dropouts:
        noise.append(Dropout(dropouts))
    if swaps:
        noise.append(LabelSwap(swaps))
    table = read_mapping(mapping) if mapping else None
    take, truth = simulate(rig, layout, curves, noise=noise, rate=rate, seed=seed, mapping=table)
    take.meta["simulation"]["curves"] = str(curves_path)
    inputs = (rig_path, curves_path, mapping) + ((layout_arg,) if Path(layout_arg).exists() else ())
    targets = [out] + ([Path(truth_path)] if truth_path else [])
    with staged(targets, inputs) as tmp:
        write_markers(take, tmp[out], inputs=inputs)
        if truth_path:
            t = Path(truth_path)
            io.find("curves", t, write=True)(truth.curves, tmp[t], rig=rig)
    n_missing = int(take.missing.sum())
    click.echo(f"wrote {out}: {take.n_markers} markers, {take.n_frames} frames at {take.rate:g} Hz, "
               f"{n_missing} missing samples; noise: {', '.join(m['name'] for m in take.meta['simulation']['noise']) or 'none'}")


# -- calibrate -----------------------------------------------------------------------
def parse_neutral(value: str | None) -> int | tuple[int, int] | None:
    """``--neutral FRAME`` or ``START:END`` (end exclusive) → an int, a pair, or None (automatic)."""
    if value is None or value.strip().lower() in ("", "auto"):
        return None
    a, sep, b = value.partition(":")
    try:
        start = int(a)
        stop = int(b) if sep else None
    except ValueError:
        raise click.BadParameter(f"expected FRAME, START:END or auto, got {value!r}", param_hint="'--neutral'") from None
    if start < 0 or (stop is not None and stop <= start):
        raise click.BadParameter(f"expected FRAME >= 0 or START:END with END > START, got {value!r}", param_hint="'--neutral'")
    return start if stop is None else (start, stop)


def parse_timecode(value: str) -> float:
    """``HH:MM:SS:FF[.fff]`` → seconds; FF counts frames of the Live Link timecode base (60)."""
    import re

    from ..io.csvfmt import LIVELINK_TIMEBASE

    m = re.fullmatch(r"(\d+):(\d{2}):(\d{2})[:;.](\d{2})(\.\d+)?", value.strip())
    if not m or int(m.group(2)) > 59 or int(m.group(3)) > 59 or int(m.group(4)) >= LIVELINK_TIMEBASE:
        raise click.BadParameter(f"expected HH:MM:SS:FF[.fff] (FF below {LIVELINK_TIMEBASE}), got {value!r}",
                                 param_hint="'--start-timecode'")
    h, mi, s, ff = (int(m.group(k)) for k in range(1, 5))
    sub = float(m.group(5) or 0.0)
    return h * 3600 + mi * 60 + s + (ff + sub) / LIVELINK_TIMEBASE


neutral_option = click.option(
    "--neutral", "neutral", default=None, metavar="FRAME|START:END",
    help="Where the face is neutral (default: the stretch whose solved expression is smallest).")
head_option = click.option(
    "--head", "head", multiple=True, metavar="GLOB",
    help="Head (stabilisation) markers, e.g. --head 'root-*' (repeat; default: the largest rigid group of the take).")
ignore_option = click.option("--ignore", "ignore", multiple=True, metavar="GLOB",
                             help="Markers to leave out, e.g. --ignore 'Unlabeled*' (repeat).")


@click.command("calibrate")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.argument("take_path", metavar="TAKE.c3d", type=click.Path())
@options.output
@neutral_option
@click.option("--neutral-frame", type=click.IntRange(min=0), default=None, help="Same as --neutral FRAME.")
@head_option
@ignore_option
@click.option("--correspondences", type=click.Path(dir_okay=False), default=None,
              help="JSON {marker label: landmark index | 'landmark:N' | 'vertex:N'} (at least 3) instead of the automatic alignment.")
@click.option("--off-skin-mm", type=click.FloatRange(min=0, min_open=True), default=8.0, show_default=True,
              help="Markers farther from the skin that are not head markers are left out (a ghost, a stray marker).")
@click.option("--name", default=None, help="Layout name (default: the take's name + '-calibrated').")
@options.mesh
def calibrate(rig_path, take_path, output, neutral, neutral_frame, head, ignore, correspondences, off_skin_mm, name,
              mesh) -> None:
    """Fit RIG to the markers of TAKE.c3d and write the session's layout (train a model on it).

    The head markers are the largest group of markers that stay rigid over
    the take (or --head); the rig is aligned (rotation, translation, scale)
    to the neutral stretch, each marker is placed at its closest point on
    the skin, head markers keep their rigid offset, and the similarity is
    stored in the layout for solve to apply. The old order TAKE.c3d RIG
    still works this release (with a notice).
    """
    rig_path, take_path = options.rig_first("calibrate", rig_path, take_path, "TAKE.c3d")
    from ..session.calibrate import calibrate as run, calibration_frames, read_correspondences

    out = Path(output)
    if out.suffix.lower() != ".json":
        raise WriteError(f"{out}: a layout is written as JSON (.json)")
    where = parse_neutral(neutral)
    if where is None and neutral_frame is not None:
        where = int(neutral_frame)
    rig = io.read_rig(rig_path, **({"mesh": mesh} if mesh else {}))
    pairs = read_correspondences(correspondences, rig) if correspondences else None
    take, frames = calibration_frames(take_path)
    cal = run(take, rig, neutral=where, correspondences=pairs, off_skin_mm=off_skin_mm, name=name,
              head=list(head) or None, ignore=list(ignore) or None, frame_index=frames)
    cal.layout.provenance["rig_file"] = str(rig_path)
    cal.layout.provenance["take_frames"] = int(take.meta.get("n_frames_file", frames[-1] + 1))
    inputs = (take_path, rig_path) + ((correspondences,) if correspondences else ())
    cal.layout.save(out, inputs=inputs)
    click.echo(cal.summary())
    click.echo(f"wrote {out}")


# -- solve ---------------------------------------------------------------------------
@click.command("solve")
@click.argument("take_path", metavar="TAKE.c3d", type=click.Path())
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False), help="Trained model file.")
@options.output
@click.option("--rig", "rig_path", type=click.Path(), default=None,
              help="The rig the model was trained on, for the marker fit and glTF output (default: the rig file "
                   "recorded in the model).")
@click.option("--bvh", "bvh_path", type=click.Path(dir_okay=False), default=None, help="Also write the head motion as a one-joint BVH.")
@options.labels
@click.option("--mapping", "old_labels_path", type=click.Path(dir_okay=False), default=None, hidden=True,
              help="Deprecated spelling of --labels.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None, help="Write a JSON report.")
@click.option("--filter-hz", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Zero-phase Butterworth low-pass of the weights at this cut-off.")
@click.option("--neutral-frames", type=click.IntRange(min=0), default=0, show_default=True,
              help="Calibrate out marker misplacement from the first N frames (the actor holds a neutral face).")
@click.option("--neutral", "neutral", default=None, metavar="FRAME|START:END|off",
              help="Frames where the face is neutral: marker offsets seen there are removed (default: the stretch "
                   "calibrate found, on the take it calibrated).")
@click.option("--force", is_flag=True, help="Write curves even when the marker-fit residual says the model does not explain the take.")
@click.option("--keep-labels", is_flag=True,
              help="Trust the capture's labels: no re-assignment of points to the solved markers (swaps stay, and are flagged).")
@click.option("--head", "head", multiple=True, metavar="GLOB",
              help="Layout markers to stabilise the head on, e.g. --head 'Cap*' (repeat; default: the layout's stabilisation markers).")
@ignore_option
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Resample the curves and the head motion to this rate (default: the take's).")
@click.option("--start-timecode", default=None, metavar="HH:MM:SS:FF[.fff]",
              help="Timecode of the first frame in Live Link CSV output (default: from the C3D's first frame number, else 0).")
@click.option("--max-spline-frames", type=click.IntRange(min=0), default=10, show_default=True,
              help="Gaps up to this long are spline-filled; longer ones rigid-filled from neighbours.")
@click.option("--flag-mm", type=click.FloatRange(min=0, min_open=True), default=2.0, show_default=True,
              help="Flag frames whose marker-fit residual exceeds this.")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]), default=None,
              help="Override the units the C3D file declares.")
@click.option("--chunk-frames", type=click.IntRange(min=16), default=4096, show_default=True,
              help="Frames read and solved at a time (memory bound for long sessions).")
@click.option("--smooth-pose/--no-smooth-pose", default=True, show_default=True,
              help="Smooth the head poses over time, smoothness cross-validated per chunk (off: results that do "
                   "not depend on --chunk-frames).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Processes solving chunks at once; the result is the same for any number (default: one per "
                   "core, at most 4; 1: no extra process).")
@options.mesh
def solve(take_path, model_path, output, rig_path, bvh_path, labels_path, old_labels_path, report_path, filter_hz,
          neutral_frames, neutral, force, keep_labels, head, ignore, fps, start_timecode, max_spline_frames, flag_mm, units,
          chunk_frames, smooth_pose, workers, mesh) -> None:
    """Convert a C3D session into weight curves (.glb, .csv Live Link Face, .json) with a trained model."""
    from ..capture.labels import read_label_mapping
    from ..session import SessionOptions, convert, load_session_model

    if old_labels_path is not None:
        options.deprecated("solve --mapping LABELS.json", "solve --labels LABELS.json")
        labels_path = labels_path or old_labels_path
    mapping_path = labels_path
    out = Path(output)
    if out.suffix.lower() not in CURVE_EXTENSIONS:
        raise WriteError(f"{out}: curves are written as {', '.join(CURVE_EXTENSIONS)}")
    if bvh_path is not None and Path(bvh_path).suffix.lower() != ".bvh":
        raise WriteError(f"{bvh_path}: the head motion is written as BVH (.bvh)")
    if report_path is not None and Path(report_path).suffix.lower() != ".json":
        raise WriteError(f"{report_path}: the report is written as JSON (.json)")
    targets = [out] + [Path(p) for p in (bvh_path, report_path) if p]
    if len({p.resolve() for p in targets}) != len(targets):
        raise WriteError(f"{out}: the curves, BVH and report outputs must be different files")
    take_file = Path(take_path)
    if not take_file.exists():
        raise ReadError(f"{take_file}: no such file")
    needs_rig = out.suffix.lower() in (".glb", ".gltf")
    model, rig = load_session_model(model_path, rig_path, need_rig=needs_rig, mesh=mesh)
    inputs = tuple(p for p in (take_path, model_path, rig_path, mapping_path, model.rig_path) if p)
    for target in targets:
        io.check_not_input(target, *inputs)
    mapping = read_label_mapping(mapping_path) if mapping_path else None
    where = "off" if neutral is not None and neutral.strip().lower() == "off" else parse_neutral(neutral)
    start_s = parse_timecode(start_timecode) if start_timecode is not None else None
    opts = SessionOptions(neutral_frames=neutral_frames, neutral=where, force=force, assign=not keep_labels, head=tuple(head),
                          ignore=tuple(ignore), max_spline_frames=max_spline_frames,
                          filter_hz=filter_hz, flag_mm=flag_mm, units=units, chunk_frames=chunk_frames,
                          smooth_pose=smooth_pose, workers=workers)
    with options.Progress("solving") as progress:
        session = convert(take_file, model, options=opts, mapping=mapping,
                          progress=lambda done, total: progress("frames", done, total))
    curves, head = session.curves, session.head
    if fps is not None and abs(fps - curves.fps) > 1e-9:
        curves, head = curves.resample(fps), head.resample(fps)
    start_s = curves.meta.get("start_seconds", 0.0) if start_s is None else start_s
    if out.suffix.lower() == ".csv":
        from ..io.csvfmt import livelink_timecodes

        curves.timecode = livelink_timecodes(curves.n_frames, curves.fps, start=int(round(start_s * curves.fps)))
    session.report["output_fps"] = curves.fps
    session.report["start_timecode_s"] = start_s
    session.report["model_file"] = str(model_path)
    session.report["outputs"] = {"curves": str(out), "bvh": bvh_path, "report": report_path}
    with staged(targets, inputs) as tmp:
        writer = io.find("curves", out, write=True)
        kw: dict[str, Any] = {"rig": rig} if needs_rig else {}
        writer(curves, tmp[out], **kw)
        if bvh_path:
            from ..io.bvh import write_head_bvh

            write_head_bvh(head, tmp[Path(bvh_path)], order="auto")
        if report_path:
            tmp[Path(report_path)].write_text(json.dumps(session.report, allow_nan=False) + "\n", encoding="utf-8")
    click.echo(session.summary())
    wrote = ", ".join(str(p) for p in targets)
    click.echo(f"wrote {wrote}: {curves.n_frames} frames at {curves.fps:g} fps, {curves.n_shapes} shapes")


__all__ = ["calibrate", "capture", "solve"]
