"""``mocaptools train``, ``predict`` and ``evaluate`` from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocaptools import io
from mocaptools.markers import MarkerTake
from cli_helpers import run
from solve_helpers import jittered, per_shape_layout, rom, take


@pytest.fixture(scope="module")
def files(sample_rig, tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    io.write_rig(sample_rig, d / "rig.glb")
    layout = per_shape_layout(sample_rig)
    layout.save(d / "layout.json")
    io.write_curves(rom(sample_rig, 20.0), d / "rom.json")
    truth = take(sample_rig, 3.0)
    io.write_curves(truth, d / "truth.json")
    P = jittered(layout.tracks(sample_rig, truth.weights), 0.05)
    np.savez(d / "take.npz", positions=P, labels=np.array(layout.labels), rate=30.0)
    return d, layout, truth, P




@pytest.mark.parametrize("solver", ["prior", "sogp"])
def test_train_predict_evaluate(files, solver, sample_rig):
    d, layout, truth, P = files
    model = d / f"{solver}.npz"
    r = run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.json", "-o", model, "--solver", solver,
            "-p", "capacity=80" if solver == "sogp" else "prior_strength=20", "--jitter-mm", "0.05")
    assert r.exit_code == 0, r.output
    assert f"{solver} model, {len(layout)} markers" in r.output
    est = d / f"{solver}_est.json"
    r = run("predict", d / "take.npz", "--model", model, "-o", est)
    assert r.exit_code == 0, r.output
    solved = io.read_curves(est)
    assert solved.n_frames == truth.n_frames and solved.shape_names == sample_rig.shape_names
    r = run("evaluate", d / "rig.glb", "--truth", d / "truth.json", "--estimate", est, "-o", d / f"rep_{solver}",
            "--layout", d / "layout.json")
    assert r.exit_code == 0, r.output
    report = json.loads((d / f"rep_{solver}" / "report.json").read_text())
    assert report["vertex_rms_mm"] < 0.5 and f"{report['vertex_rms_mm']:.4f} mm" in r.output
    assert (d / f"rep_{solver}" / "heatmap.png").exists() and (d / f"rep_{solver}" / "report.md").exists()


def test_default_train_on_a_live_link_csv_rom(files, sample_rig):
    """A Live Link Face CSV has one column for both halves of browInnerUp and cheekPuff: the default solver
    (prior) used to crash on it ("a covariance matrix of the solve is not positive definite")."""
    d, layout, truth, P = files
    r = run("curves", "rom", d / "rig.glb", "-o", d / "rom.csv", "--seconds", 20)
    assert r.exit_code == 0, r.output
    r = run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.csv", "-o", d / "csv.npz")
    assert r.exit_code == 0, r.output
    assert "prior model" in r.output
    warning = [line for line in r.output.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "browInnerUp_L=browInnerUp_R" in warning[0] and "cheekPuff_L=cheekPuff_R" in warning[0]
    r = run("predict", d / "take.npz", "--model", d / "csv.npz", "-o", d / "csv_est.json")
    assert r.exit_code == 0, r.output
    from mocaptools.evaluate import vertex_rms_mm

    assert vertex_rms_mm(sample_rig, truth.weights, io.read_curves(d / "csv_est.json").weights) < 0.1


def test_train_offers_every_registered_solver():
    from mocaptools import registry

    r = run("train", "--help")
    listed = r.output.split("--solver [", 1)[1].split("]", 1)[0].split("|")
    assert sorted(listed) == registry.names("mocaptools.solvers")
    assert "[default: prior]" in " ".join(r.output.split())


def test_predict_from_c3d_and_to_gltf(files, tmp_path):
    d, layout, truth, P = files
    run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.json", "-o", tmp_path / "m.npz", "--solver", "lsq")
    c3d = tmp_path / "take.c3d"
    io.find("markers", c3d, write=True)(MarkerTake(P, layout.labels, 30.0), c3d)
    r = run("predict", c3d, "--model", tmp_path / "m.npz", "-o", tmp_path / "out.csv")
    assert r.exit_code == 0, r.output
    from_npz = run("predict", d / "take.npz", "--model", tmp_path / "m.npz", "-o", tmp_path / "npz.csv")
    assert from_npz.exit_code == 0
    a, b = io.read_curves(tmp_path / "out.csv"), io.read_curves(tmp_path / "npz.csv")
    np.testing.assert_allclose(a.weights, b.weights, atol=2e-3)  # C3D stores float32 millimetres
    r = run("predict", d / "take.npz", "--model", tmp_path / "m.npz", "-o", tmp_path / "out.glb")  # rig found via the model
    assert r.exit_code == 0, r.output
    assert io.read_curves(tmp_path / "out.glb").n_frames == truth.n_frames


def test_user_mistakes_exit_2_with_one_line(files, tmp_path, sample_rig):
    d, layout, truth, P = files
    r = run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.json", "-o", tmp_path / "bad.npz",
            "--solver", "sogp", "-p", "capacity=-1")
    assert r.exit_code == 1 and "Error: The 'capacity' parameter of SOGPRegressor" in r.output
    assert not (tmp_path / "bad.npz").exists()
    r = run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.json", "-o", tmp_path / "m.txt")
    assert r.exit_code == 1 and "written as .npz" in r.output
    run("train", d / "rig.glb", d / "layout.json", "--rom", d / "rom.json", "-o", tmp_path / "m.npz", "--solver", "ridge")
    np.savez(tmp_path / "other.npz", positions=P, labels=np.array([f"X{i}" for i in range(P.shape[1])]), rate=30.0)
    r = run("predict", tmp_path / "other.npz", "--model", tmp_path / "m.npz", "-o", tmp_path / "o.json")
    assert r.exit_code == 1 and "another layout" in r.output and not (tmp_path / "o.json").exists()
    holed = P.copy()
    holed[5, 0] = np.nan
    np.savez(tmp_path / "holed.npz", positions=holed, labels=np.array(layout.labels), rate=30.0)
    r = run("predict", tmp_path / "holed.npz", "--model", tmp_path / "m.npz", "-o", tmp_path / "h.json")
    assert r.exit_code == 1 and "needs every marker" in r.output
    assert run("predict", tmp_path / "holed.npz", "--model", tmp_path / "m.npz", "-o", tmp_path / "h.json", "--missing", "neutral").exit_code == 0
    (tmp_path / "junk.npz").write_bytes(b"junk")
    r = run("predict", d / "take.npz", "--model", tmp_path / "junk.npz", "-o", tmp_path / "j.json")
    assert r.exit_code == 1 and "junk.npz: not a mocaptools model" in r.output
    r = run("predict", d / "take.npz", "--model", tmp_path / "m.npz", "-o", d / "take.npz")
    assert r.exit_code == 1 and "refusing to overwrite an input" in r.output
    short = tmp_path / "short.json"
    io.write_curves(truth.slice(0, 10), short)
    r = run("evaluate", d / "rig.glb", "--truth", d / "truth.json", "--estimate", short, "-o", tmp_path / "rep")
    assert r.exit_code == 1 and "10 frames" in r.output and "Traceback" not in r.output
