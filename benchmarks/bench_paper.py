"""``mocaptools paper``: wall time of this tree against a baseline revision, measured in the same run.

Runs the paper command twice, one after the other, into empty folders:
this working tree, then ``--baseline REV`` (default ``HEAD``; the
revision is exported with ``git archive`` into a temporary folder and put
first on ``PYTHONPATH``). Prints the wall time, cells per second, peak RSS
(``/usr/bin/time -v`` when present) and the load average before and after
each run (the machine may be shared: the ratio in the same conditions says
more than the absolute figure), then compares the two ``results.csv``:
cells whose vertex RMS is the same to 1e-9 and the largest relative
difference, per jitter level, and how many experiments failed in each.

Run from the repository root::

    python benchmarks/bench_paper.py --ict --solver ridge --baseline 3eb2b3f   # ICT actors A-D, 204 cells
    python benchmarks/bench_paper.py --ict --baseline 3eb2b3f                  # every solver: 1,020 cells
    python benchmarks/bench_paper.py --ict --baseline 3eb2b3f --baseline-first # the same, the other order
    python benchmarks/bench_paper.py                                           # 4 sample actors, --quick
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"


def _run(args: list[str], out: Path, pythonpath: str | None) -> dict[str, float | str]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    exe = Path(sys.executable).parent / "mocaptools"  # the console script of this environment
    cmd = [str(exe) if exe.exists() else "mocaptools", "paper", *args, "-o", str(out)]
    timed = shutil.which("time") or ("/usr/bin/time" if Path("/usr/bin/time").exists() else None)
    if timed:
        cmd = [timed, "-v", *cmd]
    before = _load()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0 or not (out / "results.csv").is_file():
        raise SystemExit(f"paper failed ({' '.join(cmd)}):\n{done.stderr[-2000:]}")
    rss = next((int(line.split(":")[1]) / 1024 for line in done.stderr.splitlines()
                if "Maximum resident set size" in line), float("nan"))
    cpu = sum(float(line.split(":")[1]) for line in done.stderr.splitlines()  # the command and its workers
              if line.strip().startswith(("User time (seconds)", "System time (seconds)")))
    cells = sum(1 for _ in csv.DictReader(open(out / "results.csv", encoding="utf-8")))
    return {"wall": wall, "cpu": cpu if timed else float("nan"), "rss": rss, "rows": cells, "load_before": before,
            "load_after": _load(), "solver_s": _solver_seconds(out)}


def _experiments(p: Path) -> dict[tuple[str, ...], dict[str, str]]:
    """The rows of ``results.csv`` one per experiment (a figure may list an experiment another also lists)."""
    return {(r["actor"], r["layout_id"], r["solver"], r["jitter_mm"], r["trained_on"]): r
            for r in csv.DictReader(open(p / "results.csv", encoding="utf-8"))}


def _solver_seconds(out: Path) -> dict[str, float]:
    """Seconds of the cells' solves summed per solver (wall time in the workers, one per experiment)."""
    t: dict[str, float] = {}
    for k, r in _experiments(out).items():
        t[k[2]] = t.get(k[2], 0.0) + float(r["solve_s"] or 0.0)
    return t


def _compare(a: Path, b: Path) -> list[str]:
    x, y = _experiments(a), _experiments(b)
    out = []
    for s in sorted({k[2] for k in x}):
        for j in sorted({k[3] for k in x}, key=float):
            keys = [k for k in x if k[2] == s and k[3] == j and k in y and x[k]["vertex_rms_mm"] and y[k]["vertex_rms_mm"]]
            d = [abs(float(y[k]["vertex_rms_mm"]) - float(x[k]["vertex_rms_mm"])) for k in keys]
            rel = [dk / max(abs(float(x[k]["vertex_rms_mm"])), 1e-12) for dk, k in zip(d, keys)]
            same = sum(r < 1e-9 for r in rel)
            failed = [sum(1 for k in z if k[2] == s and k[3] == j and z[k]["error"]) for z in (x, y)]
            out.append(f"  {s:6s} jitter {j} mm: {same} of {len(rel)} experiments the same to 1e-9, largest relative "
                       f"difference {max(rel, default=0):.3g} ({max(d, default=0):.3g} mm), median "
                       f"{sorted(rel)[len(rel) // 2] if rel else 0:.3g}"
                       + (f"; FAILED: {failed[0]} in the baseline, {failed[1]} in this tree" if any(failed) else ""))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ict", action="store_true", help="ICT actors A-D with the two Live Link Face takes")
    ap.add_argument("--solver", action="append", default=[], help="solver(s) to run (default: every solver)")
    ap.add_argument("--baseline", default="HEAD", help="git revision measured as the baseline")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="keep both report folders here")
    ap.add_argument("--baseline-first", action="store_true",
                    help="run the baseline first (the second of two runs can be the quicker: run both orders)")
    opts = ap.parse_args()
    if opts.ict:
        ict, curves = DATA / "ict-facekit", DATA / "curves"
        if not ict.is_dir():
            raise SystemExit(f"{ict}: the ICT actors are not there")
        args = ["--rigs", *[str(ict / f"actor_{a}.glb") for a in "ABCD"], "--takes",
                str(curves / "livelinkface_performance.csv"), str(curves / "livelinkface_short_take.csv"),
                "--jitter-mm", "0,0.1,0.5"]
    else:
        args = ["--sample", "--quick"]
    args += [a for s in opts.solver for a in ("--solver", s)] + ["-j", str(opts.jobs)]
    with tempfile.TemporaryDirectory(prefix="bench_paper_") as tmp:
        tmp = Path(opts.keep or tmp)
        base_src = tmp / "baseline-src"
        shutil.rmtree(base_src, ignore_errors=True)
        base_src.mkdir(parents=True)
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", opts.baseline], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base_src)], input=tar, check=True)
        results = {}
        runs = [("this tree", None), (f"baseline {opts.baseline}", str(base_src))]
        for name, path in runs[::-1] if opts.baseline_first else runs:
            out = tmp / ("new" if path is None else "baseline")
            shutil.rmtree(out, ignore_errors=True)
            results[name] = r = _run(args, out, path)
            print(f"{name:>22}: {r['wall']:7.1f} s wall, {r['cpu']:7.1f} CPU s (user + system, workers included), "
                  f"{r['rows'] / r['wall']:.2f} result rows/s, peak RSS {r['rss']:.0f} MB, "
                  f"load {r['load_before']} -> {r['load_after']}", flush=True)
            print(" " * 24 + "cells' solve seconds per solver: "
                  + ", ".join(f"{s} {v:.1f}" for s, v in sorted(r["solver_s"].items())), flush=True)
        new, old = results["this tree"], results[f"baseline {opts.baseline}"]
        print(f"{'ratio':>22}: this tree / baseline = {new['wall'] / old['wall']:.2f} wall, "
              f"{new['cpu'] / old['cpu']:.2f} CPU ({old['wall'] / new['wall']:.2f}x as fast)")
        print("results.csv, baseline -> this tree (vertex RMS):")
        print("\n".join(_compare(tmp / "baseline", tmp / "new")))


if __name__ == "__main__":
    main()
