"""Study throughput: cells per second, serial against 2 worker processes, measured in the same run.

The sweep: the sample rig ("sample:0" and "sample:1"), a 10 s synthetic
performance at 30 fps, K-means / greedy / robust layouts at 12 and 20
markers, the rig-aware ``prior`` solver, 0.5 mm jitter with misplacement
0 / 1 / 2 mm, 3 seeds: 108 cells, 12 layouts, 12 models.

1. Cells only: layouts and models are cached first, then ``cells/`` is
   emptied and the cells recomputed with ``jobs=1`` (BLAS threads as
   they come, then limited to one: one core), and with ``jobs=2`` (loky,
   one BLAS thread per worker, workers started beforehand: their start-up
   is printed on its own).
2. End to end (layouts, models and cells from an empty folder), serial and 2 jobs.

Prints seconds, cells per second and the speed-up (2 cores: ideal 2×).
Run: ``python benchmarks/bench_study.py`` from the repository root.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

from mocaptools.study import load_config, run_study

CONFIG = """\
[study]
name = "bench"
actors = ["sample:0", "sample:1"]
takes = ["performance:11"]
seeds = [0, 1, 2]
take_seconds = 10.0
[rom]
seconds = 30.0
[layouts]
methods = ["kmeans", "greedy", "robust"]
n_markers = [12, 20]
[solvers]
names = ["prior"]
[[noise]]
name = "jitter"
sigma_mm = 0.5
[[noise]]
name = "misplacement"
levels.sigma_mm = [0.0, 1.0, 2.0]
"""


def _imports() -> int:
    import mocaptools.simulate  # noqa: F401 - what a cell needs, imported once per worker
    import mocaptools.evaluate  # noqa: F401
    import mocaptools.solve.model  # noqa: F401
    import mocaptools.study.run  # noqa: F401

    return os.getpid()


def start_workers(jobs: int) -> float:
    """Seconds to start ``jobs`` loky workers and import what a cell needs in each."""
    from joblib import Parallel, delayed

    t = time.perf_counter()
    Parallel(n_jobs=jobs, backend="loky")(delayed(_imports)() for _ in range(4 * jobs))
    return time.perf_counter() - t


def timed(cfg, root: Path, jobs: int) -> tuple[float, int]:
    t = time.perf_counter()
    run = run_study(cfg, root, jobs=jobs, report=False)
    return time.perf_counter() - t, run.computed


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "bench.toml").write_text(CONFIG, encoding="utf-8")
        cfg = load_config(tmp / "bench.toml")
        n = len(cfg.cells())
        print(f"sweep: {n} cells, {len(cfg.actors) * len(cfg.layouts)} layouts and models, sample rig, prior solver")

        print("\n1. cells only (layouts and models cached)")
        root = tmp / "cached"
        run_study(cfg, root, jobs=1, report=False)
        rates = {}
        print(f"   starting 2 loky workers (imports included): {start_workers(2):.2f} s, not counted below")
        for label, jobs, blas in (("serial", 1, None), ("serial, 1 BLAS thread", 1, 1), ("2 jobs", 2, None)):
            shutil.rmtree(root / "cells")
            with threadpool_limits(blas):
                seconds, done = timed(cfg, root, jobs)
            rates[label] = done / seconds
            print(f"   {label:22s}: {done} cells in {seconds:6.2f} s = {rates[label]:6.2f} cells/s")
        print(f"   speed-up 2 jobs / serial: {rates['2 jobs'] / rates['serial']:.2f}x; "
              f"/ serial on one BLAS thread (one core): {rates['2 jobs'] / rates['serial, 1 BLAS thread']:.2f}x")

        print("\n2. end to end (empty folder: layouts, models, cells)")
        ends = {}
        for jobs in (1, 2):
            seconds, done = timed(cfg, tmp / f"fresh{jobs}", jobs)
            ends[jobs] = seconds
            print(f"   jobs={jobs}: {seconds:6.2f} s = {done / seconds:6.2f} cells/s")
        print(f"   speed-up 2 jobs / serial: {ends[1] / ends[2]:.2f}x")


if __name__ == "__main__":
    main()
