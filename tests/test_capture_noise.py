"""Capture noise models: magnitudes, shapes of the noise, ground truth, seeding, registry."""

from __future__ import annotations

import numpy as np
import pytest

from mocaptools import registry, synth
from mocaptools.simulate.noise import (
    DEFAULT_REGION_SCALE, Context, Drift, Dropout, Gaps, HeadMotion, Jitter, LabelSwap, Misplacement, band_limited, from_settings,
)
from mocaptools.pose import matrix_to_euler
from mocaptools.errors import ConfigError
from mocaptools.layout.constraints import STABILISATION_SITES, stabilisation_markers
from mocaptools.layout.core import Layout, vertex_markers

ENTRY_POINTS = {"jitter": Jitter, "drift": Drift, "misplacement": Misplacement, "gaps": Gaps, "dropout": Dropout,
                "swap": LabelSwap, "head": HeadMotion}


@pytest.fixture(scope="module")
def layout(sample_rig):
    rng = np.random.default_rng(0)
    face = vertex_markers(sample_rig, rng.choice(sample_rig.regions["face"], 30, replace=False), name="rand30")
    return Layout(face.markers + stabilisation_markers(sample_rig, list(STABILISATION_SITES)), "rand30+stab")


@pytest.fixture(scope="module")
def scene(sample_rig, layout):
    W = synth.performance(sample_rig.shape_names, seconds=4, fps=60, seed=2).weights
    return W, layout.tracks(sample_rig, W)


def ctx(sample_rig, layout, W, rate=60.0):
    return Context(rate=rate, labels=layout.labels, rig=sample_rig, layout=layout, weights=W)


def grid(n=4000, k=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.broadcast_to(rng.uniform(-0.1, 0.1, (k, 3)), (n, k, 3)).copy()


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
def test_registered_and_rebuilt_from_settings(name):
    cls = registry.get("mocaptools.noise", name)
    assert cls is ENTRY_POINTS[name]
    model = cls()
    assert from_settings(model.settings()) == model
    assert model.settings()["name"] == name


@pytest.mark.parametrize("model", [Jitter(0.2), Drift(0.3, 1.0), Gaps(5, 10), Dropout(2), LabelSwap(2, 20, 80.0),
                                   HeadMotion(5, 10)])
def test_seeded_and_deterministic(model):
    X = grid(n=300, k=8)
    c = lambda: Context(rate=100.0, labels=[f"M{i}" for i in range(8)])  # noqa: E731
    a = model.apply(X, np.random.default_rng(5), c())
    b = model.apply(X, np.random.default_rng(5), c())
    other = model.apply(X, np.random.default_rng(6), c())
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, other, equal_nan=True)
    assert not np.shares_memory(a, X)


def test_jitter_is_white_with_sigma():
    X = grid()
    d = (Jitter(0.1).apply(X, np.random.default_rng(0), Context(100.0, [])) - X) * 1e3
    assert d.std() == pytest.approx(0.1, rel=0.01)
    lag1 = np.corrcoef(d[1:, 0, 0], d[:-1, 0, 0])[0, 1]
    assert abs(lag1) < 0.05


def test_drift_is_low_frequency_with_sigma():
    X = grid(n=6000, k=40)
    rate, cutoff = 120.0, 0.5
    d = (Drift(0.2, cutoff).apply(X, np.random.default_rng(1), Context(rate, [])) - X) * 1e3
    assert d.std() == pytest.approx(0.2, rel=0.15)  # in expectation, a slow process varies between paths
    spec = np.abs(np.fft.rfft(d, axis=0)) ** 2
    f = np.fft.rfftfreq(d.shape[0], 1 / rate)
    assert spec[f > 10 * cutoff].sum() < 0.005 * spec.sum()
    # frame-to-frame steps far smaller than white noise of the same sigma
    assert np.abs(np.diff(d, axis=0)).mean() < 0.05 * 0.2 * 2 / np.sqrt(np.pi)  # white: 0.2 * 2 / sqrt(pi)


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_band_limited_any_length(n):
    x = band_limited(np.random.default_rng(0), n, 60.0, 1.0, (2,))
    assert x.shape == (n, 2) and np.isfinite(x).all()


def test_misplacement_moves_along_the_skin_and_follows_expressions(sample_rig, layout, scene):
    W, clean = scene
    model = Misplacement(1.5)
    c = ctx(sample_rig, layout, W)
    out = model.apply(clean, np.random.default_rng(3), c)
    off = c.truth["misplacement_mm"]
    dist = np.linalg.norm(off, axis=1)
    assert 0.5 < np.median(dist) < 4.0 and dist.max() < 10.0  # 1-3 mm offsets along the skin
    placed = c.truth["placed_layout"]
    np.testing.assert_allclose(placed.positions(sample_rig), layout.positions(sample_rig) + off / 1e3, atol=1e-12)
    # the markers stay glued: at the neutral pose the take is the placed layout exactly
    np.testing.assert_allclose(out, placed.tracks(sample_rig, W), atol=1e-12)
    # the error is not a constant offset: it changes with the expression
    err = out - clean
    assert np.abs(err - err[0]).max() > 1e-4
    # seeded
    again = model.apply(clean, np.random.default_rng(3), ctx(sample_rig, layout, W))
    np.testing.assert_array_equal(again, out)
    assert not np.array_equal(model.apply(clean, np.random.default_rng(4), ctx(sample_rig, layout, W)), out)


def test_misplacement_larger_on_cheeks_and_jaw(sample_rig, layout):
    scales = Misplacement().scales(sample_rig, layout)
    corner = sample_rig.triangles[layout.triangles, np.argmax(layout.barycentric, 1)]
    member = {r: np.isin(corner, sample_rig.regions[r]) for r in DEFAULT_REGION_SCALE}
    only = lambda r: member[r] & ~np.any([m for k, m in member.items() if k != r], axis=0)  # noqa: E731
    assert only("jaw").any() and only("cheeks").any()
    assert (scales[only("jaw")] == 1.5).all() and (scales[only("cheeks")] == 1.5).all()
    assert (scales[member["eyes"]] == 0.5).all() and (scales[member["mouth"]] <= 0.6).all()
    assert (scales[~np.any(list(member.values()), axis=0)] == 1.0).all()
    # and the offsets follow the scales
    big = Misplacement(2.0, {"face": 2.0})
    c = Context(60.0, layout.labels, sample_rig, layout, np.zeros((2, sample_rig.n_shapes)))
    big.apply(layout.tracks(sample_rig, c.weights), np.random.default_rng(0), c)
    small = Misplacement(2.0, {"face": 0.25})
    c2 = Context(60.0, layout.labels, sample_rig, layout, c.weights)
    small.apply(layout.tracks(sample_rig, c.weights), np.random.default_rng(0), c2)
    ratio = np.median(np.linalg.norm(c.truth["misplacement_mm"], axis=1)) / np.median(np.linalg.norm(c2.truth["misplacement_mm"], axis=1))
    assert 5 < ratio < 11


def test_misplacement_needs_the_rig():
    with pytest.raises(ConfigError, match="rig"):
        Misplacement().apply(grid(3, 2), np.random.default_rng(0), Context(60.0, ["a", "b"]))


def test_head_motion_is_rigid_smooth_and_recorded(sample_rig, layout, scene):
    W, clean = scene
    c = ctx(sample_rig, layout, W)
    out = HeadMotion(rotation_deg=8.0, translation_mm=12.0).apply(clean, np.random.default_rng(4), c)
    head = c.truth["head"]
    np.testing.assert_allclose(out, head.apply(clean), atol=1e-15)
    np.testing.assert_allclose(head.remove(out), clean, atol=1e-12)
    D = lambda X: np.linalg.norm(X[:, :, None] - X[:, None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(D(out), D(clean), atol=1e-12)
    ang = matrix_to_euler(head.rotations, "YXZ")
    np.testing.assert_allclose(np.abs(ang).max(0), 8.0, rtol=1e-9)  # peak amplitude per axis
    assert np.abs(np.diff(ang, axis=0)).max() < 1.0  # smooth at 60 Hz
    # the pivot's motion is the translation: peak 12 mm per axis
    pivot = sample_rig.bounds().mean(0)
    moved = head.apply(pivot[None])[:, 0] - pivot
    np.testing.assert_allclose(np.abs(moved).max(0) * 1e3, 12.0, rtol=1e-9)


def test_gaps_dropout_and_truth():
    X = grid(n=500, k=10)
    c = Context(100.0, [f"M{i}" for i in range(10)])
    out = Gaps(count=8, mean_length_frames=25).apply(X, np.random.default_rng(0), c)
    miss = np.isnan(out[..., 0])
    np.testing.assert_array_equal(miss, c.truth["gaps"])
    assert np.isnan(out[miss]).all() and np.array_equal(out[~miss], X[~miss])
    assert 0 < miss.sum() <= 8 * 500
    out = Dropout(count=3).apply(out, np.random.default_rng(0), c)
    gone = np.isnan(out[..., 0]).all(0)
    assert gone.sum() == 3 and sorted(c.truth["dropout"]) == sorted(np.array(c.labels)[gone].tolist())


def test_label_swap_trades_nearby_markers():
    rng = np.random.default_rng(0)
    X = np.broadcast_to(np.array([[0, 0, 0], [0.01, 0, 0], [0.5, 0, 0], [0.51, 0, 0]]), (200, 4, 3)).copy()
    X += rng.normal(size=X.shape) * 1e-5
    c = Context(100.0, ["A", "B", "C", "D"])
    out = LabelSwap(count=3, mean_length_frames=40, max_distance_mm=25).apply(X, np.random.default_rng(1), c)
    assert len(c.truth["swaps"]) == 3
    expect = X.copy()
    for sw in c.truth["swaps"]:
        i, j = (c.labels.index(s) for s in sw["labels"])
        assert {i, j} in ({0, 1}, {2, 3})  # only neighbours within 25 mm
        a, b = sw["frames"]
        expect[a:b, [i, j]] = expect[a:b, [j, i]]
    np.testing.assert_array_equal(out, expect)


@pytest.mark.parametrize("make, needle", [
    (lambda: Jitter(-1), "sigma_mm"), (lambda: Drift(0.1, 0), "cutoff_hz"), (lambda: Gaps(2.5), "'count' parameter of Gaps must be an int"),
    (lambda: HeadMotion(pivot=(1, 2)), "pivot"), (lambda: Misplacement(1, {"jaw": float("nan")}), "region_scale"),
    (lambda: from_settings({"name": "nope"}), "unknown noise"), (lambda: from_settings({"name": "jitter", "x": 1}), "jitter"),
])
def test_bad_parameters(make, needle):
    with pytest.raises(ConfigError, match=needle):
        make()
