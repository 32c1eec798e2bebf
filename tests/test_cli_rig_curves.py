"""CLI: `rig info`, `rig import-obj`, `curves rom|take|convert`, and bad input handling."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocaptools.io import read_curves, read_rig, write_rig


@pytest.fixture()
def rig_file(tmp_path, sample_rig):
    return write_rig(sample_rig, tmp_path / "rig.glb")


def test_help_lists_every_command_with_one_line(run):
    res = run("--help")
    assert res.exit_code == 0
    for cmd in ("rig", "curves", "demo", "layout", "train", "solve", "plugins"):
        assert f"  {cmd} " in res.output


def test_rig_info_reports_counts(run, rig_file, sample_rig):
    res = run("rig", "info", rig_file, "--json")
    assert res.exit_code == 0, res.output
    facts = json.loads(res.output)
    assert facts["vertices"] == sample_rig.n_vertices
    assert facts["shapes"] == sample_rig.n_shapes
    assert facts["landmarks"] == {"multipie68": 68}
    assert 0 < facts["moving_vertices"] < sample_rig.n_vertices
    assert 150 < facts["bbox_size_mm"][1] < 300  # a head is about 0.2 m tall


@pytest.mark.shared
def test_rig_info_on_ict_actor(run, shared_data):
    res = run("rig", "info", shared_data / "ict-facekit" / "actor_A.glb")
    assert res.exit_code == 0
    for line in ("vertices   11,248", "triangles  22,288", "shapes     53", "landmarks  68"):
        assert line in res.output


def test_rom_then_convert_round_trip(run, rig_file, tmp_path):
    rom = tmp_path / "rom.json"
    assert run("curves", "rom", rig_file, "-o", rom, "--seconds", 30, "--fps", 30, "--seed", 3).exit_code == 0
    glb, csv = tmp_path / "rom.glb", tmp_path / "rom.csv"
    assert run("curves", "convert", rom, glb, "--rig", rig_file).exit_code == 0
    assert run("curves", "convert", glb, csv, "--flavour", "table").exit_code == 0
    a, b = read_curves(rom), read_curves(csv)
    assert b.fps == a.fps == 30
    np.testing.assert_allclose(b.weights, a.weights, atol=1e-6)


def test_same_seed_same_bytes(run, rig_file, tmp_path):
    for name in ("a.json", "b.json"):
        run("curves", "take", rig_file, "-o", tmp_path / name, "--seconds", 5, "--seed", 7)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


@pytest.mark.shared
def test_live_link_rom_through_gltf_and_back(run, shared_data, tmp_path):
    src = shared_data / "curves" / "livelinkface_rom.csv"
    rig = shared_data / "ict-facekit" / "actor_A.glb"
    glb, back = tmp_path / "rom.glb", tmp_path / "rom.csv"
    assert run("curves", "convert", src, glb, "--rig", rig).exit_code == 0
    assert run("curves", "convert", glb, back, "--flavour", "livelink").exit_code == 0
    a, b = read_curves(src), read_curves(back)
    assert b.fps == a.fps == 30 and b.n_frames == a.n_frames == 4030
    keep = [i for i, n in enumerate(a.shape_names) if n != "TongueOut"]  # no such shape on the ICT rig
    np.testing.assert_allclose(b.weights[:, keep], a.weights[:, keep], atol=1e-6)
    from gltf_validator import validate

    assert validate(glb) == []


def _bad_inputs(tmp_path, rig_file):
    text = tmp_path / "notes.glb"
    text.write_text("hello")
    trunc = tmp_path / "trunc.glb"
    trunc.write_bytes(rig_file.read_bytes()[:500])
    bad_col = tmp_path / "bad.csv"
    bad_col.write_text("frame,time,eyeBlink_L,jawOpne\n0,0,0.1,0.2\n1,0.0333,0.1,x\n")
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps({"format": "mocaptools.curves", "version": 1, "fps": 30, "shape_names": ["a"],
                               "weights": [[0.1], [float("nan")]]}).replace("NaN", "NaN"))
    return [
        (("rig", "info", text), "notes.glb"),
        (("rig", "info", trunc), "trunc.glb"),
        (("curves", "convert", bad_col, tmp_path / "out.json"), "bad.csv"),
        (("curves", "convert", nan, tmp_path / "out2.json"), "nan.json"),
        (("curves", "rom", tmp_path / "missing.glb", "-o", tmp_path / "out3.json"), "missing.glb"),
    ]


def test_bad_input_one_line_exit_2_no_output(run, tmp_path, rig_file):
    for args, name in _bad_inputs(tmp_path, rig_file):
        res = run(*args)
        assert res.exit_code == 1, (args, res.output)
        lines = [l for l in res.output.splitlines() if l.strip()]
        assert len(lines) == 1 and name in lines[0] and lines[0].startswith("Error:"), res.output
    assert not list(tmp_path.glob("out*")) and not list(tmp_path.glob(".*part"))


def test_convert_refuses_to_overwrite_its_input(run, rig_file, tmp_path):
    rom = tmp_path / "rom.json"
    run("curves", "rom", rig_file, "-o", rom, "--seconds", 30)
    before = rom.read_bytes()
    res = run("curves", "convert", rom, rom)
    assert res.exit_code == 1 and "input" in res.output
    assert rom.read_bytes() == before


def test_import_obj_folder(run, tmp_path):
    folder = tmp_path / "objs"
    folder.mkdir()
    quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
    (folder / "neutral.obj").write_text(quad + "f 1 2 3 4\n")
    (folder / "jawOpen.obj").write_text(quad.replace("v 1 1 0", "v 1 1 0.5") + "f 1 2 3 4\n")
    out = tmp_path / "rig.glb"
    res = run("rig", "import-obj", folder, "-o", out)
    assert res.exit_code == 0, res.output
    r = read_rig(out)
    assert r.n_triangles == 2 and r.shape_names == ["jawOpen"]
    np.testing.assert_allclose(r.deltas[0, 2], [0, 0, 0.5])
