"""Head poses smoothed over time (mocaptools.session.steps.gcv_smooth / smooth_poses)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocaptools.session import steps
from mocaptools.session.steps import gcv_smooth, smooth_poses, smoothing_correction
from mocaptools.simulate import HeadMotion

RATE = 60.0


def _angles_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", A, B) - 1) / 2, -1, 1)))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(3, 80), a=st.floats(-5, 5), b=st.floats(-5, 5), seed=st.integers(0, 2**16))
def test_straight_lines_pass_unchanged_and_the_fit_is_the_penalised_least_squares_one(n, a, b, seed):
    x = np.arange(n, dtype=float)
    Z, s = gcv_smooth(np.c_[a + b * x, b - a * x])
    np.testing.assert_allclose(Z, np.c_[a + b * x, b - a * x], atol=1e-7 * (1 + abs(a) + abs(b)) * n)
    Y = np.random.default_rng(seed).standard_normal((n, 2))
    Z, s = gcv_smooth(Y)
    D = np.diff(np.eye(n), 2, axis=0)
    for k in range(2):  # the chosen weight's penalised fit, exactly (free ends)
        np.testing.assert_allclose(Z[:, k], np.linalg.solve(np.eye(n) + s[k] * D.T @ D, Y[:, k]), rtol=1e-5, atol=1e-6)
    assert set(s) <= set(steps.POSE_SMOOTHNESS)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), scale=st.floats(1e-3, 1e3))
def test_the_smoothing_commutes_with_scale_and_offset(seed, scale):
    Y = np.random.default_rng(seed).standard_normal((50, 3)).cumsum(0)
    Z, s = gcv_smooth(Y)
    Z2, s2 = gcv_smooth(scale * Y + 7.0)
    np.testing.assert_array_equal(s, s2)
    np.testing.assert_allclose(Z2, scale * Z + 7.0, rtol=1e-7, atol=1e-7 * scale * np.abs(Y).max())


def test_white_noise_on_a_slow_curve_is_removed_and_a_fast_curve_is_kept():
    rng = np.random.default_rng(0)
    x = np.arange(1200) / RATE
    slow = np.sin(2 * np.pi * 0.3 * x)
    noisy = slow + 0.01 * rng.standard_normal(x.size)
    Z, s = gcv_smooth(noisy[:, None])
    assert np.sqrt(np.mean((Z[:, 0] - slow) ** 2)) < 0.3 * 0.01  # measured 0.24 of the noise
    fast = np.sin(2 * np.pi * 8.0 * x)  # 8 Hz, no noise: nothing to take away
    Z, s = gcv_smooth(fast[:, None])
    assert np.abs(Z[:, 0] - fast).max() < 0.01 and s[0] == steps.POSE_SMOOTHNESS[0]


def _motion(deg: float, mm: float, hz: float, n: int = 900, seed: int = 0):
    m = HeadMotion(deg, mm, hz).motion(n, RATE, np.random.default_rng(seed), np.array([0.0, 1.6, 0.0]))
    return m.rotations, m.translations


@pytest.mark.parametrize("deg, mm, hz", [(5, 5, 0.3), (20, 20, 0.3), (20, 20, 1.0), (30, 30, 2.0)])
def test_pose_noise_is_removed_and_fast_head_motion_is_not_hurt(deg, mm, hz):
    R, t = _motion(deg, mm, hz)
    rng = np.random.default_rng(1)
    Rn = R @ Rotation.from_rotvec(rng.standard_normal((len(R), 3)) * np.radians(0.06)).as_matrix()
    tn = t + 1e-4 * rng.standard_normal(t.shape)
    centre = np.array([0.0, 1.6, 0.0])
    Rs, ts = smooth_poses(Rn, tn, np.ones(len(R), dtype=bool), centre)
    before, after = _angles_deg(R, Rn).mean(), _angles_deg(R, Rs).mean()
    # measured: 0.096 -> 0.042 deg at 5 deg / 0.3 Hz, -> 0.061 at 20 deg / 0.3 Hz; faster: unchanged (GCV keeps it all)
    assert after <= 1.001 * before
    if hz <= 0.3:
        assert after < 0.7 * before
    p, pn, ps = (np.einsum("nij,j->ni", A, centre) + b for A, b in ((R, t), (Rn, tn), (Rs, ts)))
    assert np.linalg.norm(ps - p, axis=1).mean() <= 1.001 * np.linalg.norm(pn - p, axis=1).mean()


def test_frames_without_a_pose_stay_without_and_a_still_head_is_kept_still():
    R, t = _motion(5, 5, 0.3, n=300)
    valid = np.ones(300, dtype=bool)
    valid[100:130] = False
    R[~valid], t[~valid] = np.nan, np.nan
    Rs, ts = smooth_poses(R, t, valid, np.zeros(3))
    assert np.isnan(Rs[~valid]).all() and np.isfinite(Rs[valid]).all() and np.isnan(ts[~valid]).all()
    assert _angles_deg(R[valid], Rs[valid]).max() < 0.05  # noise-free: kept
    few = np.zeros(300, dtype=bool)
    few[:steps.POSE_SMOOTH_MIN_FRAMES - 1] = True
    assert smooth_poses(R, t, few, np.zeros(3))[0] is R
    still = np.broadcast_to(np.eye(3), (50, 3, 3)).copy()
    Rs, ts = smooth_poses(still, np.zeros((50, 3)), np.ones(50, dtype=bool), np.ones(3))
    np.testing.assert_allclose(Rs, still, atol=1e-12)
    np.testing.assert_allclose(ts, 0.0, atol=1e-12)


def test_the_correction_takes_the_poses_to_the_smoothed_ones():
    R, t = _motion(5, 5, 0.3, n=200)
    rng = np.random.default_rng(2)
    R = R @ Rotation.from_rotvec(rng.standard_normal((200, 3)) * 1e-3).as_matrix()
    valid = np.ones(200, dtype=bool)
    valid[:5] = False
    E, d = smoothing_correction(R, t, valid, np.array([0.0, 1.6, 0.0]))
    Rs, ts = smooth_poses(R, t, valid, np.array([0.0, 1.6, 0.0]))
    np.testing.assert_allclose((R @ E)[valid], Rs[valid], atol=1e-12)
    np.testing.assert_allclose((t + np.einsum("nij,nj->ni", R, d))[valid], ts[valid], atol=1e-12)
    np.testing.assert_array_equal(E[~valid], np.broadcast_to(np.eye(3), (5, 3, 3)))
    assert not d[~valid].any()
    x = rng.standard_normal((200, 3))  # a head-frame point, x_head = (x - t) R, corrected as (x_head - d) E
    np.testing.assert_allclose(np.einsum("nj,nji->ni", x - ts, Rs)[valid],
                               np.einsum("nj,nji->ni", np.einsum("nj,nji->ni", x - t, R) - d, E)[valid], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(1, 50), spread=st.sampled_from([1e-7, 1e-4, 1e-2, 0.5, 3.0]))
def test_the_quaternion_product_and_rotation_vector_are_scipys(seed, n, spread):
    """The smoothing composes rotations and takes rotation vectors by array arithmetic: the same as scipy's Rotation,
    to rounding, for rotations near the reference (a head about its mean) and far from it, either quaternion sign."""
    rng = np.random.default_rng(seed)
    ref = Rotation.random(random_state=seed)
    rot = ref * Rotation.from_rotvec(rng.normal(scale=spread, size=(n, 3)))
    q = rot.as_quat() * rng.choice([-1.0, 1.0], size=(n, 1))
    rel = steps._quat_product(ref.inv().as_quat(), q)
    np.testing.assert_allclose(steps._quat_rotvec(rel), (ref.inv() * rot).as_rotvec(), rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(Rotation.from_quat(steps._quat_product(ref.as_quat(), rel)).as_matrix(), rot.as_matrix(),
                               atol=1e-14)


def test_gcv_terms_are_computed_once_per_length():
    """A session smooths windows of one length three times each: the (k, n) gain terms are shared, read-only."""
    steps._gcv_terms.cache_clear()
    Y = np.random.default_rng(0).normal(size=(200, 6))
    Z1, s1 = gcv_smooth(Y)
    Z2, s2 = gcv_smooth(Y[:, ::-1])
    assert steps._gcv_terms.cache_info().hits >= 1
    np.testing.assert_array_equal(Z1[:, ::-1], Z2)
    assert not steps._gcv_terms(200)[0].flags.writeable


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(1, 40), k=st.integers(1, 30), spread_mm=st.sampled_from([0.05, 0.3, 1.0, 5.0]),
       masked=st.booleans())
def test_huber_threshold_takes_medians_only_where_a_marker_can_be_over_it(seed, n, k, spread_mm, masked):
    """Frames whose residuals all sit under the floor's threshold skip the median: the Huber factors (what the
    threshold is for) are exactly those of the threshold from every frame's median, seen markers only."""
    rng = np.random.default_rng(seed)
    r = np.abs(rng.standard_t(3, size=(n, k))) * spread_mm * 1e-3
    seen = rng.random((n, k)) > 0.2 if masked else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a frame with no seen marker: NaN, scale 0
        med = np.nanmedian(np.where(seen, r, np.nan) if masked else r, axis=1, keepdims=True)
    full = steps.ROBUST_K * np.maximum(1.4826 * np.nan_to_num(med, nan=0.0), steps.ROBUST_FLOOR_M)
    c = steps._huber_threshold(r, seen)
    vis = np.ones_like(r, dtype=bool) if seen is None else seen
    np.testing.assert_array_equal(np.where(vis & (r > c), c / r, 1.0), np.where(vis & (r > full), full / r, 1.0))
    over = np.where(vis, r, 0.0).max(1) > steps.ROBUST_K * steps.ROBUST_FLOOR_M
    np.testing.assert_array_equal(c[over], full[over])
