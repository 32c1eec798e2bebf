"""Where ``mocaptools solve`` spends its CPU time, step by step (issue 13).

Runs ``mocaptools solve TAKE --model MODEL -o OUT`` in this process under
cProfile with the process-time clock (so that other processes on a shared
machine do not count) and prints the cumulative CPU seconds of the
session's steps, summed over the chunks. The start-up (importing what
``solve`` imports) is measured first, in a separate process, without the
profiler, whose overhead on import-time code is several-fold::

    python benchmarks/profile_solve.py /tmp/bc13/take.c3d /tmp/bc13/prior.npz

(the bench take and models of ``benchmarks/bench_capture.py -o /tmp/bc13``).
The rows overlap (the pose refits contain solves and pose smoothing); the
profiler adds some 10 % to numpy-heavy code.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

IMPORTS = ("mocaptools.cli.main", "mocaptools.session", "mocaptools.solve.model", "mocaptools.io.gltf",
           "mocaptools.io.c3d", "mocaptools.capture.labels", "mocaptools.solve.rigaware", "mocaptools.solve.sogp")
#: (label, module path suffix, function name): cumulative CPU time of each.
STEPS = (
    ("model and rig (load_session_model)", "session/model.py", "load_session_model"),
    ("C3D read (iter_markers)", "io/c3d.py", "iter_markers"),
    ("head poses (_head_poses: stabilise)", "session/steps.py", "_head_poses"),
    ("gap fill (fill_gaps)", "capture/gaps.py", "fill_gaps"),
    ("pose refinement (refine_poses)", "capture/stabilise.py", "refine_poses"),
    ("pose smoothing (smoothing_correction)", "session/steps.py", "smoothing_correction"),
    ("pose refits and the last solve (_pose_refits)", "session/steps.py", "_pose_refits"),
    ("all per-chunk work (_process)", "session/stream.py", "_process"),
    ("glTF write (write_curves)", "io/gltf/write.py", "write_curves"),
    ("summary (_finish)", "session/stream.py", "_finish"),
)


def startup_cpu() -> float:
    """CPU seconds (user + system) of a fresh interpreter importing what ``solve`` imports."""
    code = "import resource, " + ", ".join(IMPORTS) + "; r = resource.getrusage(resource.RUSAGE_SELF); " \
           "print(r.ru_utime + r.ru_stime)"
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("take", type=Path)
    ap.add_argument("model", type=Path)
    ap.add_argument("-o", "--out", type=Path, default=None, help="output curves (default: a temporary .glb)")
    args = ap.parse_args()
    start = startup_cpu()
    import importlib

    for name in IMPORTS:
        importlib.import_module(name)
    from mocaptools.cli.main import cli

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "out.glb"
        prof = cProfile.Profile(time.process_time)
        t0 = time.process_time()
        prof.enable()
        try:
            cli(["solve", str(args.take), "--model", str(args.model), "-o", str(out)], standalone_mode=False)
        finally:
            prof.disable()
        total = time.process_time() - t0
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tt, ct, callers)

    def cum(suffix: str, name: str) -> float:
        return sum(v[3] for k, v in stats.items() if k[0].endswith(suffix) and k[2] == name)

    first = sum(cv[3] for k, v in stats.items() if k[0].endswith("session/steps.py") and k[2] == "_robust_predict"
                for caller, cv in v[4].items() if caller[2] == "_process")
    print(f"{args.model.name} on {args.take.name}: start-up {start:.2f} CPU s (own process); "
          f"the command {total:.2f} CPU s under the profiler")
    rows = [(label, cum(suffix, name)) for label, suffix, name in STEPS]
    rows.insert(6, ("first robust solve (_robust_predict in _process)", first))
    for label, sec in rows:
        print(f"  {label:50s} {sec:7.2f} s  {100 * sec / total:5.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
