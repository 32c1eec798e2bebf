"""Capture simulation: tracks on the rig, resampling, seeding, truth, and settings recorded in the C3D."""

from __future__ import annotations

import numpy as np
import pytest

from mocaptools import synth
from mocaptools.simulate import Dropout, Gaps, HeadMotion, Jitter, LabelSwap, Misplacement, from_settings, simulate
from mocaptools.simulate.noise import Drift
from mocaptools.errors import ConfigError, ShapeNameError
from mocaptools.io.c3d import read_markers, write_markers
from mocaptools.layout.constraints import STABILISATION_SITES, stabilisation_markers
from mocaptools.layout.core import Layout, vertex_markers


@pytest.fixture(scope="module")
def layout(sample_rig):
    rng = np.random.default_rng(1)
    face = vertex_markers(sample_rig, rng.choice(sample_rig.regions["face"], 20, replace=False), name="rand20")
    return Layout(face.markers + stabilisation_markers(sample_rig, list(STABILISATION_SITES)), "rand20+stab")


@pytest.fixture(scope="module")
def curves(sample_rig):
    return synth.performance(sample_rig.shape_names, seconds=3, fps=30, seed=4)


FULL = [Jitter(0.1), Drift(0.2), Misplacement(1.5), HeadMotion(6, 10), Gaps(6, 15), Dropout(1), LabelSwap(1)]


def test_noise_free_take_is_the_layout_on_the_rig(sample_rig, layout, curves):
    take, truth = simulate(sample_rig, layout, curves)
    assert take.labels == layout.labels and take.rate == 30.0 and take.n_frames == curves.n_frames
    np.testing.assert_array_equal(take.positions, layout.tracks(sample_rig, curves.weights))
    np.testing.assert_array_equal(truth.clean, take.positions)
    np.testing.assert_array_equal(truth.head.rotations, np.broadcast_to(np.eye(3), (take.n_frames, 3, 3)))
    assert take.meta["layout"] == "rand20+stab"
    assert take.meta["parameters"]["MOCAPTOOLS:STABILISATION"] == [m.name for m in layout.markers if m.role == "stabilisation"]


def test_rate_resamples_the_curves(sample_rig, layout, curves):
    take, truth = simulate(sample_rig, layout, curves, rate=120)
    assert take.rate == 120.0 and truth.curves.fps == 120.0
    assert take.n_frames == (curves.n_frames - 1) * 4 + 1
    np.testing.assert_allclose(truth.curves.weights[::4], curves.weights, atol=1e-12)
    assert take.meta["simulation"]["source_fps"] == 30.0


def test_seeded_and_models_independent(sample_rig, layout, curves):
    a, _ = simulate(sample_rig, layout, curves, noise=FULL, rate=60, seed=3)
    b, _ = simulate(sample_rig, layout, curves, noise=FULL, rate=60, seed=3)
    c, _ = simulate(sample_rig, layout, curves, noise=FULL, rate=60, seed=4)
    assert a.positions.tobytes() == b.positions.tobytes()
    assert not np.array_equal(a.positions, c.positions, equal_nan=True)
    # list order does not matter (stage order), and adding gaps leaves the other noise as it was
    j1, _ = simulate(sample_rig, layout, curves, noise=[Jitter(0.1), HeadMotion(5, 5)], seed=1)
    j2, _ = simulate(sample_rig, layout, curves, noise=[HeadMotion(5, 5), Gaps(4, 10), Jitter(0.1)], seed=1)
    np.testing.assert_array_equal(j1.positions[~j2.missing], j2.positions[~j2.missing])
    assert j2.missing.any()


def test_truth_explains_the_take(sample_rig, layout, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[HeadMotion(8, 15), Gaps(5, 10), Dropout(2)], seed=2)
    seen = ~take.missing
    np.testing.assert_allclose(take.positions[seen], truth.head.apply(truth.clean)[seen], atol=1e-15)
    np.testing.assert_array_equal(take.missing, truth.events["gaps"] | np.isin(take.labels, truth.events["dropout"])[None])
    assert len(truth.events["dropout"]) == 2


def test_settings_go_into_the_c3d_and_reproduce_the_take(tmp_path, sample_rig, layout, curves):
    take, _ = simulate(sample_rig, layout, curves, noise=FULL, rate=60, seed=9)
    path = write_markers(take, tmp_path / "sim.c3d")
    back = read_markers(path)
    sim = back.meta["simulation"]
    assert sim["seed"] == 9 and sim["rate"] == 60.0 and sim["rig"] == "sample" and sim["layout"] == "rand20+stab"
    assert [m["name"] for m in sim["noise"]] == ["misplacement", "head", "jitter", "drift", "gaps", "dropout", "swap"]
    assert back.meta["layout"] == "rand20+stab"
    np.testing.assert_array_equal(back.missing, take.missing)
    np.testing.assert_allclose(back.positions[~back.missing], take.positions[~take.missing], atol=1e-7)
    # what the file records is enough to simulate the same take again
    again, _ = simulate(sample_rig, layout, curves, noise=[from_settings(m) for m in sim["noise"]], rate=sim["rate"],
                        seed=sim["seed"])
    assert again.positions.tobytes() == take.positions.tobytes()


def test_noise_given_by_name_or_settings(sample_rig, layout, curves):
    a, _ = simulate(sample_rig, layout, curves, noise=["jitter", {"name": "drift", "sigma_mm": 0.3}], seed=0)
    b, _ = simulate(sample_rig, layout, curves, noise=[Jitter(), Drift(0.3)], seed=0)
    assert a.positions.tobytes() == b.positions.tobytes()


@pytest.mark.parametrize("kwargs, err, needle", [
    ({"seed": -1}, ConfigError, "seed"), ({"seed": 1.5}, ConfigError, "seed"), ({"rate": 0}, ConfigError, "rate"),
    ({"noise": [42]}, ConfigError, "noise entry"), ({"noise": ["wobble"]}, ConfigError, "unknown noise"),
])
def test_bad_settings(sample_rig, layout, curves, kwargs, err, needle):
    with pytest.raises(err, match=needle):
        simulate(sample_rig, layout, curves, **kwargs)


def test_curves_must_match_the_rig(sample_rig, layout):
    from mocaptools.curves import Curves

    with pytest.raises(ShapeNameError):
        simulate(sample_rig, layout, Curves(np.zeros((3, 2)), ["foo", "bar"], 30.0))
