"""CLI: `capture simulate`, `calibrate`, `solve` (outputs, report, streaming, bad input: one line, exit 2, no output)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools import io, synth
from mocaptools.cli.main import cli
from mocaptools.io.c3d import read_markers, write_markers
from mocaptools.layout.core import Layout
from mocaptools.layout.empirical import place
from mocaptools.markers import MarkerTake


@pytest.fixture()
def run():
    runner = CliRunner()

    def invoke(*args):
        return runner.invoke(cli, [str(a) for a in args], catch_exceptions=False)

    return invoke


@pytest.fixture(scope="module")
def files(tmp_path_factory, sample_rig):
    d = tmp_path_factory.mktemp("capture")
    rig = io.write_rig(sample_rig, d / "rig.glb")
    layout = place("facerobot35-like", sample_rig).save(d / "layout.json")
    take = io.write_curves(synth.performance(sample_rig.shape_names, seconds=4, fps=30, seed=2), d / "take.json")
    rom = io.write_curves(synth.rom(sample_rig.shape_names, seconds=60, fps=30, seed=0), d / "rom.json")
    return {"dir": d, "rig": rig, "layout": layout, "curves": take, "rom": rom}


def outputs(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def test_simulate_writes_a_c3d_with_its_settings(run, files, tmp_path):
    out = tmp_path / "sim.c3d"
    truth = tmp_path / "truth.json"
    res = run("capture", "simulate", files["rig"], files["layout"], files["curves"], "-o", out, "--truth", truth,
              "--jitter-mm", 0.1, "--drift-mm", 0.2, "--misplacement-mm", 1, "--gaps", 5, "--gap-frames", 10,
              "--dropouts", 1, "--swaps", 1, "--head-deg", 5, "--head-mm", 8, "--rate", 120, "--seed", 4)
    assert res.exit_code == 0, res.output
    assert "35 markers" in res.output and "at 120 Hz" in res.output
    take = read_markers(out)
    sim = take.meta["simulation"]
    assert take.rate == 120 and take.n_markers == 35 and sim["seed"] == 4
    assert [m["name"] for m in sim["noise"]] == ["misplacement", "head", "jitter", "drift", "gaps", "dropout", "swap"]
    assert sim["curves"] == str(files["curves"]) and sim["noise"][1]["rotation_deg"] == 5.0
    assert take.missing.all(0).sum() == 1  # the dropout
    true = io.read_curves(truth)
    assert true.fps == 120 and true.n_frames == take.n_frames
    # same seed, same bytes
    again = tmp_path / "again.c3d"
    run("capture", "simulate", files["rig"], files["layout"], files["curves"], "-o", again, "--jitter-mm", 0.1,
        "--drift-mm", 0.2, "--misplacement-mm", 1, "--gaps", 5, "--gap-frames", 10, "--dropouts", 1, "--swaps", 1,
        "--head-deg", 5, "--head-mm", 8, "--rate", 120, "--seed", 4)
    np.testing.assert_array_equal(read_markers(again).positions, take.positions)


def test_simulate_takes_a_bundled_layout_name(run, files, tmp_path):
    out = tmp_path / "named.c3d"
    res = run("capture", "simulate", files["rig"], "sign3d60-like", files["curves"], "-o", out)
    assert res.exit_code == 0, res.output
    assert read_markers(out).n_markers == 60
    res = run("capture", "simulate", files["rig"], "no-such-layout", files["curves"], "-o", tmp_path / "x.c3d")
    assert res.exit_code == 2 and "no such layout file, and not a bundled layout" in res.output
    assert not (tmp_path / "x.c3d").exists()


def test_calibrate_writes_a_layout_that_trains_a_model(run, files, tmp_path, sample_rig):
    take = tmp_path / "session.c3d"
    res = run("capture", "simulate", files["rig"], files["layout"], files["curves"], "-o", take,
              "--misplacement-mm", 1.0, "--head-deg", 10, "--head-mm", 15, "--jitter-mm", 0.03)
    assert res.exit_code == 0, res.output
    out = tmp_path / "calibrated.json"
    res = run("calibrate", take, files["rig"], "-o", out)
    assert res.exit_code == 0, res.output
    assert "calibrated 35 markers from frame" in res.output
    lay = Layout.load(out)
    assert lay.labels == read_markers(take).labels and lay.provenance["method"] == "calibrate"
    designed = Layout.load(files["layout"]).positions(sample_rig)
    moved = np.linalg.norm(lay.positions(sample_rig) - designed, axis=1) * 1e3
    assert 0.2 < np.median(moved) < 4  # the misplacement, recovered (σ 1 mm per tangent axis, scaled by region)
    res = run("calibrate", take, files["rig"], "-o", tmp_path / "bad.json", "--neutral-frame", 100000)
    assert res.exit_code == 2 and "outside the take's" in res.output and not (tmp_path / "bad.json").exists()
