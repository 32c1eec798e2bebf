"""Full fuzz run: ``python tests/fuzz/run.py`` (300 mutants per format, seed 0); prints the outcome tables.

First the hostile files of issue 15, each in a fresh interpreter (time and
peak RSS; ``--no-hostile`` skips them), then the seeded mutants of every format.

Options: ``--n N`` mutants per format, ``--seed S``, ``--formats glb,c3d,...``,
``--mem-mb`` (memory cap per case), ``--timeout`` (seconds per case),
``--spawn`` (a fresh interpreter per case instead of a fork), ``--work DIR``
(default: a temporary folder; failing mutants are kept in DIR/failures).
Exit status 1 when any case gave a traceback, hang, crash or left an output.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import FORMATS, fuzz  # noqa: E402
from hostile import run_hostile, study_races, table  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--mem-mb", type=float, default=1024)
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--spawn", action="store_true")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--no-hostile", action="store_true", help="skip the table of the issue's hostile files")
    ap.add_argument("--hostile-only", action="store_true", help="only the table of the issue's hostile files")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every failing case")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="mocaptools-fuzz-"))
    t0 = time.perf_counter()
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if a.verbose else None
    bad_hostile = 0
    if not a.no_hostile:
        results = run_hostile(work / "hostile")
        print(table(results), flush=True)
        bad_hostile = sum(o.kind != "refused" or o.seconds > 5 or o.max_rss_mb > 300 for _, o in results)
        print(f"{len(results)} hostile inputs: {bad_hostile} not refused within 5 s (wall) and 300 MB", flush=True)
        for line in study_races(work / "races"):
            print(line, flush=True)
        print(flush=True)
        if a.hostile_only:
            return 1 if bad_hostile else 0
    report = fuzz(work / "fuzz", formats=tuple(a.formats.split(",")), n=a.n, seed=a.seed, mem_mb=a.mem_mb,
                  timeout=a.timeout, spawn=a.spawn, log=log)
    print(report.table())
    print(f"{sum(sum(c.values()) for c in report.counts.values())} cases in {time.perf_counter() - t0:.0f} s, "
          f"seed {a.seed}, memory cap +{a.mem_mb:g} MB, timeout {a.timeout:g} s; {report.n_failed} failed"
          + (f" (mutants kept in {work / 'fuzz' / 'failures'})" if report.n_failed else ""))
    for fmt, i, out in report.failures[:20]:
        last = out.output.strip().splitlines()[-1:] or [""]
        print(f"  {fmt} #{i} {out.kind}: {' '.join(out.argv)[:160]} :: {last[0][:200]}")
    return 1 if report.n_failed or bad_hostile else 0


if __name__ == "__main__":
    sys.exit(main())
