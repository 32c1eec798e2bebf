"""The review page of a 10-minute 120 Hz take: how long it takes to open, and its size.

A 10-minute take (72,000 frames) of the facerobot35-like layout (35 markers;
jitter 0.1 mm, gaps, label swaps, head motion) on ICT actor_A (53 shapes)
when ../shared is present, else on the bundled sample rig (24 shapes), is
solved by ``mocaptools solve --report`` and reviewed by ``mocaptools review``.

- Open time: navigation start → the first frame drawn (``window.review.loadMs``,
  the page's own ``performance.now()`` when it is ready) in headless Chromium
  with software WebGL, median of 3 opens. Target ≤ 3 s. Baseline in the same
  run: the page of a 6-second take of the same rig (browser start-up, three.js,
  shader compilation: what does not grow with the take), and the floor of any
  three.js page: the same vendored modules drawing one lit sphere. Also printed: the CPU
  time all of Chromium's processes spent on an open, which other jobs on the
  machine do not inflate as they do the wall time.
- Size: the page against the glb plus the marker data (the C3D file). Target ≤ 3×.

Run: ``python benchmarks/bench_review.py [--keep DIR]`` (needs Chromium, see
tests/README.md); ``--keep`` keeps the simulated sessions in DIR and reuses them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, ict_rig

sys.path.insert(0, str(ROOT / "tests"))  # the tests' session maker: the same simulated take the tests review

RATE = 120.0
MINUTES = 10.0
OPENS = 3
TARGET_S = 3.0
TARGET_SIZE = 3.0


def _review(paths: dict[str, Path], out: Path) -> float:
    from cli_helpers import run

    t = time.perf_counter()
    result = run("review", paths["take"], paths["solved"], "-o", out, "--report", paths["report"])
    if result.exit_code != 0:
        raise SystemExit(result.output)
    return time.perf_counter() - t


MINIMAL = """<!doctype html><html><body style="margin:0"><script type="importmap">IMPORTMAP</script>
<script type="module">
import * as THREE from 'three';
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setSize(innerWidth, innerHeight);
document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene(), camera = new THREE.PerspectiveCamera(30, innerWidth / innerHeight, 0.01, 10);
camera.position.z = 3;
scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2));
scene.add(new THREE.Mesh(new THREE.SphereGeometry(0.5, 64, 32), new THREE.MeshLambertMaterial({ color: 0xd8b8a0 })));
renderer.render(scene, camera);
window.review = { ready: true, loadMs: performance.now() };
</script></body></html>"""


def _minimal_page(path: Path) -> Path:
    """The floor of any three.js page: the same vendored modules, one lit sphere drawn once."""
    from mocaptools.review.page import import_map

    path.write_text(MINIMAL.replace("IMPORTMAP", import_map()), encoding="utf-8")
    return path


def _tree_cpu(pid: int) -> float:
    """CPU seconds (user + system, reaped children included) of a process and its live descendants (Linux)."""
    tick = os.sysconf("SC_CLK_TCK")
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += sum(int(x) for x in fields[11:15]) / tick
            todo += [int(c) for t in os.listdir(f"/proc/{p}/task")
                     for c in Path(f"/proc/{p}/task/{t}/children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def _open_times(page: Path) -> tuple[list[float], list[float]]:
    """Seconds to the first frame drawn, and CPU seconds Chromium spent on it, for each open."""
    from mocaptools.review.chromium import Chromium

    times, cpu = [], []
    with Chromium(width=1280, height=760) as browser:
        for _ in range(OPENS):
            browser.open("about:blank")
            before = _tree_cpu(browser.proc.pid)
            browser.open(page.as_uri(), ready="window.review && window.review.ready", timeout=120)
            cpu.append(_tree_cpu(browser.proc.pid) - before)
            times.append(browser.evaluate("window.review.loadMs") / 1000)
    return times, cpu


def _session(folder: Path, rig, **kw) -> dict[str, Path]:
    from review_helpers import make_session

    names = {"rig": "rig.glb", "layout": "layout.json", "model": "model.npz", "take": "take.c3d",
             "solved": "take.glb", "report": "report.json"}
    if all((folder / f).exists() for f in names.values()):
        return {k: folder / f for k, f in names.items()}
    return make_session(folder, rig=rig, **kw)


def main() -> None:
    from mocaptools.review.chromium import find_chromium

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the sessions in this folder")
    args = parser.parse_args()
    if find_chromium() is None:
        raise SystemExit("no Chromium: apt-get install chromium (or set MOCAPTOOLS_CHROMIUM)")
    rig = ict_rig()
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.keep or Path(scratch)
        t = time.perf_counter()
        long = _session(tmp / "long", rig, seconds=MINUTES * 60, rate=RATE, swaps=20)
        short = _session(tmp / "short", rig, seconds=6.0, rate=RATE)
        print(f"rig: {'ICT actor_A' if rig is not None else 'bundled sample'}; sessions ready in "
              f"{time.perf_counter() - t:.1f} s", flush=True)
        write_s = _review(long, tmp / "long.html")
        _review(short, tmp / "short.html")
        floor_runs, floor_cpu = _open_times(_minimal_page(tmp / "minimal.html"))
        base_runs, base_cpu = _open_times(tmp / "short.html")
        base = statistics.median(base_runs)
        opens, cpu = _open_times(tmp / "long.html")
        page = (tmp / "long.html").stat().st_size
        glb, c3d = long["solved"].stat().st_size, long["take"].stat().st_size
        frames = int(round(MINUTES * 60 * RATE))
        print(f"take: ~{frames:,} frames at {RATE:g} Hz; glb {glb / 1e6:.1f} MB, C3D {c3d / 1e6:.1f} MB")
        print(f"mocaptools review: {write_s:.1f} s to write the page")
        print(f"page size: {page / 1e6:.1f} MB = {page / (glb + c3d):.2f}x (glb + C3D)  [target <= {TARGET_SIZE:g}x]")
        med = statistics.median(opens)
        print(f"open in headless Chromium: median {med:.2f} s (runs {', '.join(f'{x:.2f}' for x in opens)})  "
              f"[target <= {TARGET_S:g} s]")
        print(f"CPU time Chromium spent opening it (all its processes): median {statistics.median(cpu):.2f} s; "
              f"6-second take page {statistics.median(base_cpu):.2f} s; one-sphere three.js page "
              f"{statistics.median(floor_cpu):.2f} s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"floor, a three.js page drawing one sphere (same modules, same browser): median "
              f"{statistics.median(floor_runs):.2f} s (runs {', '.join(f'{x:.2f}' for x in floor_runs)})")
        print(f"baseline, 6-second take page: median {base:.2f} s (runs {', '.join(f'{x:.2f}' for x in base_runs)}); "
              f"the 10-minute take adds {med - base:.2f} s ({med / base:.1f}x)")


if __name__ == "__main__":
    main()
