"""The hostile files of issue 15, each run through the CLI in a fresh interpreter: refused, how fast, how much memory.

``python tests/fuzz/run.py`` prints this table before the fuzz run; each
row must say ``refused`` within 5 s and 300 MB RSS (a fresh interpreter with
the CLI imported is about 110 MB of that).
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from harness import Outcome, make_corpus, run_cli


def _glb_parts(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    return doc, data[20 + jlen + 8 :]


def _glb(doc: dict, blob: bytes, raw_json: str | None = None) -> bytes:
    text = (raw_json if raw_json is not None else json.dumps(doc)).encode()
    text += b" " * (-len(text) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    return (struct.pack("<4sII", b"glTF", 2, 28 + len(text) + len(blob)) + struct.pack("<II", len(text), 0x4E4F534A)
            + text + struct.pack("<II", len(blob), 0x004E4942) + blob)


def _external(doc: dict, uri: str, n: int) -> dict:
    d = json.loads(json.dumps(doc))
    d["buffers"].append({"uri": uri, "byteLength": n})
    d["bufferViews"][0]["buffer"] = 1
    return d


def _count(doc: dict, count: int, *, view: bool) -> dict:
    d = json.loads(json.dumps(doc))
    acc = d["accessors"][d["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    acc["count"] = count
    if not view:
        del acc["bufferView"]
    return d


def _indices_without_view(doc: dict) -> dict:
    d = json.loads(json.dumps(doc))
    d["accessors"].append({"componentType": 5125, "type": "SCALAR", "count": 3 * 10**8})
    d["meshes"][0]["primitives"][0]["indices"] = len(d["accessors"]) - 1
    return d


def _bomb(path: Path, gigabytes: float = 2.5) -> None:
    """An .npz whose one member expands a few MB of deflate into ``gigabytes`` of zeros."""
    n = int(gigabytes * 1e9) // 8
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        with zf.open("neutral.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (n,)})
            chunk = bytes(1 << 24)
            left = n * 8
            while left:
                fh.write(chunk[: min(left, len(chunk))])
                left -= min(left, len(chunk))


def cases(work: Path) -> list[tuple[str, list[str], Path]]:
    """(name, argv, case folder) of every hostile input, built under ``work``."""
    corpus = make_corpus(work / "corpus")
    c = corpus["glb"].parent
    doc, blob = _glb_parts(corpus["glb"])
    out: list[tuple[str, list[str], Path]] = []

    def case(name: str, make: Callable[[Path], Path], argv: Callable[[Path, Path], list[str]]) -> None:
        folder = work / "cases" / name
        (folder / "out").mkdir(parents=True)
        out.append((name, argv(make(folder), folder), folder))

    def glb_file(d: dict, raw: str | None = None) -> Callable[[Path], Path]:
        def make(folder: Path) -> Path:
            (folder / "f.glb").write_bytes(_glb(d, blob, raw))
            return folder / "f.glb"
        return make

    def fifo_glb(folder: Path) -> Path:
        os.mkfifo(folder / "pipe.bin")
        (folder / "f.glb").write_bytes(_glb(_external(doc, "pipe.bin", 64), blob))
        return folder / "f.glb"

    rig_info = lambda f, d: ["rig", "info", str(f)]  # noqa: E731
    for label, uri, n in (("uri /etc/passwd", "/etc/passwd", 100), ("uri ../../proc/self/cmdline",
                          "../../proc/self/cmdline", 10), ("uri /dev/zero", "/dev/zero", 10**10)):
        case(label, glb_file(_external(doc, uri, n)), rig_info)
    case("uri FIFO", fifo_glb, rig_info)
    case("3e8 indices, no bufferView", glb_file(_indices_without_view(doc)), rig_info)
    case("1e7 vertices, no bufferView", glb_file(_count(doc, 10**7, view=False)), rig_info)
    case("1e9 vertices, bufferView", glb_file(_count(doc, 10**9, view=True)), rig_info)
    case("glb JSON 1e5 deep", glb_file(doc, json.dumps(doc)[:-1] + ', "extras": ' + "[" * 10**5 + "]" * 10**5 + "}"),
         rig_info)

    def text_file(name: str, text: str) -> Callable[[Path], Path]:
        def make(folder: Path) -> Path:
            (folder / name).write_text(text)
            return folder / name
        return make

    deep = "[" * 10**5 + "]" * 10**5
    overflow = '{"format": "mocaptools.layout", "version": 1, "markers": [{"name": "A", "vertex": 1e309}]}'
    layout_cmd = lambda f, d: ["capture", "simulate", str(c / "rig.glb"), str(f), str(c / "short.json"),  # noqa: E731
                               "-o", str(d / "out" / "o.c3d")]
    curves_cmd = lambda f, d: ["curves", "convert", str(f), str(d / "out" / "o.csv")]  # noqa: E731
    mapping_cmd = lambda f, d: ["curves", "convert", str(c / "short.json"), str(d / "out" / "o.json"),  # noqa: E731
                                "--rig", str(c / "rig.glb"), "--mapping", str(f)]
    for kind, cmd in (("layout", layout_cmd), ("curves", curves_cmd), ("mapping", mapping_cmd)):
        case(f"{kind} JSON 1e5 deep", text_file("f.json", deep), cmd)
        case(f"{kind} JSON 1e309", text_file("f.json", overflow), cmd)
    study_cmd = lambda f, d: ["study", str(f), "-o", str(d / "out" / "s"), "--check"]  # noqa: E731
    base = corpus["toml"].read_text()
    case("study TOML 1e4 deep", text_file("s.toml", base + "x = " + "[" * 10**4 + "]" * 10**4 + "\n"), study_cmd)
    case("study take_seconds = 65535", text_file("s.toml", base.replace("take_seconds = 2.0", "take_seconds = 65535")),
         study_cmd)
    case("study take_seconds = 2^32", text_file("s.toml", base.replace("take_seconds = 2.0",
                                                                        "take_seconds = 4294967296")), study_cmd)

    def bomb(folder: Path) -> Path:
        _bomb(folder / "m.npz")
        return folder / "m.npz"

    case("model npz 2.5 GB bomb", bomb, lambda f, d: ["predict", str(c / "take.c3d"), "--model", str(f),
                                                       "-o", str(d / "out" / "o.json")])

    def dup_label(folder: Path) -> Path:
        data = corpus["c3d"].read_bytes()
        head = data[: 512 * 40]
        (folder / "dup.c3d").write_bytes(head.replace(b"M02", b"M01", 1) + data[512 * 40 :])
        return folder / "dup.c3d"

    case("C3D duplicated label", dup_label, lambda f, d: ["solve", str(f), "--model", str(c / "model.npz"), "--rig",
                                                          str(c / "rig.glb"), "-o", str(d / "out" / "o.json")])
    return out


def run_hostile(work: Path, *, timeout: float = 60.0, mem_mb: float = 4096) -> list[tuple[str, Outcome]]:
    """Each hostile case in a fresh interpreter (``spawn``): its real time and peak RSS."""
    results = []
    for name, argv, folder in cases(work):
        results.append((name, run_cli(argv, folder, mem_mb=mem_mb, timeout=timeout, spawn=True,
                                      outputs=(folder / "out",))))
    return results


def table(results: list[tuple[str, Outcome]]) -> str:
    rows = [f"{'hostile input':<32}{'outcome':>10}{'wall s':>8}{'CPU s':>7}{'RSS MB':>8}  message"]
    for name, o in results:
        msg = (o.output.strip().splitlines() or [""])[-1].split(": ", 2)[-1]  # the problem, without the long path
        rows.append(f"{name:<32}{o.kind:>10}{o.seconds:>8.2f}{o.cpu_seconds:>7.2f}{o.max_rss_mb:>8.0f}  {msg[:110]}")
    return "\n".join(rows)


RACE_STUDY = """[study]
name = "race"
actors = ["sample:0"]
takes = ["performance:5"]
seeds = [0, 1, 2, 3, 4, 5, 6, 7]
take_seconds = 4.0
sample_vertices = 1200

[rom]
seconds = 20.0

[layouts]
methods = ["kmeans", "greedy"]
n_markers = [8, 12]

[solvers]
names = ["ridge"]

[[noise]]
name = "jitter"
levels.sigma_mm = [0.05, 0.5, 1.0]
"""


def _workers(pid: int) -> list[int]:
    mark = f"MOCAPTOOLS_STUDY_PID={pid}".encode()
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != pid:
            try:
                if (mark in (proc / "environ").read_bytes().split(b"\0")
                        and (proc / "stat").read_text().split()[2] != "Z"):
                    out.append(int(proc.name))
            except OSError:
                continue
    return out


def study_races(work: Path) -> list[str]:
    """A second study into a running study's folder, and ``kill -9`` of a running study: what happens, how fast."""
    import signal
    import subprocess
    import sys
    import time

    work.mkdir(parents=True, exist_ok=True)
    cfg = work / "race.toml"
    cfg.write_text(RACE_STUDY)
    lines = []
    for what in ("second study", "kill -9"):
        root = work / what.replace(" ", "-")
        cmd = [sys.executable, "-c", "from mocaptools.cli.main import main; main()", "study", str(cfg), "-o", str(root),
               "--jobs", "2"]
        log = open(work / f"{root.name}.log", "w+b")  # noqa: SIM115 - closed in the finally
        first = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            while first.poll() is None and len(list((root / "cells").glob("*.json")) if (root / "cells").is_dir()
                                               else []) < 3:
                time.sleep(0.02)
            if first.poll() is not None:
                log.seek(0)
                lines.append(f"{what}: the first study ended (exit {first.returncode}) before the race: "
                             f"{log.read().decode(errors='replace')[-300:]}")
            elif what == "second study":
                t0 = time.perf_counter()
                second = subprocess.run(cmd + ["--fresh"], capture_output=True, text=True)
                took = time.perf_counter() - t0
                err = second.stderr.strip().splitlines()
                alive = first.poll() is None
                lines.append(f"second study into a running one: exit {second.returncode} after {took:.2f} s "
                             f"(interpreter start included), {len(err)} line(s): {err[-1] if err else ''}"
                             + ("" if alive else f" [the first study had ended meanwhile, exit {first.returncode}]"))
            else:
                n = len(_workers(first.pid))
                os.kill(first.pid, signal.SIGKILL)
                first.wait()
                t0 = time.perf_counter()
                while _workers(first.pid) and time.perf_counter() - t0 < 10:
                    time.sleep(0.01)
                gone = time.perf_counter() - t0
                time.sleep(0.5)
                parts = list(root.rglob("*.part"))
                lines.append(f"kill -9 of a study with {n} worker processes: {len(_workers(first.pid))} left running "
                             f"after {gone:.2f} s; {len(parts)} .part files left")
        finally:
            for pid in _workers(first.pid) + [first.pid]:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            first.wait()
            log.close()
    return lines


__all__ = ["cases", "run_hostile", "study_races", "table"]
