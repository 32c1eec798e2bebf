"""The rig is not the actor, through the CLI: a take captured on one actor, solved with another rig's model.

The technician's case: the markers are glued on an actor, the animation
drives a character rig. A take of ``--actor`` (ICT actor_G, whose
expressions differ from the generic's) is simulated with ``capture
simulate`` (a greedy layout chosen on the actor, the real Live Link Face
performance, Gaussian jitter), then for each solve rig (the actor's own,
and ``--rig``, the generic ICT rig) the default path runs with no other
option: ``calibrate TAKE RIG`` (the calibrated layout on that rig),
``train RIG LAYOUT`` (the ``prior`` solver), ``solve``, and ``evaluate``
on the *actor* (the error the animator sees, whichever rig solved it).

Per jitter level it prints the vertex RMS (mm) with the actor's own model
(the markers: noise, count, calibration), with the other rig's model (the
markers and the rig mismatch), their ratio, and the rig's share of the
squared error ``1 − own² / other²``. Baseline in the same run: the
actor's own model.

    python benchmarks/bench_rig_mismatch.py [--actor actor_G] [--rig generic] [--jitter 0 0.1 0.5] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import SHARED


def cli(*args: str) -> str:
    """``mocaptools ARGS`` in this process; its output (stops the benchmark on failure)."""
    from click.testing import CliRunner

    from mocaptools.cli.main import cli as main

    out = CliRunner().invoke(main, [str(a) for a in args])
    if out.exit_code != 0:
        raise SystemExit(f"mocaptools {' '.join(map(str, args))} failed:\n{out.output}{out.exception!r}")
    return out.output


def solve_on(folder: Path, take: Path, truth: Path, rom: Path, rig: Path, actor: Path, tag: str) -> float:
    """calibrate + train + solve with ``rig``, evaluated on ``actor``: per-vertex RMS in mm."""
    layout, model = folder / f"{tag}-layout.json", folder / f"{tag}-model.npz"
    curves, report = folder / f"{tag}-curves.json", folder / f"{tag}-eval"
    cli("calibrate", take, rig, "-o", layout)
    cli("train", rig, layout, "--rom", rom, "-o", model)
    cli("solve", take, "--model", model, "-o", curves)
    cli("evaluate", actor, "--truth", truth, "--estimate", curves, "-o", report)
    return float(json.loads((report / "report.json").read_text())["vertex_rms_mm"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--actor", default="actor_G")
    ap.add_argument("--rig", default="generic")
    ap.add_argument("--jitter", type=float, nargs="+", default=[0.0, 0.1, 0.5])
    ap.add_argument("--markers", type=int, default=30)
    ap.add_argument("--keep", type=Path, help="keep the files in this folder")
    args = ap.parse_args()
    ict = SHARED / "ict-facekit"
    actor, rig = ict / f"{args.actor}.glb", ict / f"{args.rig}.glb"
    take_csv = SHARED / "curves" / "livelinkface_performance.csv"
    if not (actor.exists() and rig.exists() and take_csv.exists()):
        raise SystemExit(f"needs {actor}, {rig} and {take_csv} (../shared/data)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rom, layout = folder / "rom.json", folder / "layout.json"
        cli("curves", "rom", actor, "-o", rom, "--seconds", "100")
        cli("layout", "greedy", actor, "--rom", rom, "-k", str(args.markers), "-o", layout)
        print(f"{args.actor} captured ({args.markers} greedy markers, {take_csv.name}), solved with the {args.actor} "
              f"model (baseline) and with the {args.rig} model; error on {args.actor}, prior solver, default options")
        print(f"{'jitter mm':>9} | {'own model mm':>12} | {args.rig + ' model mm':>16} | ratio | rig share")
        for j in args.jitter:
            take, truth = folder / f"take-j{j:g}.c3d", folder / f"truth-j{j:g}.json"
            cli("capture", "simulate", actor, layout, take_csv, "--jitter-mm", str(j), "-o", take, "--truth", truth,
                "--seed", "1")
            own = solve_on(folder, take, truth, rom, actor, actor, f"own-j{j:g}")
            other = solve_on(folder, take, truth, rom, rig, actor, f"{args.rig}-j{j:g}")
            share = 1 - (own / other) ** 2 if other > 0 else float("nan")
            print(f"{j:9.2f} | {own:12.3f} | {other:16.3f} | {other / own:5.2f} | {100 * share:8.0f} %", flush=True)


if __name__ == "__main__":
    main()
