"""End-to-end ``solve`` through the CLI, as a user runs it, for every rig-aware and learned solver (issue 13).

The take: a 10-minute 120 Hz performance (72,000 frames) of ICT actor_C
(``synth.performance``, seed 1), 60 K-means markers from ``layout kmeans``
(no stabilisation markers: the usual case; ``--stable`` adds the forehead,
temples and nose bridge, counted in the 60), 0.1 mm seeded jitter, 53
shapes. Every step is the command a user types::

    mocaptools curves rom RIG -o rom.json
    mocaptools layout kmeans RIG --rom rom.json -k 60 -o layout.json
    mocaptools train RIG layout.json --rom rom.json --solver S -o S.npz
    /usr/bin/time mocaptools solve take.c3d --model S.npz -o S.glb

and ``solve`` is timed as a process (CLI start-up, reading, writing
included), with its peak memory (every process of it: ``solve`` forks a
worker per core; see :func:`timed_cli`). The baseline measured in the same run is
scipy's ``lsq_linear`` (BVLS) per frame on the same markers and the lsq
model's rig: the targets are ≥ 15,000 frames/s and ≥ 100× that rate for
sogp, lsq and prior, peak memory ≤ 1 GB for the 10-minute take and for a
1-hour take (the 10-minute take tiled forwards and backwards, ``--hour``).
The vertex RMS (mm, every vertex and frame) of each solve against the
simulation's truth is printed so that a speed change can be checked for
accuracy. So is what ``solve`` costs besides solving, timed the same way
(:func:`io_floor`: start-up, model and rig, reading, writing): the time
the 100× target leaves to the solve itself is what remains of its budget.

    python benchmarks/bench_capture.py -o /tmp/bc13                 # 10-minute take
    python benchmarks/bench_capture.py -o /tmp/bc13 --hour          # and the 1-hour take
    python benchmarks/bench_capture.py -o /tmp/bc13s --stable       # with stabilisation markers

The work folder keeps the rig's files, models and takes (resumable); the
timings are measured again on every run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _common import SHARED, cache_bytecode

RATE = 120.0
TAKE_SECONDS = 600.0
HOUR_FRAMES = int(3600 * RATE)
TARGET_FPS = 15_000
TARGET_RATIO = 100.0
TARGET_MB = 1000.0
EZC3D_LIMIT = 65_536  # the base file is longer than 65,535 frames, so the writer adds POINT:LONG_FRAMES
SOLVERS = ("sogp", "lsq", "prior")
STABLE_SITES = ("forehead", "temple_R", "temple_L", "nose_bridge")
ANCHOR_FRAMES = 300


def mocaptools(*args) -> None:
    exe = Path(sys.executable).with_name("mocaptools")
    subprocess.run([str(exe), *map(str, args)], check=True, stdout=subprocess.DEVNULL)


def timed_cli(*args) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (user + system, the workers' included) and peak memory (MB) of ``mocaptools
    ARGS`` as a process (``/usr/bin/time``).

    ``solve`` forks worker processes, and ``/usr/bin/time`` reports the
    largest single process's peak; the peak here is the larger of that and
    the sum of every process's proportional set size (PSS: pages shared by
    the forked processes counted once in all), sampled every 50 ms in a
    second run (reading ``/proc`` that often slows the command it watches,
    so the times come from a run that is not watched).

    On a shared machine the wall time counts the other processes; the CPU
    time is what the command itself spent.
    """
    return timed(Path(sys.executable).with_name("mocaptools"), *args)


def timed(*command) -> tuple[float, float, float]:
    """:func:`timed_cli` of any command."""
    cmd = ["/usr/bin/time", "-f", "TIME %e %M %U %S", *map(str, command)]
    res = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, command))}: {res.stderr.strip().splitlines()[-3:]}")
    line = [l for l in res.stderr.splitlines() if l.startswith("TIME ")][-1].split()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tree_kb = 0
    while proc.poll() is None:
        tree_kb = max(tree_kb, _tree_pss_kb(proc.pid))
        time.sleep(0.05)
    return float(line[1]), float(line[3]) + float(line[4]), max(float(line[2]), tree_kb) / 1024


def _tree_pss_kb(pid: int) -> int:
    """Proportional set size (kB) of a process and its descendants (Linux ``/proc``; 0 elsewhere or once gone)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                total += next((int(l.split()[1]) for l in f if l.startswith("Pss:")), 0)
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except (OSError, ValueError):
            continue
    return total


def prepare(out: Path, rig_path: Path, stable: bool) -> None:
    """ROM, layout, models and the 10-minute take (each made once)."""
    from mocaptools import synth
    from mocaptools.simulate import Jitter, simulate
    from mocaptools.io import read_rig
    from mocaptools.io.c3d import write_markers
    from mocaptools.layout import Layout

    out.mkdir(parents=True, exist_ok=True)
    if not (out / "rom.json").exists():
        mocaptools("curves", "rom", rig_path, "-o", out / "rom.json")
    if not (out / "layout.json").exists():
        extra = [a for s in STABLE_SITES for a in ("--stabilisation", s)] if stable else []
        mocaptools("layout", "kmeans", rig_path, "--rom", out / "rom.json", "-k", 60, "-o", out / "layout.json", *extra)
    for s in SOLVERS:
        if not (out / f"{s}.npz").exists():
            mocaptools("train", rig_path, out / "layout.json", "--rom", out / "rom.json", "--solver", s, "-o",
                       out / f"{s}.npz")
    if not (out / "take.c3d").exists():
        rig = read_rig(rig_path)
        layout = Layout.load(out / "layout.json")
        perf = synth.performance(rig.shape_names, seconds=TAKE_SECONDS, fps=30, seed=1)
        take, truth = simulate(rig, layout, perf, noise=[Jitter(0.1)], rate=RATE, seed=0)
        np.savez(out / "truth.npz", weights=truth.curves.weights.astype(np.float32), clean=truth.clean.astype(np.float32))
        write_markers(take, out / "take.c3d")


def io_floor(take: Path, model: Path, out: Path) -> None:
    """What ``mocaptools solve TAKE --model MODEL -o OUT.glb`` does besides solving: the CLI's start-up and the
    session's imports, the model and its rig loaded, every chunk of the take read, curves of its length written
    (zero weights, head channels). Run as its own process (``--io-floor``) and timed as the solves are."""
    from mocaptools.cli.main import cli  # noqa: F401  (the start-up a user's command pays)
    from mocaptools import io
    from mocaptools.curves import Curves
    from mocaptools.io.c3d import iter_markers
    from mocaptools.session import load_session_model
    from mocaptools.session.stream import CHUNK_FRAMES

    session_model, rig = load_session_model(model, None, need_rig=True)
    n = sum(chunk.n_frames for chunk in iter_markers(take, chunk_frames=CHUNK_FRAMES))  # as solve reads it
    channels = {k: np.zeros(n) for k in ("HeadYaw", "HeadPitch", "HeadRoll")}
    W = np.zeros((n, len(session_model.shape_names)))
    io.write_curves(Curves(W, list(session_model.shape_names), RATE, None, channels, {}), out, rig=rig)


def vertex_rms_mm(rig, W: np.ndarray, truth: np.ndarray) -> float:
    D = rig.deltas.reshape(rig.n_shapes, -1).astype(np.float64)
    dW = np.asarray(W, dtype=np.float64) - truth
    return 1000 * float(np.sqrt(np.einsum("nl,lm,nm->", dW, D @ D.T, dW) / (dW.shape[0] * rig.n_vertices)))


def anchor_fps(out: Path) -> tuple[float, float]:
    """Frames per second and per CPU second of scipy's ``lsq_linear`` (BVLS) per frame on the lsq model's rig and
    the take's markers (the solves alone: not the model's and the markers' loading).

    BLAS runs on one thread, as in the project's own small solves: two
    OpenBLAS threads on a 180×53 least squares are 30× slower as soon as
    another process holds a core, which made the baseline swing with the load.
    """
    from scipy.optimize import lsq_linear
    from threadpoolctl import threadpool_limits

    from mocaptools.solve.model import load_model

    model = load_model(out / "lsq.npz")
    A, x0 = model.solver.A_, model.solver.x0_
    clean = np.load(out / "truth.npz")["clean"][:ANCHOR_FRAMES].astype(np.float64)
    b = clean.reshape(len(clean), -1) + np.random.default_rng(0).normal(scale=1e-4, size=(len(clean), A.shape[0])) - x0
    with threadpool_limits(limits=1, user_api="blas"):
        t, c = time.perf_counter(), time.process_time()
        for row in b:
            lsq_linear(A, row, bounds=(0, 1), method="bvls", tol=1e-12)
        return len(b) / (time.perf_counter() - t), len(b) / (time.process_time() - c)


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
    """Write a 1-hour C3D: the take (up to 32,768 frames of it) tiled forwards and backwards (continuous
    motion), streamed to disk.

    The project's writer makes the first 65,536 frames (header, parameters,
    ``POINT:LONG_FRAMES``); the remaining frames are appended as raw records
    copied from those, and the frame-count parameters patched.
    """
    from mocaptools.io.c3d import _plan, _read_head, write_markers
    from mocaptools.markers import MarkerTake

    n0 = min(take.n_frames, EZC3D_LIMIT // 2)  # one forward-backward period fits the base file's frames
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



def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, help="work folder (models and takes are kept; required)")
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=SOLVERS)
    ap.add_argument("--stable", action="store_true", help="a layout with 4 stabilisation markers (of the 60)")
    ap.add_argument("--hour", action="store_true", help="also the 1-hour take's time and peak memory")
    ap.add_argument("--actor", default="actor_C")
    ap.add_argument("--io-floor", nargs=3, type=Path, metavar=("TAKE", "MODEL", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.io_floor:
        io_floor(*args.io_floor)
        return 0
    if args.out is None:
        ap.error("the following arguments are required: -o/--out")
    from mocaptools.io import read_curves, read_rig

    rig_path = SHARED / "ict-facekit" / f"{args.actor}.glb"
    if not rig_path.exists():
        print(f"{rig_path} is absent: this benchmark needs the ICT rigs in ../shared/data")
        return 1
    out = args.out
    prepare(out, rig_path, args.stable)
    cache_bytecode()
    rig = read_rig(rig_path)
    truth = np.load(out / "truth.npz")["weights"]
    n = truth.shape[0]
    print(f"{args.actor}: {rig.n_shapes} shapes; K-means 60{' with ' + str(len(STABLE_SITES)) + ' stabilisation markers' if args.stable else ', no stabilisation markers'}; "
          f"take {n:,} frames at {RATE:g} Hz, 0.1 mm jitter; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    ref, ref_cpu = anchor_fps(out)
    print(f"baseline: scipy lsq_linear (bvls) per frame   {ref:10,.0f} frames/s ({ref_cpu:,.0f} per CPU second)")
    floor, _, _ = timed(sys.executable, Path(__file__).resolve(), "--io-floor", out / "take.c3d", out / "sogp.npz",
                        out / "floor.glb")
    (out / "floor.glb").unlink(missing_ok=True)
    print(f"reading and writing alone (start-up, model and rig, every chunk read, the curves written) {floor:5.2f} s "
          f"{n / floor:10,.0f} frames/s {n / floor / ref:6.0f}x scipy: 100x scipy leaves {n / (TARGET_RATIO * ref) - floor:.2f} s "
          "to solve the take")
    ok = True
    for s in args.solvers:
        glb = out / f"{s}.glb"
        glb.unlink(missing_ok=True)
        wall, cpu, mb = timed_cli("solve", out / "take.c3d", "--model", out / f"{s}.npz", "-o", glb)
        W = read_curves(glb).conform(rig.shape_names).weights
        fps = n / wall
        good = fps >= TARGET_FPS and fps / ref >= TARGET_RATIO and mb <= TARGET_MB
        ok &= good
        print(f"solve, {s:6s} model {wall:7.2f} s {fps:10,.0f} frames/s  {fps / ref:6.0f}x scipy  "
              f"(CPU {cpu:6.2f} s: {n / cpu:8,.0f} frames per CPU second)  peak memory {mb:6.0f} MB  "
              f"vertex RMS {vertex_rms_mm(rig, W, truth):.4f} mm  {'PASS' if good else 'FAIL'}")
    if args.hour:
        from mocaptools.io.c3d import read_markers

        hour = out / "hour.c3d"
        if not hour.exists():  # written under another name and renamed when whole: an interrupted run leaves no part
            part = out / "hour.part.c3d"
            _hour_c3d(read_markers(out / "take.c3d"), part)
            part.rename(hour)
        for s in args.solvers:
            glb = out / f"{s}-hour.glb"
            glb.unlink(missing_ok=True)
            wall, cpu, mb = timed_cli("solve", hour, "--model", out / f"{s}.npz", "-o", glb)
            glb.unlink(missing_ok=True)
            good = mb <= TARGET_MB
            ok &= good
            print(f"1-hour take ({HOUR_FRAMES:,} frames), {s:6s} {wall:7.1f} s {HOUR_FRAMES / wall:10,.0f} frames/s  "
                  f"(CPU {cpu:6.1f} s: {HOUR_FRAMES / cpu:8,.0f} frames per CPU second)  "
                  f"peak memory {mb:6.0f} MB  (target <= {TARGET_MB:,.0f} MB) {'PASS' if good else 'FAIL'}")
    shutil.rmtree(out / "tmp", ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
