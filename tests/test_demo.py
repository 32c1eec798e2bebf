"""`mocaptools demo`: the main job end to end on the bundled rig, deterministic."""

from __future__ import annotations

import json

from click.testing import CliRunner

from mocaptools.cli.main import cli
from mocaptools.io import read_curves
from mocaptools.io.c3d import read_markers
from gltf_validator import validate


def _run(out):
    res = CliRunner().invoke(cli, ["demo", "-o", str(out), "--rom-seconds", "40", "--take-seconds", "8", "--markers", "15"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return json.loads((out / "summary.json").read_text())


def test_demo_runs_end_to_end_and_is_deterministic(tmp_path):
    a = _run(tmp_path / "a")
    out = tmp_path / "a"
    for name in ("rig.glb", "rom.json", "take_truth.glb", "layout_kmeans.json", "layout_greedy.json",
                 "template/greedy_front.png", "take.c3d", "model.npz", "take_solved.glb", "take_solved.csv", "report.md"):
        assert (out / name).is_file(), name
    assert validate(out / "take_solved.glb") == []
    take = read_markers(out / "take.c3d")
    solved = read_curves(out / "take_solved.glb")
    assert solved.fps == take.rate == 120 and solved.n_frames == take.n_frames
    assert take.missing.any(), "the simulated capture has gaps"
    res = a["results"]
    assert res["captured take, greedy layout"] < 0.2  # mm, with 0.1 mm jitter, gaps and head motion
    assert res["virtual markers, greedy (15)"] < res["virtual markers, kmeans (15)"]
    b = _run(tmp_path / "b")
    assert a == b
    assert (tmp_path / "a" / "take.c3d").read_bytes() == (tmp_path / "b" / "take.c3d").read_bytes()
