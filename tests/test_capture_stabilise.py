"""Head stabilisation: known rigid motions recovered despite moving brows, missing markers, fallback frames."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools import synth
from mocaptools.capture import RigidMotion, stabilise, weighted_kabsch
from mocaptools.simulate import HeadMotion, simulate
from mocaptools.capture.stabilise import distance_consistency
from mocaptools.errors import MocapError
from mocaptools.layout.constraints import STABILISATION_SITES, stabilisation_markers
from mocaptools.layout.core import Layout, vertex_markers
from mocaptools.markers import MarkerTake

# six head points (m): forehead centre/left/right, temples, nose bridge
HEAD = np.array([[0, 0.09, 0.08], [0.03, 0.085, 0.075], [-0.03, 0.085, 0.075],
                 [0.07, 0.04, 0.02], [-0.07, 0.04, 0.02], [0, 0.03, 0.1]])


def rot_error_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    E = np.einsum("nji,njk->nik", A, B)
    return np.degrees(np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def head_motion(n: int, seed: int = 0) -> RigidMotion:
    rng = np.random.default_rng(seed)
    angles = np.cumsum(rng.normal(size=(n, 3)), 0) * 0.3
    return RigidMotion.from_euler(angles, np.cumsum(rng.normal(size=(n, 3)), 0) * 2e-4, 120.0)


def brows(n: int, lift_mm: float = 5.0) -> np.ndarray:
    """Two forehead markers rising with the brows (up to ``lift_mm``), the rest rigid."""
    out = np.zeros((n, len(HEAD), 3))
    lift = lift_mm * 1e-3 * np.clip(np.sin(np.arange(n) / 25.0), 0, None)
    out[:, 1, 1] = lift
    out[:, 2, 1] = 0.8 * lift
    return out


def test_recovers_a_known_motion_despite_moving_brows():
    n = 1500
    truth = head_motion(n)
    local = HEAD + brows(n)
    s = stabilise(truth.apply(local), HEAD)
    err = np.linalg.norm(s.positions - local, axis=-1) * 1e3
    assert err.max() < 0.05  # mm, every marker, every frame: the brows' own motion is kept
    assert rot_error_deg(s.motion.rotations, truth.rotations).max() < 0.03  # lifts below the noise floor blend in
    lifted = brows(n)[:, 1, 1] > 0.5e-3
    assert (s.weights[lifted][:, 1] == 0).all()  # brow markers rejected while they are raised
    # a plain least-squares fit is pulled by the brows
    R, t, _ = weighted_kabsch(HEAD, truth.apply(local), np.ones((n, len(HEAD))))
    ls = np.linalg.norm(RigidMotion(R, t, 120.0).remove(truth.apply(local)) - local, axis=-1) * 1e3
    assert ls.max() > 1.0


def test_missing_markers_per_frame():
    n = 800
    truth = head_motion(n, seed=1)
    rng = np.random.default_rng(2)
    X = truth.apply(HEAD + brows(n))
    hide = rng.random((n, len(HEAD))) < 0.3
    hide[(~hide).sum(1) < 3] = False  # keep at least 3 per frame
    X[hide] = np.nan
    # noise-free data: a lower noise floor lets the fit reject even the first 0.1 mm of a brow raise
    s = stabilise(X, HEAD, rate=120.0, noise_floor_mm=1e-3)
    seen = ~hide
    assert s.valid.all() and np.isnan(s.positions[hide]).all()
    # frames with 3 markers, one a raised brow, are ambiguous for any fit: judge those with 3 rigid ones seen
    ok = seen[:, [0, 3, 4, 5]].sum(1) >= 3
    assert ok.mean() > 0.6
    err = np.linalg.norm(s.positions - (HEAD + brows(n)), axis=-1) * 1e3
    assert err[ok][seen[ok]].max() < 0.05


def test_rigid_poses_are_stabilises_poses_with_their_fallback():
    """`rigid_poses` (what a session uses) is `stabilise`'s fit: the same poses, weights and fallback frames."""
    from mocaptools.capture.stabilise import rigid_poses

    n = 600
    X = head_motion(n, seed=3).apply(HEAD + brows(n))
    rng = np.random.default_rng(4)
    X[rng.random((n, len(HEAD))) < 0.25] = np.nan
    X[:40, :2] = np.nan  # the two stabilisation markers hidden: fitted on every visible marker
    X[40:45] = np.nan  # nothing seen: no pose
    mask = np.zeros(len(HEAD), dtype=bool)
    mask[[0, 3, 4]] = True
    s = stabilise(X, HEAD, mask, rate=120.0)
    R, t, W, ok, fallback = rigid_poses(X, HEAD, mask)
    assert np.array_equal(R, s.motion.rotations, equal_nan=True) and np.array_equal(t, s.motion.translations, equal_nan=True)
    assert np.array_equal(W, s.weights) and np.array_equal(ok, s.valid) and np.array_equal(fallback, s.fallback)
    assert fallback[:40].any() and not ok[40:45].any() and np.isnan(R[40:45]).all()
    with pytest.raises(MocapError, match="min_markers"):
        rigid_poses(X, HEAD, mask, min_markers=2)


def test_plain_start_for_markers_that_barely_move():
    """``init="plain"`` (one unweighted fit, O(K)) finds the pose of quiet markers as the distance start does,
    and keeps rejecting a marker that moves; an unknown start is refused."""
    n = 600
    truth = head_motion(n, seed=5)
    rng = np.random.default_rng(6)
    local = np.repeat(HEAD[None], n, axis=0)
    local[:, 0, 1] += np.linspace(0, 3e-3, n)  # one of six markers drifts 3 mm
    X = truth.apply(local) + rng.normal(size=(n, len(HEAD), 3)) * 0.05e-3
    plain = stabilise(X, HEAD, init="plain", tukey_steps=3)
    dist = stabilise(X, HEAD)
    err_plain, err_dist = (rot_error_deg(s.motion.rotations, truth.rotations) for s in (plain, dist))
    assert err_plain.max() < 0.15 and err_plain.mean() < 1.05 * err_dist.mean()
    assert (plain.weights[-100:, 0] == 0).all()
    with pytest.raises(MocapError, match="init"):
        stabilise(X, HEAD, init="median")


def test_jitter_residual_is_reported():
    n = 2000
    truth = head_motion(n, seed=3)
    rng = np.random.default_rng(4)
    X = truth.apply(HEAD) + rng.normal(size=(n, len(HEAD), 3)) * 0.1e-3
    s = stabilise(X, HEAD)
    summary = s.summary()
    # RMS residual of 6 markers after a 6-dof fit: sigma * sqrt(3 * (1 - 6 / 18)) ~ 0.14 mm
    assert 0.08 < summary["residual_median_mm"] < 0.2
    assert summary["unfitted"] == 0 and summary["frames"] == n
    assert rot_error_deg(s.motion.rotations, truth.rotations).mean() < 0.15


@pytest.fixture(scope="module")
def rig_layout(sample_rig):
    rng = np.random.default_rng(0)
    face = vertex_markers(sample_rig, rng.choice(sample_rig.regions["face"], 24, replace=False), name="r24")
    return Layout(face.markers + stabilisation_markers(sample_rig, list(STABILISATION_SITES)), "r24+stab")


def test_simulated_session(sample_rig, rig_layout):
    curves = synth.performance(sample_rig.shape_names, seconds=4, fps=30, seed=1)
    take, truth = simulate(sample_rig, rig_layout, curves, noise=[HeadMotion(10, 20)], rate=60, seed=0)
    ref = rig_layout.positions(sample_rig)
    stab = [m.name for m in rig_layout.markers if m.role == "stabilisation"]
    s = stabilise(take, ref, stab)
    assert np.abs(s.positions - truth.clean).max() < 0.05e-3
    assert s.summary()["residual_max_mm"] < 0.01
    # fallback: every other frame without any stabilisation marker → fit on all markers, robustly
    X = take.positions.copy()
    X[::2][:, rig_layout.stabilisation] = np.nan
    f = stabilise(MarkerTake(X, take.labels, take.rate), ref, rig_layout.stabilisation)
    assert f.fallback[::2].all() and not f.fallback[1::2].any()
    err = np.linalg.norm(f.positions - truth.clean, axis=-1)[::2] * 1e3
    R, t, _ = weighted_kabsch(ref, X[::2], np.isfinite(X[::2, :, 0]).astype(float))
    ls = np.linalg.norm(RigidMotion(R, t, 60.0).remove(X[::2]) - truth.clean[::2], axis=-1) * 1e3
    assert np.nanmedian(err) < 0.5 * np.nanmedian(ls)  # reweighting keeps the quasi-rigid markers


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(3, 9))
def test_weighted_kabsch_exact(seed, k):
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(k, 3)) * 0.05
    m = head_motion(4, seed)
    W = rng.uniform(0.1, 1.0, size=(4, k))
    R, t, ok = weighted_kabsch(S, m.apply(S), W)
    assert ok.all()
    np.testing.assert_allclose(R, m.rotations, atol=1e-9)
    np.testing.assert_allclose(t, m.translations, atol=1e-10)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_degenerate_frames_are_flagged():
    X = np.broadcast_to(HEAD, (3, 6, 3)).copy()
    X[1, 2:] = np.nan  # two markers left
    X[2] = np.nan
    s = stabilise(X, HEAD)
    assert s.valid.tolist() == [True, False, False]
    assert np.isnan(s.positions[1:]).all() and np.isnan(s.residual_mm[1:]).all()
    assert np.isnan(s.motion.rotations[1:]).all() and np.isfinite(s.motion.rotations[0]).all()
    line = np.zeros((1, 4, 3))
    line[0, :, 0] = [0, 1, 2, 3]
    assert not weighted_kabsch(line[0], line, np.ones((1, 4)))[2][0]


def test_distance_consistency_flags_the_moved_marker():
    X = (HEAD + brows(60, lift_mm=4.0))[None, 40]
    score = distance_consistency(HEAD, head_motion(1).apply(X), np.ones((1, 6), dtype=bool))
    assert np.argmax(score[0]) in (1, 2) and score[0, [0, 3, 4, 5]].max() < 1e-12


def test_bad_input():
    with pytest.raises(MocapError, match="do not match"):
        stabilise(np.zeros((3, 4, 3)), HEAD)
    with pytest.raises(MocapError, match="no markers labelled"):
        stabilise(MarkerTake(np.zeros((2, 6, 3)), list("abcdef"), 30.0), HEAD, ["zz"])
    with pytest.raises(MocapError, match="min_markers"):
        stabilise(np.zeros((2, 6, 3)), HEAD, min_markers=2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(3, 12), noise=st.sampled_from([0.0, 1e-4, 1e-2]))
def test_kabsch_qcp_matches_the_svd(seed, k, noise):
    """The quaternion (QCP) rotation is the SVD's Kabsch rotation on noisy, weighted fits, per-frame sources too."""
    from mocaptools.pose import _nearest_rotation

    rng = np.random.default_rng(seed)
    n = 16
    S = rng.normal(size=(n, k, 3)) * 0.05
    m = head_motion(n, seed)
    X = np.einsum("nij,nkj->nki", m.rotations, S) + m.translations[:, None]
    X = X + rng.normal(scale=noise, size=X.shape)
    W = rng.uniform(0.1, 1.0, size=(n, k))
    R, t, ok = weighted_kabsch(S, X, W)
    Wn = W / W.sum(1, keepdims=True)
    sb, xb = np.einsum("nk,nkx->nx", Wn, S), np.einsum("nk,nkx->nx", Wn, X)
    H = np.einsum("nk,nki,nkj->nij", Wn, S - sb[:, None], X - xb[:, None])
    U, sv, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    V = Vt.transpose(0, 2, 1).copy()
    V[:, :, 2] *= d[:, None]
    # both answers are as good as the fit is conditioned: three markers drawn nearly in a line (σ₂/σ₁ ~ 1e-5) leave
    # the turn about that line loose, and there the two agree to about 1e-8 · σ₁/σ₂, not to 1e-8
    tol = 1e-8 * np.maximum(1.0, sv[:, 0] / np.maximum(sv[:, 1], 1e-300))
    assert (np.abs(R - V @ U.transpose(0, 2, 1)).max((1, 2)) <= tol).all()
    assert ok.all() and np.allclose(np.linalg.det(R), 1.0)
    unknown = np.full(n, np.nan)  # no bound for the top eigenvalue: QCP cannot start, so it is not sure and the SVD answers
    R2, ok2 = _nearest_rotation(H, unknown)
    assert (np.abs(R2 - R).max((1, 2)) <= tol).all()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), scale=st.floats(1e-6, 1e6), rank=st.integers(1, 4))
def test_the_four_by_four_determinants_are_lapacks(seed, n, scale, rank):
    """QCP's constant term: the expansion in 2 × 2 minors against numpy's LU determinant, singular matrices too."""
    from mocaptools.pose import _det4

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, 4, rank)) @ rng.normal(size=(n, rank, 4)) * scale
    got = _det4(np.moveaxis(A, 0, 2))
    want = np.linalg.det(A)
    size = np.prod(np.linalg.norm(A, axis=2), axis=1)  # Hadamard's bound on |det|: the scale of the rounding
    assert (np.abs(got - want) <= 1e-12 * size).all()


def test_finite_points_and_norms():
    from mocaptools.linalg import finite_points, point_norms, point_sq_norms

    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 7, 3))
    X[rng.uniform(size=X.shape) < 0.1] = np.nan
    X[3, 2, 1], X[4, 4, 0], X[5, 1, 2] = np.inf, -np.inf, 1e308
    assert (finite_points(X) == np.isfinite(X).all(-1)).all()
    D = rng.normal(size=(9, 4, 3))
    np.testing.assert_allclose(point_norms(D), np.linalg.norm(D, axis=-1), rtol=1e-15)
    np.testing.assert_allclose(point_sq_norms(D), (D**2).sum(-1), rtol=1e-15)


def _face_markers(sample_rig, n: int, seed: int):
    """Head-frame markers of ``n`` frames of random expressions on 30 face vertices, and the layout's PoseBasis."""
    from mocaptools.capture.stabilise import PoseBasis

    rng = np.random.default_rng(seed)
    ids = rng.choice(sample_rig.regions["face"], 30, replace=False)
    x0, D = sample_rig.neutral[ids], np.asarray(sample_rig.deltas[:, ids], dtype=np.float64)
    W = rng.uniform(0, 1, (n, D.shape[0])) * (rng.uniform(size=(n, D.shape[0])) < 0.3)
    return x0 + np.einsum("nl,lkc->nkc", W, D), PoseBasis.of(x0, D), rng


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), deg=st.floats(0.0, 12.0), mm=st.floats(0.0, 20.0))
def test_refine_poses_recovers_a_pose_degrees_off(sample_rig, seed, deg, mm):
    """A first fit several degrees off (skin stand-ins moving with the face) is corrected, not kept."""
    from scipy.spatial.transform import Rotation

    from mocaptools.capture.stabilise import refine_poses

    X, basis, rng = _face_markers(sample_rig, 8, seed)
    axes = rng.normal(size=(8, 3))
    E_true = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(deg)).as_matrix()
    d_true = rng.normal(size=(8, 3)) * mm * 1e-3 / np.sqrt(3)
    S = np.matmul(X, E_true.transpose(0, 2, 1)) + d_true[:, None]  # (S − d) E = X
    E, d, ok = refine_poses(S, basis)
    assert ok.all()
    assert np.abs(np.matmul(S - d[:, None], E) - X).max() < 3e-5  # 0.03 mm (float32 products, the ridge) of the truth


def test_refine_poses_leaves_an_outlier_out(sample_rig):
    """One marker 30 mm off (a ghost or a swap) on frames that are also 3 degrees off: the pose is found on the others."""
    from scipy.spatial.transform import Rotation

    from mocaptools.capture.stabilise import refine_poses

    X, basis, rng = _face_markers(sample_rig, 6, 3)
    E_true = Rotation.from_rotvec(rng.normal(size=(6, 3)) * np.radians(3.0) / np.sqrt(3)).as_matrix()
    S = np.matmul(X, E_true.transpose(0, 2, 1))
    S[:, 7] += [0.03, 0.0, 0.0]
    E, d, ok = refine_poses(S, basis)
    assert ok.all()
    err = np.linalg.norm(np.matmul(S - d[:, None], E) - X, axis=-1)
    assert np.delete(err, 7, axis=1).max() < 3e-5
    assert (err[:, 7] > 0.029).all()  # the outlier stays where it was seen
