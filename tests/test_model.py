"""Trained models: training pairs, normalisation, files without pickle, and bad input."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from mocaptools.errors import ReadError, SolveError, WriteError
from mocaptools.layout import vertex_markers
from mocaptools.markers import MarkerTake
from mocaptools.solve import Normaliser, load_model, save_model, train_model, training_pairs
from mocaptools.solve.model import FORMAT_VERSION
from solve_helpers import jittered, per_shape_layout, rom, take

SOLVERS = {"sogp": {"capacity": 60}, "gp": {"n_subsample": 60}, "ridge": {}, "lsq": {"alpha": 1e-4}, "prior": {}}


@pytest.fixture(scope="module")
def setup(sample_rig):
    layout = per_shape_layout(sample_rig)
    return layout, rom(sample_rig, 20.0), take(sample_rig, 3.0)


def test_training_pairs_and_normaliser(sample_rig, setup):
    layout, rom_c, _ = setup
    X, Y = training_pairs(sample_rig, layout, rom_c)
    assert X.shape == (rom_c.n_frames, 3 * len(layout)) and Y.shape == (rom_c.n_frames, sample_rig.n_shapes)
    np.testing.assert_allclose(X.reshape(len(X), -1, 3), layout.tracks(sample_rig, Y))
    norm = Normaliser.fit(X)
    Z = norm.transform(X)
    np.testing.assert_allclose(Z.mean(0), 0.0, atol=1e-9)
    moving = X.std(0) >= 0.05 * np.median(X.std(0))
    np.testing.assert_allclose(Z.std(0)[moving], 1.0, rtol=1e-9)
    assert (Z.std(0)[~moving] < 1.0).all()  # near-static coordinates are floored, not blown up
    np.testing.assert_allclose(norm.inverse_transform(Z), X, atol=1e-12)
    with pytest.raises(SolveError, match="inputs must be"):
        norm.transform(X[:, :5])


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # tiny ROM: a length scale at its bound
@pytest.mark.parametrize("solver", list(SOLVERS))
def test_model_file_round_trip(sample_rig, setup, tmp_path, solver):
    layout, rom_c, test = setup
    model = train_model(sample_rig, layout, rom_c, solver=solver, params=SOLVERS[solver], jitter_mm=0.05,
                        seed=3, rom_files=["rom.json"], rig_path="rig.glb")
    path = save_model(model, tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as z:  # nothing in the file needs pickle
        assert all(z[k].dtype != object for k in z.files)
        header = json.loads(z["header"].tobytes())
    assert header["version"] == FORMAT_VERSION and header["solver"] == solver
    assert header["labels"] == layout.labels and header["shape_names"] == sample_rig.shape_names
    assert header["provenance"]["rom_files"] == ["rom.json"] and header["provenance"]["jitter_mm"] == 0.05
    back = load_model(path)
    assert back.rig_path == "rig.glb" and back.solver_name == solver and back.layout.labels == layout.labels
    markers = jittered(layout.tracks(sample_rig, test.weights), 0.05, seed=9)
    np.testing.assert_allclose(back.predict(markers), model.predict(markers), atol=1e-12)
    again = save_model(train_model(sample_rig, layout, rom_c, solver=solver, params=SOLVERS[solver], jitter_mm=0.05,
                                   seed=3, rom_files=["rom.json"], rig_path="rig.glb"), tmp_path / "m2.npz")
    assert again.read_bytes() == path.read_bytes()  # same seed, same bytes


def test_a_cell_reuses_the_model_it_loaded_until_the_file_changes(sample_rig, setup, tmp_path):
    from mocaptools.study.inputs import load_cell_model

    layout, rom_c, _ = setup
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    save_model(train_model(sample_rig, layout, rom_c, solver="ridge"), a)
    save_model(train_model(sample_rig, layout, rom_c, solver="lsq"), b)
    first = load_cell_model(a)
    assert load_cell_model(a) is first and first.solver_name == "ridge"
    assert load_cell_model(b).solver_name == "lsq"
    assert load_cell_model(a) is not first  # one model is kept, not every one a worker saw
    save_model(train_model(sample_rig, layout, rom_c, solver="prior"), a)
    assert load_cell_model(a).solver_name == "prior"


def test_models_are_accurate_on_noise_free_markers(sample_rig, setup):
    layout, rom_c, test = setup
    markers = layout.tracks(sample_rig, test.weights)
    for solver in ("ridge", "lsq", "prior"):
        W = train_model(sample_rig, layout, rom_c, solver=solver, jitter_mm=0.0).predict(markers)
        assert np.sqrt(np.mean((W - test.weights) ** 2)) < 1e-3, solver


def test_default_training_expects_capture_noise(sample_rig, setup):
    """The noise trap: learned solvers trained on noise-free markers amplify 0.1 mm of jitter far past a plain
    rig fit; by default they are trained with typical capture noise, and the default solver beats lsq."""
    from mocaptools.evaluate import vertex_rms_mm
    from mocaptools.solve.model import DEFAULT_SOLVER
    from mocaptools.solve.params import TYPICAL_NOISE_MM

    layout, rom_c, test = setup
    markers = layout.tracks(sample_rig, test.weights)
    noisy = markers + np.random.default_rng(5).normal(scale=1e-4, size=markers.shape)
    err = lambda m: vertex_rms_mm(sample_rig, test.weights, m.predict(noisy))  # noqa: E731
    lsq = err(train_model(sample_rig, layout, rom_c, solver="lsq"))
    for solver in ("ridge", "sogp"):
        trained = train_model(sample_rig, layout, rom_c, solver=solver)
        assert trained.provenance["jitter_mm"] == TYPICAL_NOISE_MM
        assert err(trained) < 0.7 * err(train_model(sample_rig, layout, rom_c, solver=solver, jitter_mm=0.0)), solver
    assert train_model(sample_rig, layout, rom_c, solver="prior").provenance["jitter_mm"] == 0.0
    assert err(train_model(sample_rig, layout, rom_c, solver=DEFAULT_SOLVER)) < lsq


def test_bad_model_files(tmp_path, sample_rig, setup):
    layout, rom_c, _ = setup
    good = save_model(train_model(sample_rig, layout, rom_c, solver="ridge"), tmp_path / "good.npz")
    with pytest.raises(ReadError, match="no such file"):
        load_model(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ReadError, match="junk.npz: not a mocaptools model"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "plain.npz", x=np.arange(3))
    with pytest.raises(ReadError, match="no header"):
        load_model(tmp_path / "plain.npz")

    def rewrite(name, edit):
        with np.load(good, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        header = json.loads(data["header"].tobytes())
        edit(header)
        data["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        np.savez(tmp_path / name, **data)
        return tmp_path / name

    with pytest.raises(ReadError, match="version 99 is newer"):
        load_model(rewrite("new.npz", lambda h: h.update(version=99)))
    with pytest.raises(ReadError, match="unknown solver 'magic'"):
        load_model(rewrite("solver.npz", lambda h: h.update(solver="magic")))
    with pytest.raises(ReadError, match="damaged"):
        load_model(rewrite("broken.npz", lambda h: h.pop("shape_names")))
    with zipfile.ZipFile(tmp_path / "pickled.npz", "w") as zf:  # an object array would need pickle to load
        with zf.open("header.npy", "w") as fh:
            np.lib.format.write_array(fh, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ReadError, match="not a mocaptools model"):
        load_model(tmp_path / "pickled.npz")
    with pytest.raises(WriteError, match="refusing to overwrite an input"):
        save_model(load_model(good), good, inputs=(good,))


def test_markers_of_another_layout_or_rig(sample_rig, setup):
    layout, rom_c, test = setup
    model = train_model(sample_rig, layout, rom_c, solver="lsq")
    tracks = layout.tracks(sample_rig, test.weights)
    other = vertex_markers(sample_rig, sample_rig.moving_vertices()[:len(layout)], prefix="X")
    with pytest.raises(SolveError, match="another layout"):
        model.predict(MarkerTake(tracks, other.labels, 30.0), source="take.c3d")
    with pytest.raises(SolveError, match=f"expected \\(n_frames, {len(layout)}, 3\\)"):
        model.predict(tracks[:, :-1])
    reordered = MarkerTake(tracks[:, ::-1], layout.labels[::-1] , 30.0)  # labels, not order, decide
    np.testing.assert_allclose(model.predict(reordered), model.predict(tracks), atol=1e-12)
    with pytest.raises(SolveError, match="not in the rig's frame or not in metres"):
        model.predict(tracks * 1000.0)
    renamed = type(sample_rig)(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas,
                               [n + "_x" for n in sample_rig.shape_names], name="other")
    with pytest.raises(SolveError, match="trained for rig"):
        model.check_rig(renamed)


def test_missing_markers(sample_rig, setup):
    layout, rom_c, test = setup
    tracks = jittered(layout.tracks(sample_rig, test.weights), 0.05)
    holed = tracks.copy()
    holed[10:20, 2] = np.nan
    holed[40, :] = np.nan
    learned = train_model(sample_rig, layout, rom_c, solver="ridge")
    with pytest.raises(SolveError, match="missing.*solver 'ridge' needs every marker"):
        learned.predict(holed)
    W = learned.predict(holed, missing="neutral")
    assert np.isfinite(W).all() and W.min() >= 0 and W.max() <= 1
    for solver in ("lsq", "prior"):
        rig_aware = train_model(sample_rig, layout, rom_c, solver=solver)
        full, gaps = rig_aware.predict(tracks), rig_aware.predict(holed)
        assert np.isfinite(gaps).all()
        keep = np.setdiff1d(np.arange(len(test.weights)), np.r_[10:20, 40])
        err_full = np.sqrt(np.mean((full - test.weights) ** 2))
        assert np.sqrt(np.mean((gaps[keep] - test.weights[keep]) ** 2)) < 2 * err_full + 1e-9


def test_training_refuses_bad_settings(sample_rig, setup):
    layout, rom_c, _ = setup
    with pytest.raises(SolveError, match="jitter"):
        train_model(sample_rig, layout, rom_c, jitter_mm=-1.0)
    with pytest.raises(SolveError, match="bad parameters"):
        train_model(sample_rig, layout, rom_c, solver="ridge", params={"capacity": 3})
    with pytest.raises(SolveError, match="'capacity' parameter"):
        train_model(sample_rig, layout, rom_c, solver="sogp", params={"capacity": -3})
    with pytest.raises(SolveError, match="at least one ROM"):
        train_model(sample_rig, layout, [])


@pytest.mark.parametrize("solver", ["sogp", "lsq"])
def test_the_session_predicts_through_the_models_own_input_preparation(sample_rig, setup, solver):
    """SessionModel.predict is Model.transform + Model.predict_inputs: the same weights as Model.predict."""
    from mocaptools.session import SessionModel

    layout, rom_c, test = setup
    model = train_model(sample_rig, layout, rom_c, solver=solver, params=SOLVERS[solver])
    P = model.marker_array(jittered(layout.tracks(sample_rig, test.weights), 0.1))
    sm = SessionModel.from_model(model, sample_rig)
    np.testing.assert_array_equal(sm.predict(P), model.predict(P))
    np.testing.assert_array_equal(model.transform(P), model.inputs(P))


def test_rig_source(sample_rig, setup, tmp_path):
    """The rig file: the one given, else the one training recorded (beside the model file when relative), with its mesh."""
    layout, rom_c, _ = setup
    model = train_model(sample_rig, layout, rom_c, solver="lsq", rig_path="face.glb")
    model.provenance["rig_mesh"] = "Head"
    with pytest.raises(ReadError, match="m.npz: the model's rig file face.glb does not exist: pass --rig RIG"):
        model.rig_source(tmp_path / "m.npz")
    (tmp_path / "face.glb").write_bytes(b"")
    assert model.rig_source(tmp_path / "m.npz") == (str(tmp_path / "face.glb"), "Head")
    assert model.rig_source(tmp_path / "m.npz", "other.glb") == ("other.glb", None)
    assert model.rig_source(tmp_path / "m.npz", mesh="Face") == (str(tmp_path / "face.glb"), "Face")
    model.provenance["rig_file"] = None
    with pytest.raises(ReadError, match="records no rig file and none was given \\(glTF\\): pass --rig RIG"):
        model.rig_source(tmp_path / "m.npz", why="glTF")
