"""Solver defaults as a user meets them: every step through the CLI and files, default options.

For each ICT actor in ../shared (A–D share the generic's expressions; G, H, J
have their own), this runs what a user types:

1. ``curves rom RIG -o rom.csv`` (Live Link Face CSV) and ``-o rom.json``; the
   recorded ``livelinkface_rom.csv`` is the third ROM;
2. ``layout kmeans|greedy RIG --rom rom.json -k 30``;
3. ``capture simulate RIG LAYOUT TAKE`` of both real Live Link takes
   (performance, short_take) at 0.1 mm and 0.5 mm jitter, and at 0.1 mm
   jitter + 1 mm misplacement with a 2-s neutral stretch put before the take;
4. ``train RIG LAYOUT --rom ROM`` with no ``--solver`` (the default) and with
   each of ``sogp gp ridge lsq prior``, then ``solve TAKE.c3d --model M``
   (``--neutral-frames`` = the 2-s stretch for the misplacement condition).

The solved curves are scored against the simulation's truth: per-vertex RMS
(mm) over every vertex and frame of the take (the neutral stretch excluded).
The table is printed and written to ``OUT/results.csv``; the acceptance
checks of issue 10 follow it. ``--moonshot`` adds 15 greedy markers with the
default solver at 0.1 mm. The lsq column is the baseline of the same run.

    python benchmarks/bench_defaults.py -o /tmp/bench-defaults            # all 8 ICT rigs
    python benchmarks/bench_defaults.py -o /tmp/bd --actors actor_A actor_G --layouts kmeans
    python benchmarks/bench_defaults.py -o /tmp/bd-paper --layouts kmeans --representative centroid  # the paper's rule

Cells run in-process through click (the same code as the ``mocaptools``
command, without ~1 s of start-up per call) on ``--jobs`` processes; a cell
whose result file exists is not run again, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from _common import SHARED

ACTORS = ("generic", "actor_A", "actor_B", "actor_C", "actor_D", "actor_G", "actor_H", "actor_J")
ROMS = ("csv", "recorded", "json")
LAYOUTS = ("kmeans", "greedy")
TAKES = ("performance", "short_take")
CONDITIONS = {"j0.1": (0.1, 0.0), "j0.5": (0.5, 0.0), "j0.1+mis1": (0.1, 1.0)}
SOLVERS = ("default", "sogp", "gp", "ridge", "lsq", "prior")
NEUTRAL_SECONDS = 2.0


def cli(*args) -> str:
    """``mocaptools ARGS`` in-process; raises with the command's own error line on failure."""
    from click.testing import CliRunner

    from mocaptools.cli.main import cli as root

    r = CliRunner().invoke(root, [str(a) for a in args], catch_exceptions=False)
    if r.exit_code != 0:
        raise RuntimeError(f"mocaptools {' '.join(map(str, args))}: {r.output.strip().splitlines()[-1:]}")
    return r.output


def prepare_actor(actor: str, out: Path, representative: str | None = None) -> None:
    """ROM files, layouts and simulated takes of one actor (skipped when present).

    ``representative``: passed to ``layout kmeans --representative`` (None: the command's default).
    """
    from mocaptools import io
    from mocaptools.curves import Curves

    d = out / actor
    d.mkdir(parents=True, exist_ok=True)
    rig = SHARED / "ict-facekit" / f"{actor}.glb"
    for ext in ("csv", "json"):
        if not (d / f"rom.{ext}").exists():
            cli("curves", "rom", rig, "-o", d / f"rom.{ext}")
    for method in LAYOUTS:
        if not (d / f"{method}30.json").exists():
            extra = ("--representative", representative) if method == "kmeans" and representative else ()
            cli("layout", method, rig, "--rom", d / "rom.json", "-k", 30, "-o", d / f"{method}30.json", *extra)
    for take in TAKES:
        src = SHARED / "curves" / f"livelinkface_{take}.csv"
        held = d / f"{take}_neutral.json"
        if not held.exists():
            c = io.read_curves(src)
            rest = np.zeros((int(round(NEUTRAL_SECONDS * c.fps)), c.n_shapes))
            io.write_curves(Curves(np.vstack([rest, c.weights]), c.shape_names, c.fps, meta={"source": str(src)}), held)
        for method in LAYOUTS:
            for cond, (jitter, mis) in CONDITIONS.items():
                c3d = d / f"{method}_{take}_{cond}.c3d"
                if c3d.exists():
                    continue
                curves = held if mis else src
                cli("capture", "simulate", rig, d / f"{method}30.json", curves, "-o", c3d, "--truth",
                    d / f"{method}_{take}_{cond}_truth.json", "--jitter-mm", jitter, "--misplacement-mm", mis,
                    "--seed", 1 + TAKES.index(take))


def rom_path(actor_dir: Path, rom: str) -> Path:
    return SHARED / "curves" / "livelinkface_rom.csv" if rom == "recorded" else actor_dir / f"rom.{rom}"


def run_group(actor: str, rom: str, method: str, out: Path) -> list[dict]:
    """Train every solver for one (actor, ROM, layout) and solve every take and condition with it."""
    from mocaptools import io
    from mocaptools.evaluate import vertex_rms_mm

    d = out / actor
    rig_path = SHARED / "ict-facekit" / f"{actor}.glb"
    rig = io.read_rig(rig_path)
    rows = []
    for solver in SOLVERS:
        done = d / f"cells_{rom}_{method}_{solver}.json"
        if done.exists():
            rows += json.loads(done.read_text())
            continue
        model = d / f"model_{rom}_{method}_{solver}.npz"
        t0 = time.perf_counter()
        extra = () if solver == "default" else ("--solver", solver)
        try:
            cli("train", rig_path, d / f"{method}30.json", "--rom", rom_path(d, rom), "-o", model, *extra)
            error = ""
        except RuntimeError as exc:
            error = str(exc)
        train_s = time.perf_counter() - t0
        cells = []
        for take in TAKES:
            for cond, (_, mis) in CONDITIONS.items():
                row = {"actor": actor, "rom": rom, "layout": f"{method}30", "solver": solver, "take": take,
                       "condition": cond, "train_s": round(train_s, 2)}
                stem = f"{method}_{take}_{cond}"
                truth = io.read_curves(d / f"{stem}_truth.json")
                skip = int(round(NEUTRAL_SECONDS * truth.fps)) if mis else 0
                est = d / f"est_{rom}_{solver}_{stem}.json"
                t1 = time.perf_counter()
                try:
                    if error:
                        raise RuntimeError(error)
                    cli("solve", d / f"{stem}.c3d", "--model", model, "-o", est, "--rig", rig_path,
                        *(("--neutral-frames", skip) if skip else ()))
                    W = io.read_curves(est).conform(rig.shape_names).weights
                    row["vertex_rms_mm"] = vertex_rms_mm(rig, truth.weights[skip:], W[skip:])
                    row["error"] = ""
                except RuntimeError as exc:
                    row["vertex_rms_mm"], row["error"] = float("nan"), str(exc)
                row["solve_s"] = round(time.perf_counter() - t1, 2)
                cells.append(row)
        done.write_text(json.dumps(cells))
        rows += cells
    return rows


def moonshot(actor: str, out: Path) -> dict:
    """15 greedy markers, default solver trained on the CSV ROM, both takes at 0.1 mm (issue 10's moonshot)."""
    from mocaptools import io
    from mocaptools.evaluate import vertex_rms_mm

    d = out / actor
    rig_path = SHARED / "ict-facekit" / f"{actor}.glb"
    lay = d / "greedy15.json"
    if not lay.exists():
        cli("layout", "greedy", rig_path, "--rom", d / "rom.json", "-k", 15, "-o", lay)
    res = {}
    cli("train", rig_path, lay, "--rom", d / "rom.csv", "-o", d / "greedy15.npz")
    rig = io.read_rig(rig_path)
    for take in TAKES:
        c3d = d / f"greedy15_{take}.c3d"
        cli("capture", "simulate", rig_path, lay, SHARED / "curves" / f"livelinkface_{take}.csv", "-o", c3d,
            "--truth", d / f"greedy15_{take}_truth.json", "--jitter-mm", 0.1, "--seed", 1 + TAKES.index(take))
        cli("solve", c3d, "--model", d / "greedy15.npz", "-o", d / f"greedy15_{take}_est.json", "--rig", rig_path)
        W = io.read_curves(d / f"greedy15_{take}_est.json").conform(rig.shape_names).weights
        res[take] = vertex_rms_mm(rig, io.read_curves(d / f"greedy15_{take}_truth.json").weights, W)
    return res


def table(rows: list[dict]) -> str:
    cols = [(t, c) for t in TAKES for c in CONDITIONS]
    head = f"{'actor':8} {'rom':8} {'layout':9} {'solver':8} " + " ".join(f"{t[:5]}/{c:>9}" for t, c in cols)
    lines = [head, "-" * len(head)]
    key = {(r["actor"], r["rom"], r["layout"], r["solver"], r["take"], r["condition"]): r for r in rows}
    for a, rom, lay, s in sorted({(r["actor"], r["rom"], r["layout"], r["solver"]) for r in rows},
                                 key=lambda k: (k[0], k[1], k[2], SOLVERS.index(k[3]))):
        vals = [key.get((a, rom, lay, s, t, c), {}).get("vertex_rms_mm", float("nan")) for t, c in cols]
        lines.append(f"{a:8} {rom:8} {lay:9} {s:8} " + " ".join(f"{v:15.3f}" for v in vals))
    return "\n".join(lines)


def checks(rows: list[dict]) -> list[str]:
    """Issue 10's acceptance, each as 'ok'/'FAIL' with the worst cell."""
    def worst(pred):
        sel = [r for r in rows if pred(r)]
        if not sel:
            return None
        return max(sel, key=lambda r: r["vertex_rms_mm"] if np.isfinite(r["vertex_rms_mm"]) else np.inf)

    out = []
    failed = [r for r in rows if r["error"]]
    out.append(f"{'ok  ' if not failed else 'FAIL'} no cell fails: {len(failed)} of {len(rows)} failed"
               + (f" (e.g. {failed[0]['error']})" if failed else ""))
    for solver, cond, limit in (("prior", "j0.1", 0.08), ("default", "j0.1", 0.15), ("prior", "j0.1+mis1", 0.20)):
        w = worst(lambda r: r["solver"] == solver and r["condition"] == cond and r["layout"] == "kmeans30")
        if w is None:
            continue
        v = w["vertex_rms_mm"]
        out.append(f"{'ok  ' if v <= limit else 'FAIL'} {solver} at {cond}, K-means 30, every actor/ROM/take <= "
                   f"{limit} mm: worst {v:.3f} mm ({w['actor']}, {w['rom']} ROM, {w['take']})")
    for solver in ("default", "prior"):
        beats = [(r, l) for r in rows for l in rows if r["solver"] == solver and l["solver"] == "lsq"
                 and all(r[k] == l[k] for k in ("actor", "rom", "layout", "take", "condition")) and r["condition"] == "j0.1"]
        lose = [r for r, l in beats if r["vertex_rms_mm"] > l["vertex_rms_mm"]]
        out.append(f"{'ok  ' if not lose else 'FAIL'} {solver} never worse than lsq at 0.1 mm: {len(lose)} of {len(beats)} cells worse")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, required=True, help="work folder (resumable)")
    ap.add_argument("--actors", nargs="+", default=list(ACTORS))
    ap.add_argument("--roms", nargs="+", default=list(ROMS), choices=ROMS)
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=LAYOUTS)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--moonshot", action="store_true")
    ap.add_argument("--representative", choices=("observability", "centroid"),
                    help="layout kmeans --representative (default: the command's default); "
                         "centroid = the paper's rule, for a before/after pair")
    args = ap.parse_args()
    if not (SHARED / "README.md").exists():
        print(f"needs the real data at {SHARED}", file=sys.stderr)
        return 1
    from joblib import Parallel, delayed

    t0 = time.perf_counter()
    Parallel(n_jobs=args.jobs)(delayed(prepare_actor)(a, args.out, args.representative) for a in args.actors)
    groups = [(a, r, m) for a in args.actors for r in args.roms for m in args.layouts]
    rows = [row for part in Parallel(n_jobs=args.jobs)(delayed(run_group)(a, r, m, args.out) for a, r, m in groups)
            for row in part]
    with open(args.out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(table(rows))
    print()
    print("\n".join(checks(rows)))
    if args.moonshot:
        for a in args.actors:
            print(f"moonshot {a}: 15 greedy markers, default solver, 0.1 mm: "
                  + ", ".join(f"{t} {v:.3f} mm" for t, v in moonshot(a, args.out).items()) + " (target <= 0.10)")
    print(f"\n{len(rows)} cells in {time.perf_counter() - t0:.0f} s ({args.jobs} jobs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
