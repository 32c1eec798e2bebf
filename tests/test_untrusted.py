"""Hostile and careless inputs: each case reproduces a failure of issue 15 and checks its refusal.

Every refusal is one error line naming the file and the problem, exit code 1
(bad data) from the CLI, no traceback, nothing read outside the file's folder
and nothing allocated beyond the bytes that back it.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run
from gltf_helpers import glb_bytes, grid_rig, read_glb
from mocaptools.errors import ReadError
from mocaptools.io import read_rig, write_rig
from mocaptools.io.untrusted import json_depth, loads_json, loads_toml, read_uri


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
    assert json_depth(b'{"a": "[[[[", "b": [[1], {"c": "\\"]]"}]}') == 3
    assert json_depth(b"[" * 5000 + b"]" * 5000) == 5000


@pytest.mark.parametrize("text, message", [
    ("[" * 100_000 + "]" * 100_000, "nested 100000 levels deep"),
    ('{"vertex": 1e309}', "1e309 is out of the range of a float"),
    ('{"vertex": -1e400}', "out of the range of a float"),
])
def test_bounded_json(text, message):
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
            args = ("train", rig, bad, "-o", tmp_path / "m.npz")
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
    (lambda a: a.pop("solver/basis"), "damaged model file"),
    (lambda a: a.update({"header": np.frombuffer(b'{"format": "mocaptools.model", "version": "x"}', np.uint8)}),
     "version 'x' is not a whole number"),
])
def test_damaged_model_is_one_line(tmp_path, model_file, change, message):
    from mocaptools.solve.model import load_model

    bad = _rewrite(model_file, tmp_path / "bad.npz", change)
    with pytest.raises(ReadError, match=message):
        load_model(bad)
    res = run("predict", bad, "--help")  # sanity: the command exists
    assert res.exit_code == 0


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
    with pytest.raises(ReadError, match=r"expands \d+ bytes to 400000\d+ \(more than 200x\): refused"):
        load_arrays(bomb, "a model")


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
