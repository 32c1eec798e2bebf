"""Gap filling: splines on short gaps, rigid fills from neighbours on long ones, unfilled samples flagged."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocaptools import synth
from mocaptools.capture import RigidMotion, fill_gaps
from mocaptools.simulate import Gaps, simulate
from mocaptools.capture.gaps import OBSERVED, RIGID, SPLINE, UNFILLED, runs
from mocaptools.errors import MocapError
from mocaptools.layout.core import vertex_markers
from mocaptools.markers import MarkerTake

RATE = 120.0


def smooth_tracks(n: int = 1200, k: int = 8, seed: int = 0) -> np.ndarray:
    """Sums of sinusoids below 2 Hz, a few mm: facial-marker-like motion at 120 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    f, ph = rng.uniform(0.2, 2.0, (k, 3, 4)), rng.uniform(0, 2 * np.pi, (k, 3, 4))
    a = rng.uniform(1, 3, (k, 3, 4)) * 1e-3
    return (a * np.sin(2 * np.pi * f * t[:, None, None, None] + ph)).sum(-1)


def rigid_cluster(n: int = 1200, k: int = 8, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    ref = rng.normal(size=(k, 3)) * 0.015
    angles = np.stack([30 * np.sin(t), 20 * np.sin(0.7 * t), 10 * np.cos(t)], 1)
    return RigidMotion.from_euler(angles, np.stack([0.1 * np.sin(t)] * 3, 1), RATE).apply(ref)


def test_smoothing_spline_on_noisy_tracks():
    X = smooth_tracks(n=2400, k=6, seed=4)
    noisy = X + np.random.default_rng(5).normal(size=X.shape) * 0.1e-3
    G = noisy.copy()
    gap = np.zeros(G.shape[:2], dtype=bool)
    rng = np.random.default_rng(6)
    for _ in range(40):
        k, a = rng.integers(6), rng.integers(20, 2360)
        gap[a : a + rng.integers(3, 11), k] = True
    G[gap] = np.nan
    err = {s: np.linalg.norm(fill_gaps(G, smoothing=s).positions[gap] - X[gap], axis=-1) * 1e3 for s in (True, False)}
    assert np.median(err[True]) < 0.15  # mm, with 0.1 mm jitter per axis (0.17 mm per sample)
    assert np.median(err[True]) < 0.5 * np.median(err[False])  # the interpolating spline follows the noise


def test_spline_on_short_gaps():
    X = smooth_tracks()
    G = X.copy()
    rng = np.random.default_rng(1)
    for k, a in enumerate(rng.integers(20, 1100, 8)):
        G[a : a + 10, k] = np.nan
    r = fill_gaps(G, max_spline_frames=10)
    gap = np.isnan(G[..., 0])
    assert (r.method[gap] == SPLINE).all() and (r.method[~gap] == OBSERVED).all()
    err = np.abs(r.positions[gap] - X[gap]).max() * 1e3
    assert err < 0.05  # mm, on 10-frame gaps of a few-mm motion
    # a straight line between the gap ends does far worse
    lin = G.copy()
    for k in range(8):
        m = gap[:, k]
        for c in range(3):
            lin[m, k, c] = np.interp(np.flatnonzero(m), np.flatnonzero(~m), G[~m, k, c])
    assert err < 0.1 * np.abs(lin[gap] - X[gap]).max() * 1e3
    np.testing.assert_array_equal(r.positions[~gap], X[~gap])


def test_rigid_fill_on_long_and_edge_gaps():
    Y = rigid_cluster()
    G = Y.copy()
    G[300:600, 2] = np.nan  # 2.5 s occlusion
    G[:50, 5] = np.nan  # not seen at the start
    G[1100:, 6] = np.nan  # lost at the end
    r = fill_gaps(G)
    gap = np.isnan(G[..., 0])
    assert (r.method[gap] == RIGID).all() and not r.unfilled.any()
    assert np.abs(r.positions[gap] - Y[gap]).max() < 1e-9
    # a spline across the long gap is millimetres off
    spline = fill_gaps(G, max_spline_frames=400, smoothing=False)
    assert np.abs(spline.positions[300:600, 2] - Y[300:600, 2]).max() > 1e-3


def test_rigid_fill_blends_both_ends():
    # a marker that slides relative to its neighbours during the gap: fills from the two ends disagree,
    # the blend meets both without a jump
    Y = rigid_cluster(n=400)
    Y[:, 0] += np.linspace(0, 0.004, 400)[:, None] * np.array([1, 0, 0])
    G = Y.copy()
    G[100:300, 0] = np.nan
    r = fill_gaps(G)
    track = r.positions[:, 0]
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)
    assert steps[98:301].max() < 3 * steps[:98].max()
    assert np.abs(track[100:300] - Y[100:300, 0]).max() < 0.5e-3


def test_unfilled_samples_are_flagged():
    Y = rigid_cluster(n=300, k=5)
    G = Y.copy()
    G[:, 4] = np.nan  # never seen: nothing to carry
    G[100:200, :3] = np.nan  # three of the five gone at once: 1 neighbour left for each
    G[150, 3] = np.nan
    r = fill_gaps(G, max_spline_frames=5)
    assert r.unfilled[:, 4].all()
    assert r.unfilled[100:200, :3].all()
    assert r.method[150, 3] == SPLINE
    assert np.isnan(r.positions[r.unfilled]).all() and np.isfinite(r.positions[~r.unfilled]).all()
    assert r.counts() == {"observed": int((~np.isnan(G[..., 0])).sum()), "spline": 1, "rigid": 0,
                          "unfilled": int(r.unfilled.sum())}


def test_max_rigid_frames():
    Y = rigid_cluster(n=500)
    G = Y.copy()
    G[100:400, 1] = np.nan
    G[450:470, 2] = np.nan
    r = fill_gaps(G, max_spline_frames=0, max_rigid_frames=100)
    assert r.unfilled[100:400, 1].all() and (r.method[450:470, 2] == RIGID).all()


def test_simulated_occlusions_on_the_rig(sample_rig):
    rng = np.random.default_rng(0)
    layout = vertex_markers(sample_rig, rng.choice(sample_rig.regions["face"], 40, replace=False), name="r40")
    curves = synth.performance(sample_rig.shape_names, seconds=5, fps=30, seed=3)
    take, truth = simulate(sample_rig, layout, curves, noise=[Gaps(count=30, mean_length_frames=8)], rate=120, seed=1)
    r = fill_gaps(take, max_spline_frames=12)
    gap = take.missing & ~r.unfilled
    err = np.linalg.norm(r.positions[gap] - truth.clean[gap], axis=-1) * 1e3
    assert gap.sum() > 100 and np.median(err) < 0.05 and np.percentile(err, 95) < 1.5  # mm
    # a sparse random layout leaves a few long gaps without 3 neighbours within 60 mm: flagged, not guessed
    assert r.unfilled.sum() < 0.1 * take.missing.sum() and np.isnan(r.positions[r.unfilled]).all()


@given(st.lists(st.booleans(), max_size=60))
def test_runs_rebuild_the_mask(mask):
    m = np.array(mask, dtype=bool)
    back = np.zeros(m.size, dtype=bool)
    for a, b in runs(m):
        assert a < b and not back[a:b].any()
        back[a:b] = True
    np.testing.assert_array_equal(back, m)


def test_bad_input():
    with pytest.raises(MocapError, match="positions"):
        fill_gaps(np.zeros((4, 3)))
    with pytest.raises(MocapError, match="neighbours"):
        fill_gaps(np.zeros((4, 3, 3)), neighbours=2)
    # a take in, its shape out
    r = fill_gaps(MarkerTake(np.zeros((3, 2, 3)), ["a", "b"], 30.0))
    assert r.positions.shape == (3, 2, 3) and (r.method == OBSERVED).all() and UNFILLED not in r.method
