"""End-to-end ``solve`` throughput and the memory of a 1-hour session.

1. Throughput: a 2-minute simulated take at 120 Hz (60 markers of the
   sign3d60-like layout on ICT actor_A, 53 shapes; jitter 0.1 mm, gaps, head
   motion) is converted as ``mocaptools solve`` does it — read the C3D,
   match labels, stabilise, fill gaps, solve, write the glTF animation and
   the head BVH. Target: ≥ 12,000 frames/s (100× real time). Loading the
   model and the rig is a fixed cost, printed apart. Baselines
   measured in the same run: the bare model prediction on the same frames
   (complete, noise-free markers), and reading the C3D alone (the chunked
   memory-mapped reader ``solve`` uses).
2. Memory: a 1-hour session (432,000 frames × 60 markers, made by tiling the
   simulated take forwards and backwards into a C3D file in a temporary
   folder) is solved to a glTF file in a subprocess; its peak resident
   memory (``VmHWM``, the high-water mark of its own address space; ``ru_maxrss``
   would include the parent's, as it survives ``exec``) must stay ≤ 1 GB. Baseline: the peak of a
   subprocess that only loads the model and the rig.

Uses ICT actor_A from ../shared when present, else the bundled sample rig.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, best_time, ict_rig

RATE = 120.0
TAKE_SECONDS = 120.0
HOUR_FRAMES = int(3600 * RATE)
TARGET_FPS = 12_000
TARGET_MB = 1000.0
EZC3D_LIMIT = 65_536  # the base file is longer than 65,535 frames, so the writer adds POINT:LONG_FRAMES


def _setup(tmp: Path):
    from mocaptools import io, synth
    from mocaptools.capture import Gaps, HeadMotion, Jitter, simulate
    from mocaptools.io.c3d import write_markers
    from mocaptools.layout.empirical import place
    from mocaptools.sample import make_sample_rig
    from mocaptools.solve.model import save_model, train_model

    rig = ict_rig() or make_sample_rig()
    rig_path = io.write_rig(rig, tmp / "rig.glb")
    layout = place("sign3d60-like", rig)
    rom = synth.rom(rig.shape_names, seconds=100, fps=30, seed=0)
    model = train_model(rig, layout, rom, solver="sogp", rig_path=str(rig_path))
    model_path = save_model(model, tmp / "model.npz")
    perf = synth.performance(rig.shape_names, seconds=TAKE_SECONDS, fps=30, seed=1)
    take, truth = simulate(rig, layout, perf, noise=[Jitter(0.1), Gaps(200, 20), HeadMotion(5, 10)], rate=RATE, seed=0)
    take_path = write_markers(take, tmp / "take.c3d")
    return rig, rig_path, layout, model, model_path, take, truth, take_path


def _timed(fn, repeat: int = 3) -> tuple[float, float]:
    """Best wall time and best CPU time (seconds, this process) of ``repeat`` calls."""
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu


def _solve_once(take_path: Path, model, rig, out_dir: Path) -> int:
    """What ``mocaptools solve TAKE --model M -o OUT.glb --bvh HEAD.bvh`` runs after loading the model."""
    from mocaptools import io
    from mocaptools.capture.session import convert
    from mocaptools.io.bvh import write_head_bvh

    session = convert(take_path, model)
    io.write_curves(session.curves, out_dir / "curves.glb", rig=rig)
    write_head_bvh(session.head, out_dir / "head.bvh")
    return session.curves.n_frames


def _load(model_path: Path, rig_path: Path):
    from mocaptools.capture.session import load_session_model

    return load_session_model(model_path, rig_path, need_rig=True)


# -- a 1-hour C3D without holding it in memory ---------------------------------------
def _param_value_offset(buf: bytes, group: str, name: str) -> int:
    """Byte offset of the first value of parameter GROUP:NAME in a C3D file's parameter section (Intel)."""
    start = (buf[0] - 1) * 512
    ids: dict[int, str] = {}
    p = start + 4
    found = []
    while p + 4 <= len(buf):
        nchars, gid = struct.unpack("bb", buf[p : p + 2])
        if nchars == 0 or gid == 0:
            break
        q = p + 2 + abs(nchars)
        rec = buf[p + 2 : q].decode("latin-1").upper()
        (offset,) = struct.unpack("<h", buf[q : q + 2])
        if gid < 0:
            ids[-gid] = rec
        else:
            found.append((gid, rec, q + 4 + buf[q + 3]))
        if offset == 0:
            break
        p = q + offset
    for gid, rec, value_at in found:
        if ids.get(gid) == group and rec == name:
            return value_at
    raise KeyError(f"{group}:{name}")


def _hour_c3d(take, path: Path) -> int:
    """Write a 1-hour C3D: the take tiled forwards and backwards (continuous motion), streamed to disk.

    The project's writer makes the first 65,536 frames (header, parameters,
    ``POINT:LONG_FRAMES``); the remaining frames are appended as raw records
    copied from those, and the frame-count parameters patched.
    """
    from mocaptools.io.c3d import _plan, _read_head, write_markers
    from mocaptools.markers import MarkerTake

    n0 = take.n_frames
    order = np.concatenate([np.arange(n0), np.arange(n0)[::-1]])
    idx = np.resize(order, EZC3D_LIMIT)
    base = MarkerTake(take.positions[idx], take.labels, take.rate, {"layout": take.meta.get("layout")})
    write_markers(base, path)
    del base
    buf, size = _read_head(path)
    _, plan = _plan(buf, path, size)
    frame_bytes = plan.frame_words * 4
    data_end = plan.data_offset + EZC3D_LIMIT * frame_bytes
    raw = np.fromfile(path, dtype=np.uint8, count=data_end - plan.data_offset, offset=plan.data_offset).reshape(EZC3D_LIMIT, frame_bytes)
    with open(path, "r+b") as f:
        f.truncate(data_end)
        f.seek(data_end)
        done = EZC3D_LIMIT
        period = order.size
        while done < HOUR_FRAMES:
            k = min(16384, HOUR_FRAMES - done)
            f.write(raw[np.arange(done, done + k) % period].tobytes())  # base frame j is take frame order[j % period]
            done += k
        long_at = _param_value_offset(buf, "POINT", "LONG_FRAMES")
        end_at = _param_value_offset(buf, "TRIAL", "ACTUAL_END_FIELD")
        f.seek(long_at)
        f.write(struct.pack("<f", float(HOUR_FRAMES)))
        lo, hi = HOUR_FRAMES & 0xFFFF, HOUR_FRAMES >> 16
        f.seek(end_at)
        f.write(struct.pack("<hh", lo - 65536 if lo > 32767 else lo, hi))
    return HOUR_FRAMES


_CHILD = """
import sys, json, time
sys.path.insert(0, {bench!r})
from pathlib import Path
t = time.perf_counter()
from bench_capture import _load, _solve_once
model, rig = _load(Path({model!r}), Path({rig!r}))
n = _solve_once(Path({take!r}), model, rig, Path({out!r})) if {solve} else 0
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0].split()[1]
print(json.dumps({{"peak_mb": int(hwm) / 1024, "frames": n, "seconds": time.perf_counter() - t}}))
"""


def _child(solve: bool, take: Path, model: Path, rig: Path, out: Path) -> dict:
    code = _CHILD.format(bench=str(Path(__file__).parent), solve=solve, take=str(take), model=str(model),
                         rig=str(rig), out=str(out))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    from mocaptools.capture.session import convert
    from mocaptools.io.c3d import iter_markers

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rig, rig_path, layout, model, model_path, take, truth, take_path = _setup(tmp)
        n = take.n_frames
        print(f"rig {rig.name}: {rig.n_shapes} shapes; layout {layout.name}: {len(layout)} markers; "
              f"take {n:,} frames at {RATE:g} Hz ({TAKE_SECONDS:g} s)")
        t_load, (sm, rig_read) = best_time(lambda: _load(model_path, rig_path))
        clean = truth.clean
        t_pred, _ = best_time(lambda: sm.predict(clean))
        t_read, _ = best_time(lambda: [c.n_frames for c in iter_markers(take_path)])
        t_conv, _ = best_time(lambda: convert(take_path, sm))
        out = tmp / "out"
        out.mkdir()
        t_e2e, cpu_e2e = _timed(lambda: _solve_once(take_path, sm, rig_read, out))
        fps = n / t_e2e
        print(f"bare model predict (baseline)   {n / t_pred:12,.0f} frames/s")
        print(f"read C3D alone (chunked)        {n / t_read:12,.0f} frames/s")
        print(f"convert (read..solve, no write) {n / t_conv:12,.0f} frames/s")
        print(f"end-to-end solve + glb + bvh    {fps:12,.0f} frames/s   = {fps / RATE:,.0f}x real time   "
              f"{fps / (n / t_pred):.2f}x the bare predict   target >= {TARGET_FPS:,}: {'PASS' if fps >= TARGET_FPS else 'FAIL'}")
        print(f"  the same per CPU second          {n / cpu_e2e:12,.0f} frames/s   (wall time counts other processes "
              f"on a shared machine; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
        print(f"  plus a fixed {t_load:.2f} s to load the model and the rig")

        hour = tmp / "hour.c3d"
        t = time.perf_counter()
        _hour_c3d(take, hour)
        print(f"1-hour C3D: {HOUR_FRAMES:,} frames x {take.n_markers} markers, {hour.stat().st_size / 1e6:,.0f} MB "
              f"(written in {time.perf_counter() - t:.1f} s)")
        base = _child(False, hour, model_path, rig_path, out)
        run = _child(True, hour, model_path, rig_path, out)
        assert run["frames"] == HOUR_FRAMES, run
        mb = run["peak_mb"]
        print(f"peak RSS, load model + rig only (baseline) {base['peak_mb']:8.0f} MB")
        print(f"peak RSS, solve 1 hour to glb + bvh        {mb:8.0f} MB   (+{mb - base['peak_mb']:.0f} MB; "
              f"{run['seconds']:.1f} s = {HOUR_FRAMES / run['seconds']:,.0f} frames/s)   "
              f"target <= {TARGET_MB:,.0f} MB: {'PASS' if mb <= TARGET_MB else 'FAIL'}")


if __name__ == "__main__":
    main()
