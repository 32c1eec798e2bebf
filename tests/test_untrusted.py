"""Hostile and careless inputs: each case reproduces a failure of issue 15 and checks its refusal.

Every refusal is one error line naming the file and the problem, exit code 1
(bad data) from the CLI, no traceback, nothing read outside the file's folder
and nothing allocated beyond the bytes that back it.
"""

from __future__ import annotations

import json
import os
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run
from gltf_helpers import glb_bytes, grid_rig, read_glb

sys.path.insert(0, str(Path(__file__).parent / "fuzz"))  # the fuzz harness's builders and hostile files
from hostile import RACE_STUDY  # noqa: E402

from mocaptools.errors import ReadError
from mocaptools.io import read_rig, write_rig


@pytest.fixture
def glb(tmp_path) -> tuple[dict, bytes]:
    path = tmp_path / "ok.glb"
    write_rig(grid_rig(), path)
    return read_glb(path)


def _write(path: Path, doc: dict, blob: bytes) -> Path:
    path.write_bytes(glb_bytes(doc, blob))
    return path


def _external(doc: dict, uri: str, n: int) -> dict:
    doc = json.loads(json.dumps(doc))
    doc["buffers"].append({"uri": uri, "byteLength": n})
    doc["bufferViews"][0]["buffer"] = 1
    return doc


# -- 1. external URIs confined to the glTF's folder ---------------------------------------------------------

@pytest.mark.parametrize("uri", ["/etc/passwd", "../../proc/self/cmdline", "/dev/zero", "file:///etc/passwd",
                                 "..%2F..%2Fetc%2Fpasswd"])
def test_buffer_uri_outside_the_folder_is_refused(tmp_path, glb, uri):
    doc, blob = glb
    path = _write(tmp_path / "evil.glb", _external(doc, uri, 10), blob)
    with pytest.raises(ReadError, match=r"evil\.glb: buffer 1 uri .* (not a file next to|points outside)"):
        read_rig(path)


def test_buffer_uri_symlink_out_and_fifo_are_refused(tmp_path, glb):
    doc, blob = glb
    (tmp_path / "out.bin").symlink_to("/etc/passwd")
    with pytest.raises(ReadError, match="points outside the glTF's folder"):
        read_rig(_write(tmp_path / "a.glb", _external(doc, "out.bin", 10), blob))
    os.mkfifo(tmp_path / "pipe.bin")
    with pytest.raises(ReadError, match="is not a regular file"):  # without the fix: blocks forever on open
        read_rig(_write(tmp_path / "b.glb", _external(doc, "pipe.bin", 10), blob))


def test_buffer_file_inside_the_folder_is_read_up_to_byte_length(tmp_path, glb):
    doc, blob = glb
    sub = tmp_path / "bin"
    sub.mkdir()
    (sub / "data.bin").write_bytes(bytes(blob) + b"\xff" * 64)  # longer than byteLength: only byteLength is read
    d = json.loads(json.dumps(doc))
    d["buffers"] = [{"uri": "bin/data.bin", "byteLength": len(blob)}]
    gltf = tmp_path / "ext.gltf"
    gltf.write_text(json.dumps(d))
    assert read_rig(gltf).n_vertices == 9
    from mocaptools.untrusted import read_uri

    assert len(read_uri(gltf, "bin/data.bin", 16, "buffer 0")) == 16
    with pytest.raises(ReadError, match="too short"):
        read_uri(gltf, "bin/data.bin", 10**9, "buffer 0")


# -- 2. accessor counts bounded by the bytes behind them --------------------------------------------------------

def _accessor_count(doc: dict, count: int, *, drop_view: bool) -> dict:
    doc = json.loads(json.dumps(doc))
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    acc["count"] = count
    if drop_view:
        del acc["bufferView"]
    return doc


@pytest.mark.parametrize("count, drop_view", [(10**7, True), (10**9, False), (3 * 10**8, True)])
def test_accessor_count_beyond_its_bytes_is_refused_before_allocating(tmp_path, glb, count, drop_view):
    doc, blob = glb
    path = _write(tmp_path / "big.glb", _accessor_count(doc, count, drop_view=drop_view), blob)
    # without the check: 10^9 allocates 24 GB for positions and deltas before reading the accessor
    with pytest.raises(ReadError, match=r"big\.glb: accessor 0 .*(claims|needs) \d+"):
        read_rig(path)


def test_index_accessor_without_view_is_bounded(tmp_path, glb):
    doc, blob = glb
    d = json.loads(json.dumps(doc))
    d["accessors"].append({"componentType": 5125, "type": "SCALAR", "count": 3 * 10**8})
    d["meshes"][0]["primitives"][0]["indices"] = len(d["accessors"]) - 1
    res = run("rig", "info", _write(tmp_path / "ix.glb", d, blob))
    assert res.exit_code == 1 and "claims 300000000 elements without a bufferView" in res.output


# -- 10. bounded JSON / TOML --------------------------------------------------------------------------------

def test_json_depth_ignores_brackets_in_strings():
    from mocaptools.untrusted import json_depth

    assert json_depth(b'{"a": "[[[[", "b": [[1], {"c": "\\"]]"}]}') == 3
    assert json_depth(b"[" * 5000 + b"]" * 5000) == 5000


@pytest.mark.parametrize("text, message", [
    ("[" * 100_000 + "]" * 100_000, "nested 100000 levels deep"),
    ('{"vertex": 1e309}', "1e309 is out of the range of a float"),
    ('{"vertex": -1e400}', "out of the range of a float"),
])
def test_bounded_json(text, message):
    from mocaptools.untrusted import loads_json

    with pytest.raises(ReadError, match=message):
        loads_json(text, "x.json", "a layout")


@pytest.mark.parametrize("kind, name", [("layout", "layout.json"), ("curves", "c.json"), ("mapping", "map.json")])
def test_deep_and_overflowing_json_through_the_cli(tmp_path, kind, name):
    rig = tmp_path / "rig.glb"
    write_rig(grid_rig(), rig)
    for i, text in enumerate(["[" * 50_000 + "]" * 50_000, '{"format": "mocaptools.layout", "vertex": 1e309}']):
        bad = tmp_path / f"{i}{name}"
        bad.write_text(text)
        if kind == "layout":
            args = ("template", rig, bad, "-o", tmp_path / "tpl")
        elif kind == "curves":
            args = ("curves", "convert", bad, tmp_path / "o.csv")
        else:
            args = ("curves", "convert", _curves(tmp_path), tmp_path / "o.json", "--rig", rig, "--mapping", bad)
        res = run(*args)
        assert res.exit_code == 1, res.output
        assert str(bad) in res.output and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


def _curves(tmp_path: Path) -> Path:
    from mocaptools.curves import Curves
    from mocaptools.io import write_curves

    path = tmp_path / "in.json"
    if not path.exists():
        write_curves(Curves(np.zeros((4, 3)), grid_rig().shape_names, 30.0), path)
    return path


@pytest.mark.parametrize("text, message", [
    ("a = " + "[" * 20_000 + "]" * 20_000, "nested"),
    ("x = 1e309", r"x = inf is not a finite number"),
    ("[study]\nseeds = [99999999999999999999]", r"study\.seeds\[0\] is an integer out of range"),
])
def test_bounded_toml(text, message):
    from mocaptools.untrusted import loads_toml

    with pytest.raises(ReadError, match=message):
        loads_toml(text, "s.toml")


def test_deep_toml_study_config_is_one_line(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("[study]\nactors = " + "[" * 30_000 + "]" * 30_000 + "\n")
    res = run("study", cfg, "-o", tmp_path / "out", "--check")
    assert res.exit_code == 1 and res.output.startswith(f"Error: {cfg}") and "Traceback" not in res.output


def test_glb_json_chunk_nested_too_deep(tmp_path, glb):
    doc, blob = glb
    text = json.dumps(doc)[:-1] + ', "extras": ' + "[" * 100_000 + "]" * 100_000 + "}"
    jb = text.encode() + b" " * (-len(text) % 4)
    bb = bytes(blob) + b"\0" * (-len(blob) % 4)
    data = (struct.pack("<4sII", b"glTF", 2, 28 + len(jb) + len(bb)) + struct.pack("<II", len(jb), 0x4E4F534A) + jb
            + struct.pack("<II", len(bb), 0x004E4942) + bb)
    (tmp_path / "deep.glb").write_bytes(data)
    with pytest.raises(ReadError, match=r"deep\.glb: bad glTF JSON \(nested 100001 levels deep"):
        read_rig(tmp_path / "deep.glb")


# -- 9. damaged model files: schema on load, no decompression bomb ---------------------------------------------

@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    from mocaptools import synth
    from mocaptools.layout.core import vertex_markers
    from mocaptools.sample import make_sample_rig
    from mocaptools.solve.model import save_model, train_model

    tmp = tmp_path_factory.mktemp("model")
    rig = make_sample_rig(seed=0, n_vertices_hint=800)
    layout = vertex_markers(rig, np.linspace(0, rig.n_vertices - 1, 8).astype(int))
    rom = synth.rom(rig.shape_names, seconds=30, fps=30, seed=0)
    path = tmp / "m.npz"
    save_model(train_model(rig, layout, rom, solver="sogp", seed=0), path)
    return path


def _rewrite(src: Path, dst: Path, change) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    with open(dst, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return dst


@pytest.mark.parametrize("change, message", [
    (lambda a: a.update({"solver/alpha": a["solver/alpha"][:, :3]}), r"'solver/alpha' is \d+×3, expected \d+×24"),
    (lambda a: a.update({"solver/C": a["solver/C"][:-1]}), r"'solver/C' is"),
    (lambda a: a.update({"normaliser/mean": np.array(["x"] * 24)}), r"'normaliser/mean' holds <U1, not numbers"),
    (lambda a: a.update({"neutral": np.full((8, 3), np.inf)}), "'neutral' holds non-finite values"),
    (lambda a: a.update({"solver/lin_coef": a["solver/lin_coef"].T[:5]}), "'solver/lin_coef' is 5×24"),
    (lambda a: a.update({"solver/basis": a["solver/basis"][:, :5]}), r"'solver/basis' is \d+×5, expected \d+×24"),
    (lambda a: a.update({"header": np.frombuffer(b'{"format": "mocaptools.model", "version": "x"}', np.uint8)}),
     "version 'x' is not a whole number"),
])
def test_damaged_model_is_one_line(tmp_path, model_file, change, message):
    from mocaptools.solve.model import load_model

    bad = _rewrite(model_file, tmp_path / "bad.npz", change)
    with pytest.raises(ReadError, match=message):
        load_model(bad)
    markers = tmp_path / "m.npz"
    np.savez(markers, positions=np.zeros((3, 8, 3)), rate=30.0)
    res = run("predict", markers, "--model", bad, "-o", tmp_path / "o.json")
    assert res.exit_code == 1 and res.output.startswith(f"Error: {bad}: ") and len(res.output.splitlines()) == 1


def test_corrupt_deflate_stream_is_one_line(tmp_path, model_file):
    from mocaptools.solve.model import load_model

    data = bytearray(model_file.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    (tmp_path / "z.npz").write_bytes(bytes(data))
    with pytest.raises(ReadError, match=r"z\.npz: not a mocaptools model file \((error|BadZipFile|ValueError)"):
        load_model(tmp_path / "z.npz")


def test_decompression_bomb_is_refused_before_decompressing(tmp_path):
    import zipfile

    from mocaptools.io.npzfmt import load_arrays

    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("neutral.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (50_000_000,)})
            chunk = bytes(1 << 22)
            for _ in range(400_000_000 // len(chunk)):
                fh.write(chunk)
    assert bomb.stat().st_size < 1_000_000
    with pytest.raises(ReadError, match=r"expands \d+ bytes to \d{9} \(more than 200x\): refused"):
        load_arrays(bomb, "a model")


def test_a_sparse_model_array_is_not_taken_for_a_bomb(tmp_path):
    """A GP trained to a kernel near the identity stores a near-diagonal 500 × 500 factor: ~400× deflate, legitimate."""
    from mocaptools.io.npzfmt import MAX_RATIO, load_arrays

    chol = np.eye(500)
    np.savez_compressed(tmp_path / "m.npz", chol_=chol)
    import zipfile

    info = zipfile.ZipFile(tmp_path / "m.npz").getinfo("chol_.npy")
    assert info.file_size > MAX_RATIO * info.compress_size + (1 << 20)  # refused by the old 1 MiB allowance
    np.testing.assert_array_equal(load_arrays(tmp_path / "m.npz", "a model")["chol_"], chol)


def test_npy_header_claiming_more_than_its_bytes(tmp_path):
    import io
    import zipfile

    from mocaptools.io.npzfmt import load_arrays

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(tmp_path / "lie.npz", "w") as zf:
        zf.writestr("positions.npy", buf.getvalue() + bytes(64))
    with pytest.raises(ReadError, match=r"claims shape \(1000000000000,\)"):
        load_arrays(tmp_path / "lie.npz", "markers")


# -- 3, 4, 12, 14. studies: one at a time per folder, exit 1 on failed cells, workers die with the study ----------

STUDY = RACE_STUDY  # the study of the fuzz run's races: 16 cells of a few seconds each


def _start_study(cfg: Path, root: Path, jobs: int = 2):
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "from mocaptools.cli.main import cli; cli()", "study", str(cfg), "-o", str(root),
           "--jobs", str(jobs)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def _wait_cells(proc, root: Path, n: int, timeout: float = 180.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if (root / "cells").is_dir() and len(list((root / "cells").glob("*.json"))) >= n:
            return
        time.sleep(0.02)
    assert proc.poll() is None, f"the study ended before the test could act: {proc.stderr.read().decode()[-500:]}"
    raise AssertionError("the study wrote no cells in time")


def _finished_cells(root: Path) -> set[str]:
    """Names of the cells written so far (a cell being written is a hidden ``.part`` file, renamed when done)."""
    return {p.name for p in (root / "cells").glob("*.json") if not p.name.startswith(".")}


def _workers_of(pid: int) -> list[int]:
    """Live processes started for the study of ``pid`` (they carry its pid in their environment)."""
    from mocaptools.study.run import OWNER_ENV

    mark = f"{OWNER_ENV}={pid}".encode()
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == pid:
            continue
        try:
            if mark in (proc / "environ").read_bytes().split(b"\0") and "Z" not in (proc / "stat").read_text().split()[2]:
                found.append(int(proc.name))
        except OSError:
            continue
    return found


def _kill_all(proc) -> None:
    import signal

    for pid in _workers_of(proc.pid) + [proc.pid]:
        with contextlib_suppress():
            os.kill(pid, signal.SIGKILL)
    proc.wait(timeout=30)


class contextlib_suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], ProcessLookupError)


def test_second_study_into_a_running_folder_is_refused_at_once(tmp_path):
    import time

    cfg = tmp_path / "s.toml"
    cfg.write_text(STUDY)
    root = tmp_path / "out"
    proc = _start_study(cfg, root, jobs=1)
    try:
        _wait_cells(proc, root, 2)
        before = _finished_cells(root)
        t0 = time.monotonic()
        res = run("study", cfg, "-o", root, "--fresh", "--jobs", "1")
        took = time.monotonic() - t0
        assert res.exit_code == 1, res.output
        assert res.output.strip().splitlines() == [
            f"Error: {root}: another study is running in this folder (pid {proc.pid}); wait for it to finish or "
            "choose another -o"]
        assert took < 5
        assert before <= _finished_cells(root)  # --fresh deleted nothing of the running study
        assert proc.poll() is None
    finally:
        _kill_all(proc)


def test_killed_study_leaves_no_worker_running(tmp_path):
    import signal
    import time

    cfg = tmp_path / "s.toml"
    cfg.write_text(STUDY)
    root = tmp_path / "out"
    proc = _start_study(cfg, root, jobs=2)
    try:
        _wait_cells(proc, root, 3)
        assert _workers_of(proc.pid), "the study runs its cells in worker processes"
        os.kill(proc.pid, signal.SIGKILL)  # the study only, as a crash or the OOM killer would
        proc.wait(timeout=10)
        deadline = time.monotonic() + 2.0
        while _workers_of(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _workers_of(proc.pid) == []
        time.sleep(0.3)
        assert not list((root / "cells").glob(".*.part")) and not list((root / "cache").rglob(".*.part"))
    finally:
        _kill_all(proc)


FAILING = STUDY.replace("seeds = [0, 1, 2, 3, 4, 5, 6, 7]", "seeds = [0]").replace(
    "[solvers]", "[layouts.greedy]\nmin_spacing_mm = 300.0\n\n[solvers]")


def test_study_with_failed_cells_exits_1_and_retry_failed_recomputes_them(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(FAILING)
    root = tmp_path / "out"
    res = run("study", cfg, "-o", root, "--jobs", "1")
    assert res.exit_code == 1
    assert "12 cells: 12 computed, 0 reused, 6 failed" in res.output
    assert res.output.strip().splitlines()[-1].startswith(f"Error: {root}: 6 of 12 cells failed (first: layout greedy")
    assert "--retry-failed" in res.output
    res = run("study", cfg, "-o", root, "--jobs", "1")  # a plain resume reuses the failures, and says so
    assert res.exit_code == 1 and "12 cells: 0 computed, 12 reused, 6 failed" in res.output
    cfg.write_text(FAILING.replace("min_spacing_mm = 300.0", "min_spacing_mm = 5.0"))  # the cause fixed
    res = run("study", cfg, "-o", root, "--jobs", "1", "--retry-failed")
    assert res.exit_code == 0, res.output
    assert "12 cells: 6 computed, 6 reused in" in res.output


def test_resume_does_not_follow_a_cells_symlink(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(FAILING)
    root = tmp_path / "out"
    root.mkdir()
    (root / "study.json").write_text('{"format": "mocaptools.study"}')
    outside = tmp_path / "precious"
    outside.mkdir()
    (outside / ".notes.part").write_text("keep me")
    (outside / "a.json").write_text("{}")
    (root / "cells").symlink_to(outside)
    for extra in ((), ("--fresh",)):
        res = run("study", cfg, "-o", root, "--jobs", "1", *extra)
        assert res.exit_code == 1 and "cells: is a symbolic link" in res.output
    assert sorted(p.name for p in outside.iterdir()) == [".notes.part", "a.json"]


# -- 8, 13. C3D labels: one decoding for both readers; a duplicated label is refused -----------------------------

@pytest.fixture(scope="module")
def session(tmp_path_factory) -> dict[str, Path]:
    """A rig, a 10-marker layout, a model and a simulated C3D take of it, made by the suite."""
    from harness import make_corpus

    return make_corpus(tmp_path_factory.mktemp("corpus"))


def _relabel(src: Path, dst: Path, old: bytes, new: bytes) -> Path:
    data = src.read_bytes()
    head = data[: 512 * 40]
    assert head.count(old) == 1 and len(old) == len(new)
    dst.write_bytes(head.replace(old, new) + data[512 * 40 :])
    return dst


def test_both_c3d_readers_decode_labels_the_same(tmp_path, session):
    from mocaptools.io.c3d import iter_markers, read_markers

    path = _relabel(session["c3d"], tmp_path / "k.c3d", b"M01", "Kö".encode("utf-8"))
    whole = read_markers(path)
    chunked = next(iter_markers(path, chunk_frames=16))
    assert whole.meta["reader"] == "ezc3d"
    assert whole.labels[0] == chunked.labels[0] == "Kö"
    assert whole.labels == chunked.labels
    latin = _relabel(session["c3d"], tmp_path / "l.c3d", b"M01", b"K\xf6 ")  # not UTF-8: read as Latin-1 by both
    assert read_markers(latin, reader="numpy").labels[0] == next(iter_markers(latin)).labels[0] == "Kö"


def test_duplicated_c3d_label_is_refused_with_one_line(tmp_path, session):
    folder = session["c3d"].parent
    path = _relabel(session["c3d"], tmp_path / "dup.c3d", b"M02", b"M01")
    res = run("solve", path, "--model", folder / "model.npz", "--rig", folder / "rig.glb", "-o", tmp_path / "o.json")
    assert res.exit_code == 1, res.output
    assert res.output.strip().splitlines()[-1] == (
        f"Error: {path}: marker label 'M01' is on 2 capture columns (0, 1, read as 'M01', 'M01_2'): relabel the take, "
        "or map one of these to the layout marker in a label mapping file")
    assert not (tmp_path / "o.json").exists()
    mapping = tmp_path / "labels.json"
    mapping.write_text(json.dumps({"M01_2": "M02"}))
    res = run("solve", path, "--model", folder / "model.npz", "--rig", folder / "rig.glb", "-o", tmp_path / "o.json",
              "--labels", mapping)
    assert res.exit_code == 0, res.output


# -- 5, 6, 7. every input protected; template all-or-nothing; predict checks units like solve ---------------------

def test_curves_convert_never_overwrites_its_mapping(tmp_path, session):
    folder = session["c3d"].parent
    mapping = tmp_path / "m.json"
    original = session["mapping"].read_bytes()
    mapping.write_bytes(original)
    res = run("curves", "convert", folder / "short.json", mapping, "--rig", folder / "rig.glb", "--mapping", mapping)
    assert res.exit_code == 1 and f"Error: {mapping}: refusing to overwrite an input file" in res.output
    assert mapping.read_bytes() == original
    res = run("capture", "simulate", folder / "rig.glb", folder / "layout.json", folder / "short.json",
              "-o", tmp_path / "t.c3d", "--truth", mapping, "--mapping", mapping)
    assert res.exit_code == 1 and "refusing to overwrite an input file" in res.output
    assert mapping.read_bytes() == original and not (tmp_path / "t.c3d").exists()


def test_template_is_all_or_nothing(tmp_path, session):
    folder = session["c3d"].parent
    doc = json.loads(session["layout"].read_text())
    doc["markers"][-1]["name"] = "Kö"  # the C3D, written last, cannot carry it
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "tpl"
    res = run("template", folder / "rig.glb", bad, "-o", out)
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert not out.exists() or list(out.rglob("*")) == []
    assert not list(tmp_path.rglob("*.part"))
    res = run("template", folder / "rig.glb", session["layout"], "-o", out)
    assert res.exit_code == 0 and len(list(out.iterdir())) == 5


@pytest.mark.parametrize("scale, expect", [(0.0, "0 times as far apart"), (0.001, "0.001 times as far apart")])
def test_predict_checks_units_like_solve(tmp_path, session, scale, expect):
    from mocaptools.io.c3d import read_markers
    from mocaptools.io.npzfmt import write_markers

    take = read_markers(session["c3d"])
    take.positions[:] = take.positions * scale
    path = tmp_path / "take.npz"
    write_markers(take, path)
    res = run("predict", path, "--model", session["model"], "-o", tmp_path / "o.json", "--missing", "neutral")
    assert res.exit_code == 1 and expect in res.output and "wrong units" in res.output
    assert not (tmp_path / "o.json").exists()


def test_c3d_fifo_is_refused_without_blocking(tmp_path):
    from mocaptools.io.c3d import read_markers

    os.mkfifo(tmp_path / "take.c3d")
    with pytest.raises(ReadError, match=r"take\.c3d: not a regular file"):  # without the check: blocks on open
        read_markers(tmp_path / "take.c3d")


@pytest.mark.parametrize("change, message", [
    ({"version": {}}, "damaged layout file (version {} is not a whole number)"),
    ({"version": None}, "damaged layout file (version None is not a whole number)"),
    ({"provenance": [1]}, "'provenance' must be an object"),
    ({"markers": []}, "'markers' must be a non-empty list"),
    ({"markers": 3}, "'markers' must be a non-empty list"),
    ({"markers": [{"name": "A", "triangle": 0, "bary": [1, 0, 0], "vertex": {}}]}, "bad marker entry"),
    ({"markers": [{"name": "A", "triangle": "", "bary": [1, 0, 0]}]}, "bad marker entry"),
])
def test_damaged_layout_is_one_line(tmp_path, session, change, message):
    """Mutants the fuzz harness found (tracebacks in Layout.from_dict before the fix)."""
    doc = json.loads(session["layout"].read_text()) | change
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    folder = session["c3d"].parent
    res = run("capture", "simulate", folder / "rig.glb", bad, folder / "short.json", "-o", tmp_path / "o.c3d")
    assert res.exit_code == 1 and res.output.startswith(f"Error: {bad}: ") and message in res.output, res.output


@pytest.mark.parametrize("old, new, message", [
    ("take_seconds = 2.0", "take_seconds = 65535", "1966050 frames; synthetic takes are at most 500000 frames"),
    ("take_seconds = 2.0", "take_seconds = 4294967296", "synthetic takes are at most 500000 frames"),
    ("[rom]\nseconds = 30.0", "[rom]\nseconds = 1e7", "ROM at 30 fps is 300000000 frames"),
    ("seeds = [0]", "seeds = 4294967296", "'seeds' = 4294967296: a study has at most 1000000 cells"),
    ("sample_vertices = 800", "sample_vertices = 3000000", "'sample_vertices' must be at most 100000"),
])
def test_study_check_refuses_what_it_cannot_build(tmp_path, old, new, message):
    from harness import STUDY

    assert old in STUDY
    cfg = tmp_path / "s.toml"
    cfg.write_text(STUDY.replace(old, new))
    res = run("study", cfg, "-o", tmp_path / "out", "--check")
    assert res.exit_code == 1 and message in res.output and res.output.count("\n") == 1, res.output


def test_a_killed_templates_staging_folder_is_removed_by_the_next_run(tmp_path, session):
    """kill -9 runs no cleanup: the hidden staging folder it leaves is removed by the next write into that folder."""
    import subprocess
    import sys

    folder = session["c3d"].parent
    out = tmp_path / "tpl"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = out / f".mocaptools-{int(dead.stdout)}-abc.part"
    orphan.mkdir()
    (orphan / "template.json").write_text("{}")
    alive = out / f".mocaptools-{os.getpid()}-def.part"  # a run still going (this process): left alone
    alive.mkdir()
    res = run("template", folder / "rig.glb", session["layout"], "-o", out)
    assert res.exit_code == 0 and not orphan.exists() and alive.exists()
    assert len([p for p in out.iterdir() if not p.name.startswith(".")]) == 5
