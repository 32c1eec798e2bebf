"""A foreign capture through the default path: ``calibrate TAKE RIG``, ``train``, ``solve``, with no other option.

The take is made by :mod:`mocaptools.simulate.foreign` (another actor than
the solve rig, scaled 0.87, z up in mm facing −y, a rigid cap of 6 scalp
markers 2 mm off the skin, one ghost marker, a 2-s neutral hold in the
middle, 0.1 mm jitter, 1 mm misplacement). Each variant (labelled,
stripped, corrupted) is calibrated, trained on and solved through the CLI
in a temporary folder, and scored against the truth:

- head: the solve report's stabilisation residual (median, mm), and the
  BVH read back against the true head rotation (degrees, after the
  calibration's constant rotation is taken out);
- rest pose: the largest solved ``jawOpen`` over the neutral hold;
- curves: the per-vertex RMS (mm) of ``mocaptools evaluate`` on the solve rig;
- labels (stripped variant): the share of marker samples the solve put on
  the right layout marker, from the report's label segments.

Baseline in the same run: the labelled variant (the ratios of the other
variants are to it). ICT: actor_B captured, actor_A solved (../shared);
else the sample rig, seed 7 captured, seed 0 solved.

    python benchmarks/bench_foreign.py [--solver lsq|prior] [--seconds 20] [--sample] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from _common import SHARED


def cli(*args: str, check: bool = True):
    """``mocaptools ARGS`` in this process (click's runner): ``.exit_code``, ``.stdout``, ``.stderr``."""
    from click.testing import CliRunner

    from mocaptools.cli.main import cli as main

    out = CliRunner().invoke(main, [str(a) for a in args])
    if check and out.exit_code != 0:
        raise SystemExit(f"mocaptools {' '.join(map(str, args))} failed:\n{out.output}{out.exception!r}")
    return out


def rigs(sample: bool = False):
    from mocaptools.io import read_rig
    from mocaptools.sample import make_sample_rig

    a, b = SHARED / "ict-facekit" / "actor_A.glb", SHARED / "ict-facekit" / "actor_B.glb"
    if a.exists() and b.exists() and not sample:
        return read_rig(b), a, "ICT actor_B captured, actor_A solved"
    return make_sample_rig(seed=7), None, "sample rig seed 7 captured, seed 0 solved"


def make_takes(folder: Path, seconds: float, seed: int = 0, sample: bool = False) -> dict[str, Path]:
    """Write the three variants' C3D files and truths; returns the paths."""
    from mocaptools import io, synth
    from mocaptools.simulate.foreign import ForeignSettings, foreign_capture
    from mocaptools.io.c3d import write_markers
    from mocaptools.sample import make_sample_rig

    actor, rig_path, what = rigs(sample)
    if rig_path is None:
        rig_path = io.write_rig(make_sample_rig(), folder / "rig.glb")
    perf = synth.performance(actor.shape_names, seconds=seconds + 1, fps=30, seed=seed + 1)
    settings = ForeignSettings(seconds=seconds)
    paths: dict[str, Path] = {"rig": Path(rig_path), "what": what}  # type: ignore[dict-item]
    for variant in ("labelled", "stripped", "corrupted"):
        take, truth = foreign_capture(actor, perf, variant=variant, settings=settings, seed=seed)
        paths[variant] = write_markers(take, folder / f"{variant}.c3d")
        truth.save(folder / f"{variant}-truth.npz")
        if variant == "labelled":
            io.write_curves(truth.curves, folder / "truth.json")
    return paths


def label_accuracy(report: dict, truth: np.lib.npyio.NpzFile, layout: dict, take_labels: list[str]) -> float:
    """Share of the solve's assigned samples that show the physical marker the layout marker was calibrated on."""
    identity = truth["identity"]
    a, b = layout["provenance"]["neutral"]
    segments = report["labels"]["segments"]
    right = total = 0
    for label, segs in segments.items():
        ids = identity[a:b, take_labels.index(label)] if label in take_labels else np.array([-1])
        ids = ids[ids >= 0]
        phys = np.bincount(ids).argmax() if ids.size else -1  # the marker it was calibrated on
        for a, b, col in segs:
            ids = identity[a:b, take_labels.index(col)]
            right += int((ids == phys).sum())
            total += b - a
    return right / max(total, 1)


def run_variant(folder: Path, variant: str, rig: Path, solver: str) -> dict:
    from mocaptools.io import read_curves
    from mocaptools.io.bvh import read_head_bvh
    from mocaptools.io.c3d import read_markers

    take = folder / f"{variant}.c3d"
    lay, model = folder / f"{variant}-layout.json", folder / f"{variant}-model.npz"
    out, bvh, rep = folder / f"{variant}.json", folder / f"{variant}.bvh", folder / f"{variant}-report.json"
    rom = folder / "rom.json"
    if not rom.exists():
        cli("curves", "rom", str(rig), "-o", str(rom), "--seconds", "100")
    cal = cli("calibrate", str(take), str(rig), "-o", str(lay))
    cli("train", str(rig), str(lay), "--rom", str(rom), "--solver", solver, "-o", str(model))
    sol = cli("solve", str(take), "--model", str(model), "-o", str(out), "--bvh", str(bvh), "--report", str(rep),
              check=False)
    res: dict = {"calibrate": cal.stdout.strip().splitlines()[0] if cal.stdout else ""}
    if sol.exit_code != 0:
        res["solve_error"] = (sol.output or repr(sol.exception)).strip().splitlines()[-1]
        return res
    report = json.loads(rep.read_text())
    truth = np.load(folder / f"{variant}-truth.npz")
    curves = read_curves(out)
    i0, i1 = truth["hold"].tolist()
    jaw = curves.weights[i0:i1, curves.shape_names.index("jawOpen")]
    ev = folder / f"{variant}-eval"
    e = cli("evaluate", str(rig), "--truth", str(folder / "truth.json"), "--estimate", str(out), "-o", str(ev))
    vrms = json.loads((ev / "report.json").read_text())
    head = read_head_bvh(bvh)
    Rs = np.asarray(json.loads(lay.read_text())["provenance"]["similarity"]["rotation"])
    # the BVH is in the rig's frame: R_bvh = Rs R_true C for a constant C (the calibration's head frame)
    E = np.einsum("nji,jk,nkl->nil", truth["rotations"], Rs.T, head.rotations)
    from scipy.spatial.transform import Rotation

    mean = Rotation.from_matrix(E).mean()
    dev = np.degrees((Rotation.from_matrix(E) * mean.inv()).magnitude())
    res.update({
        "stab_median_mm": report["stabilisation"]["residual_mm"].get("median"),
        "fit_median_mm": report["residual_mm"].get("median"),
        "stabilisers": report["stabilisation"].get("labels"),
        "jaw_hold_max": float(jaw.max()), "jaw_hold_mean": float(jaw.mean()),
        "vertex_rms_mm": float(vrms.get("vertex_rms_mm", np.nan)), "evaluate": e.stdout.strip().splitlines()[0],
        "bvh_dev_deg_max": float(dev.max()), "bvh_dev_deg_median": float(np.median(dev)),
    })
    if "segments" in report.get("labels", {}):
        layout = json.loads(lay.read_text())
        res["labelled_right"] = label_accuracy(report, truth, layout, read_markers(take).labels)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solver", default="lsq", choices=("lsq", "prior"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--variants", default="labelled,stripped,corrupted")
    ap.add_argument("--sample", action="store_true", help="The bundled sample rig even when ../shared is there.")
    ap.add_argument("--keep", type=Path, default=None, help="Keep the files in this folder.")
    args = ap.parse_args()
    ctx = tempfile.TemporaryDirectory() if args.keep is None else None
    folder = Path(ctx.name) if ctx else args.keep
    folder.mkdir(parents=True, exist_ok=True)
    paths = make_takes(folder, args.seconds, sample=args.sample)
    print(f"foreign capture: {paths['what']}; {args.seconds:g} s; solver {args.solver}")
    results = {}
    for v in args.variants.split(","):
        results[v] = r = run_variant(folder, v, paths["rig"], args.solver)
        print(f"\n[{v}] {r.get('calibrate', '')}")
        for k, val in r.items():
            if k != "calibrate":
                print(f"  {k}: {val:.4f}" if isinstance(val, float) else f"  {k}: {val}")
    base = results.get("labelled", {}).get("vertex_rms_mm")
    if base:
        for v, r in results.items():
            if v != "labelled" and r.get("vertex_rms_mm"):
                print(f"{v} / labelled vertex RMS: {r['vertex_rms_mm'] / base:.2f}x")
    if ctx:
        ctx.cleanup()


if __name__ == "__main__":
    main()
