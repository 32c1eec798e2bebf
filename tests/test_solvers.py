"""Baseline solvers and the batched bounded solvers behind them."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel
from sklearn.linear_model import Ridge
from sklearn.utils.estimator_checks import parametrize_with_checks
from threadpoolctl import threadpool_limits

from mocaptools import registry
from mocaptools.errors import SolveError
from mocaptools.solve import qp
from mocaptools.solve import (BoundedLSQSolver, ExactGPSolver, PriorLSQSolver, RidgeSolver, SOGPRegressor, box_qp,
                              estimate_noise, estimate_noise_marginal, smooth_box_qp,
                              training_pairs)
from mocaptools.solve.qp import second_difference_gram
from solve_helpers import jittered, per_shape_layout, rom, take


def bvls(A, b, lo=0.0, hi=1.0):
    with threadpool_limits(limits=1):  # threaded BLAS crawls on these tiny problems on a busy machine
        return lsq_linear(A, b, bounds=(lo, hi), method="bvls", tol=1e-13, lsmr_tol=None).x


def ill_posed(seed, n=40, m=30, L=12):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, L)) * np.logspace(0, -2, L)
    W = np.clip(rng.normal(0.2, 0.5, size=(n, L)), 0, 1)
    B = W @ A.T + rng.normal(scale=0.02, size=(n, m))
    return A, B


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 30), st.integers(1, 10), st.floats(0.0, 1e-2))
def test_box_qp_matches_scipy_per_frame(seed, n, L, ridge):
    A, B = ill_posed(seed, n=n, m=L + 5, L=L)
    H = A.T @ A + ridge * np.eye(L) + 1e-9 * np.eye(L)
    W = box_qp(H, B @ A)
    Aa = np.vstack([A, np.sqrt(ridge + 1e-9) * np.eye(L)])
    want = np.array([bvls(Aa, np.r_[b, np.zeros(L)]) for b in B])
    np.testing.assert_allclose(W, want, atol=1e-7)
    assert W.min() >= 0.0 and W.max() <= 1.0


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(4, 12))
def test_box_qp_with_fewer_markers_than_shapes_reaches_the_optimum(seed, m):
    """Rank-deficient normal matrix (the paper's 10-marker layouts on 53 shapes): pivoting alone
    cycles here; the active-set finish must reach the optimum without scipy's per-frame fallback."""
    rng = np.random.default_rng(seed)
    L, n = 24, 30
    A = rng.normal(size=(m, L)) * np.logspace(0, -3, L)
    B = np.clip(rng.normal(0.3, 0.4, size=(n, L)), 0, 1) @ A.T + rng.normal(scale=0.05, size=(n, m))
    H = A.T @ A + 1e-12 * np.eye(L)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "_fallback", lambda *a: pytest.fail("fell back to scipy"))
        W = box_qp(H, B @ A)
    assert W.min() >= 0.0 and W.max() <= 1.0
    want = np.array([bvls(A, b) for b in B])
    cost = lambda W: ((W @ A.T - B) ** 2).sum(1)  # noqa: E731
    # the method stops when no bound weight's gradient breaks the KKT conditions by more than tol_g, so the
    # cost (twice the objective) may exceed the optimum by up to 2·L·tol_g (each weight moves at most 1)
    slack = lambda H, R: 2 * L * qp._tolerances(H, R, np.zeros(L), np.ones(L))[1]  # noqa: E731
    assert np.all(cost(W) <= cost(want) + slack(H, B @ A))
    masks = rng.random(B.shape) > 0.3  # one normal matrix per frame (missing markers)
    Hn = np.einsum("mi,nm,mj->nij", A, masks.astype(float), A) + 1e-12 * np.eye(L)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "_fallback", lambda *a: pytest.fail("fell back to scipy"))
        Wn = box_qp(Hn, (B * masks) @ A)
    tol = slack(Hn, (B * masks) @ A)
    for n in range(len(B)):
        o = masks[n]
        ref = bvls(A[o], B[n, o])
        assert ((A[o] @ Wn[n] - B[n, o]) ** 2).sum() <= ((A[o] @ ref - B[n, o]) ** 2).sum() + tol


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.floats(0.0, 0.05))
def test_box_qp_from_a_guess_reaches_the_same_optimum(seed, n, shift):
    """A warm start (the bound set of nearby right-hand sides, or any guess at all) changes only the path."""
    A, B = ill_posed(seed, n=n, m=20, L=12)
    H = A.T @ A + 1e-9 * np.eye(12)
    cold = box_qp(H, B @ A)
    rng = np.random.default_rng(seed)
    near = box_qp(H, (B + rng.normal(scale=shift + 1e-9, size=B.shape)) @ A)
    for guess in (near, cold, rng.random(cold.shape), np.zeros_like(cold)):
        np.testing.assert_allclose(box_qp(H, B @ A, W0=guess), cold, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 300), st.floats(1e-6, 1.0), st.sampled_from([(0.0, 1.0), (-0.5, 0.5), (0.0, None)]))
def test_box_qp_started_by_admm_ends_at_the_same_optimum(seed, n, ridge, bounds):
    """A cold solve on a well-conditioned shared H starts pivoting from a few ADMM steps: the same KKT point as from
    the clipped unconstrained answer (the start without them), to the pivoting's tolerance."""
    A, B = ill_posed(seed, n=n, m=20, L=12)
    H = A.T @ A + ridge * np.eye(12)
    R = B @ A
    lo, hi = bounds
    W0 = np.linalg.solve(H, R.T).T
    assert qp._admm_start(H, R, W0, *qp._bounds(lo, hi, 12)) is not None
    W = box_qp(H, R, lo, hi)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "_admm_start", lambda *a: None)
        plain = box_qp(H, R, lo, hi)
    np.testing.assert_allclose(W, plain, atol=1e-9)
    G = W @ H - R  # KKT: zero gradient on the free weights, pointing out of the box on the bound ones
    lo_, hi_ = np.full(12, lo), np.full(12, np.inf if hi is None else hi)
    free = (W > lo_ + 1e-9) & (W < hi_ - 1e-9)
    tol = 1e-8 * (np.abs(R).max() + np.abs(H).max())
    assert np.abs(G[free]).max(initial=0.0) <= tol
    assert (G[W <= lo_ + 1e-9] >= -tol).all() and (G[W >= hi_ - 1e-9] <= tol).all()


def test_the_admm_start_is_left_out_for_an_ill_conditioned_matrix():
    """Fewer marker coordinates than shapes: many bound sets reach the optimum to the tolerance, so the start stays."""
    A, B = ill_posed(0, n=20, m=8, L=12)
    H = A.T @ A + 1e-12 * np.eye(12)
    lo, hi = qp._bounds(0.0, 1.0, 12)
    assert qp._admm_start(H, B @ A, np.zeros((20, 12)), lo, hi) is None


def test_box_qp_shared_matrix_solves_only_the_free_block():
    """The shared-H path (free blocks grouped by size) equals the per-frame-H path, with the bound rows masked."""
    A, B = ill_posed(4, n=300, m=40, L=20)
    H = A.T @ A + 1e-9 * np.eye(20)
    R = B @ A
    rng = np.random.default_rng(0)
    state = rng.choice([qp.FREE, qp.LOW, qp.UP], size=R.shape, p=[0.5, 0.4, 0.1]).astype(np.int8)
    state[0] = qp.FREE
    state[1] = qp.LOW
    lo, hi = np.zeros(20), np.ones(20)
    shared = qp._solve_free_dense(H, R, state, lo, hi)
    per_frame = qp._solve_free_dense(np.broadcast_to(H, (300, 20, 20)).copy(), R, state, lo, hi)
    np.testing.assert_allclose(shared, per_frame, atol=1e-9)
    np.testing.assert_array_equal(shared[1], lo)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), p_free=st.sampled_from([0.2, 0.5, 0.8, 0.95]))
def test_box_qp_bound_block_equals_free_block(seed, p_free):
    """Frames with fewer bound than free weights solve the bound block of H⁻¹: the same answer as the free block,
    and box_qp the same as scipy's BVLS; an ill-conditioned H (no accurate inverse) keeps the free block."""
    rng = np.random.default_rng(seed)
    L = 12
    A = rng.normal(size=(30, L))
    H = A.T @ A + 1e-3 * np.eye(L)
    R = rng.normal(size=(200, L)) @ H * 0.5
    state = rng.choice([qp.FREE, qp.LOW, qp.UP], size=R.shape, p=[p_free, (1 - p_free) * 0.7, (1 - p_free) * 0.3]).astype(np.int8)
    lo, hi = np.zeros(L), np.ones(L)
    assert qp._inverse(H) is not None
    shared = qp._solve_free_dense(H, R, state, lo, hi)
    per_frame = qp._solve_free_dense(np.broadcast_to(H, (200, L, L)).copy(), R, state, lo, hi)
    np.testing.assert_allclose(shared, per_frame, atol=1e-9)
    W = box_qp(H, R)
    C = np.linalg.cholesky(H)
    for k in range(0, 200, 40):  # ½wᵀHw − rᵀw = ½‖Cᵀw − C⁻¹r‖² + const
        ref = lsq_linear(C.T, np.linalg.solve(C, R[k]), bounds=(0, 1), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(W[k], ref, atol=1e-8)
    bad = np.diag(np.r_[1.0, np.full(L - 1, 1e-9)])
    assert qp._inverse(bad) is None


def test_box_qp_with_a_normal_matrix_per_frame_and_other_bounds():
    A, B = ill_posed(1, n=25)
    rng = np.random.default_rng(2)
    masks = rng.random(B.shape) > 0.3
    H = np.einsum("mi,nm,mj->nij", A, masks.astype(float), A) + 1e-6 * np.eye(A.shape[1])
    R = (B * masks) @ A
    lo, hi = -0.2, np.linspace(0.5, 1.0, A.shape[1])
    W = box_qp(H, R, lo, hi)
    for n in range(len(B)):
        o = masks[n]
        Aa = np.vstack([A[o], 1e-3 * np.eye(A.shape[1])])
        np.testing.assert_allclose(W[n], bvls(Aa, np.r_[B[n, o], np.zeros(A.shape[1])], lo, hi), atol=1e-7)


def stacked_smooth_reference(A, B, lam, ridge):
    """The coupled problem written as one bounded least-squares problem over all frames (small N only)."""
    n, L = B.shape[0], A.shape[1]
    rows = [np.kron(np.eye(n), A), np.sqrt(ridge) * np.eye(n * L)]
    D = np.zeros((n - 2, n))
    for i in range(n - 2):
        D[i, i : i + 3] = (1.0, -2.0, 1.0)
    rows.append(np.kron(D, np.diag(np.sqrt(lam))))
    M = np.vstack(rows)
    rhs = np.r_[B.ravel(), np.zeros(n * L), np.zeros((n - 2) * L)]
    return bvls(M, rhs).reshape(n, L)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_box_qp_matches_the_stacked_problem(seed):
    A, B = ill_posed(seed, n=24, m=10, L=5)
    lam = np.array([0.0, 0.3, 1.0, 5.0, 20.0])
    ridge = 1e-3
    H = A.T @ A + ridge * np.eye(5)
    W = smooth_box_qp(H, B @ A, lam, tol=1e-8, max_iter=3000, polish=10)
    want = stacked_smooth_reference(A, B, np.maximum(lam, 1e-9 * lam.max()), ridge)
    np.testing.assert_allclose(W, want, atol=1e-6)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_admm_started_with_its_dual_at_the_answer_stays_there(seed):
    """The dual implied by an answer is ADMM's fixed point: one iteration from the exact answer moves nothing,
    while the zero dual moves the weights at bounds; from a perturbed answer it reaches the same minimiser."""
    from mocaptools.solve import qp

    A, B = ill_posed(seed, n=30, m=10, L=5)
    lam = np.array([0.3, 1.0, 5.0, 20.0, 0.1])
    H = A.T @ A + 1e-3 * np.eye(5)
    R = B @ A
    exact = smooth_box_qp(H, R, lam, tol=1e-10, max_iter=5000, polish=10)
    G = qp._matvec(H, lam, exact) - R
    assume(np.abs(exact - np.clip(exact - G, 0.0, 1.0)).max() < 1e-9)  # the reference is the minimiser (1 seed in 1,000 is not)
    lo, hi = qp._bounds(0.0, 1.0, 5)
    kept = qp._admm(H, lam, R, lo, hi, exact, tol=1e-5, max_iter=1, dual_start=True)
    np.testing.assert_allclose(kept, exact, atol=1e-9)
    if ((exact <= 0) | (exact >= 1)).any():  # bound weights: the zero dual does not hold them there
        assert np.abs(qp._admm(H, lam, R, lo, hi, exact, tol=1e-5, max_iter=1) - exact).max() > 1e-6
    near = np.clip(exact + np.random.default_rng(seed).normal(scale=0.02, size=exact.shape), 0, 1)
    warm = smooth_box_qp(H, R, lam, W0=near, tol=1e-10, max_iter=5000, polish=10, dual_start=True)
    np.testing.assert_allclose(warm, exact, atol=1e-6)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 7, 50])
def test_second_difference_gram_is_dtd(n):
    D = np.zeros((max(n - 2, 0), n))
    for i in range(n - 2):
        D[i, i : i + 3] = (1.0, -2.0, 1.0)
    G = D.T @ D
    d0, d1, d2 = second_difference_gram(n)
    np.testing.assert_array_equal(d0, np.diag(G))
    np.testing.assert_array_equal(d1, np.diag(G, 1))
    np.testing.assert_array_equal(d2, np.diag(G, 2))


@pytest.fixture(scope="module")
def pairs(sample_rig):
    layout = per_shape_layout(sample_rig)
    X, Y = training_pairs(sample_rig, layout, rom(sample_rig, 30.0))
    test = take(sample_rig).weights
    x0, deltas = layout.point_rig(sample_rig)
    return layout, X, Y, test, layout.tracks(sample_rig, test), x0, deltas


def test_bounded_lsq_learns_the_rig_and_inverts_it(pairs):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    fitted = BoundedLSQSolver().fit(X, Y)
    np.testing.assert_allclose(fitted.x0_, x0.ravel(), atol=1e-12)
    np.testing.assert_allclose(fitted.A_, deltas.reshape(len(deltas), -1).T, atol=1e-12)
    exact = BoundedLSQSolver.from_basis(x0, deltas)
    np.testing.assert_allclose(exact.predict(tracks.reshape(len(Wt), -1)), Wt, atol=1e-8)
    np.testing.assert_allclose(fitted.predict(tracks.reshape(len(Wt), -1)), Wt, atol=1e-8)


def test_tikhonov_and_smoothing_reduce_noise(pairs, sample_rig):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    noisy = jittered(tracks, 0.3).reshape(len(Wt), -1)
    err = {}
    for name, kw in {"plain": {}, "tikhonov": {"alpha": 1e-2}, "smooth": {"smooth": 1.0}}.items():
        W = BoundedLSQSolver.from_basis(x0, deltas, **kw).predict(noisy)
        assert W.min() >= 0 and W.max() <= 1
        err[name] = np.sqrt(np.mean((W - Wt) ** 2))
    assert err["tikhonov"] < err["plain"] and err["smooth"] < err["plain"]


def test_missing_coordinates_are_dropped_per_frame(pairs):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    Xn = jittered(tracks, 0.2).reshape(len(Wt), -1)
    rng = np.random.default_rng(5)
    K = len(layout)
    gone = rng.random((len(Wt), K)) < 0.2
    blind = 5 + int(np.argmax(Wt[5:-5].sum(1)))
    gone[blind] = True  # one frame, mid-expression, with no marker at all
    Xm = Xn.copy()
    Xm[np.repeat(gone, 3, axis=1)] = np.nan
    solver = BoundedLSQSolver.from_basis(x0, deltas, alpha=1e-3)
    W = solver.predict(Xm)
    assert np.isfinite(W).all()
    A = solver.A_
    reg = np.sqrt((1e-3 + 1e-12) * np.mean((A * A).sum(0)))
    for n in (0, 1, 2, blind + 1):
        o = ~np.isnan(Xm[n])
        Aa = np.vstack([A[o], reg * np.eye(A.shape[1])])
        np.testing.assert_allclose(W[n], bvls(Aa, np.r_[Xm[n, o] - solver.x0_[o], np.zeros(A.shape[1])]), atol=1e-6)
    np.testing.assert_allclose(W[blind], 0.0, atol=1e-9)  # no data, Tikhonov prior: rest pose
    smooth = BoundedLSQSolver.from_basis(x0, deltas, alpha=1e-3, smooth=1.0).predict(Xm)
    assert np.isfinite(smooth).all()
    assert np.abs(smooth[blind] - Wt[blind]).mean() < 0.3 * np.abs(W[blind] - Wt[blind]).mean()  # bridged by its neighbours


def test_noise_estimate_from_the_residual(pairs):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    A = deltas.reshape(len(deltas), -1).T
    for mm in (0.05, 0.5):
        B = jittered(tracks, mm, seed=3).reshape(len(Wt), -1) - x0.ravel()
        assert estimate_noise(A, B) == pytest.approx(mm / 1000, rel=0.1)
        B[::3, :6] = np.nan
        assert estimate_noise(A, B) == pytest.approx(mm / 1000, rel=0.1)
    A_wide = np.random.default_rng(0).normal(size=(5, 8))  # fewer coordinates than shapes: nothing left over
    assert np.isnan(estimate_noise(A_wide, np.random.default_rng(1).normal(size=(10, 5))))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), m=st.integers(4, 30), rank=st.integers(1, 6), sigma=st.sampled_from([0.0, 1e-6, 1e-3]),
       missing=st.booleans())
def test_noise_estimate_is_the_median_of_the_explicit_residuals(seed, m, rank, sigma, missing):
    """σ̂² is the χ²-corrected median of ‖b − A A⁺b‖² / (m − rank) over the frames (each incomplete frame on its
    observed rows), for rank-deficient rigs too; a noise-free take gives about 0, never NaN or a negative square."""
    rng = np.random.default_rng(seed)
    assume(rank < m)
    A = rng.normal(size=(m, rank)) @ rng.normal(size=(rank, 7))  # 7 shapes of rank ≤ rank
    B = rng.normal(scale=5e-3, size=(40, 7)) @ A.T + rng.normal(scale=sigma, size=(40, m))
    if missing:
        B[rng.random(B.shape) < 0.1] = np.nan
    ratios = []
    for b in B:
        o = np.isfinite(b)
        k = int(o.sum()) - np.linalg.matrix_rank(A[o], tol=1e-10 * np.linalg.norm(A[o], 2)) if o.any() else 0
        if k > 0:
            r = b[o] - A[o] @ np.linalg.lstsq(A[o], b[o], rcond=None)[0]
            ratios.append(float(r @ r) / (k * (1 - 2 / (9 * k)) ** 3))
    est = estimate_noise(A, B)
    if not ratios:
        assert np.isnan(est)
        return
    assert est == pytest.approx(np.sqrt(np.median(ratios)), rel=1e-6, abs=1e-9)


def test_prior_solver_beats_plain_bounded_lsq_under_noise(pairs):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    prior = PriorLSQSolver().fit(X, Y)
    exact = prior.solve(tracks.reshape(len(Wt), -1))
    assert np.sqrt(np.mean((exact.weights - Wt) ** 2)) < 1e-3
    noisy = jittered(tracks, 0.5).reshape(len(Wt), -1)
    res = prior.solve(noisy)
    assert res.noise == pytest.approx(5e-4, rel=0.15)
    plain = BoundedLSQSolver().fit(X, Y).predict(noisy)
    tik = BoundedLSQSolver(alpha=1e-2).fit(X, Y).predict(noisy)
    err = lambda W: np.sqrt(np.mean((W - Wt) ** 2))  # noqa: E731
    assert err(res.weights) < 0.8 * min(err(plain), err(tik))
    fixed = PriorLSQSolver(noise=5e-4, smooth=0.0, prior_strength=float("inf")).fit(X, Y).solve(noisy)
    assert fixed.noise == 5e-4 and not fixed.smooth.any()
    np.testing.assert_allclose(fixed.prior_mean, Y.mean(0))


@pytest.mark.parametrize("mm", [0.05, 0.5])
def test_prior_solver_estimates_noise_with_fewer_coordinates_than_shapes(mm):
    """No residual is left over (6 coordinates, 8 shapes): σ comes from the marginal likelihood under the prior."""
    rng = np.random.default_rng(0)
    x0, deltas = np.zeros((2, 3)), rng.normal(scale=0.01, size=(8, 2, 3))
    W = np.clip(rng.multivariate_normal(np.full(8, 0.4), 0.02 * np.eye(8), size=4000), 0, 1)
    X = W @ deltas.reshape(8, -1) + rng.normal(scale=mm / 1000, size=(len(W), 6))
    A = deltas.reshape(8, -1).T
    assert np.isnan(estimate_noise(A, X))
    assert estimate_noise_marginal(A, X, W.mean(0), np.cov(W.T)) == pytest.approx(mm / 1000, rel=0.15)
    # The solver's prior comes from another ROM of the same actor (shrunk, so never the take's own statistics):
    # at 0.05 mm the prior's sampling error outweighs the noise, which the estimate then absorbs.
    rom = np.clip(rng.multivariate_normal(np.full(8, 0.4), 0.02 * np.eye(8), size=4000), 0, 1)
    res = PriorLSQSolver.from_basis(x0, deltas, weights=rom).solve(X)
    if mm >= 0.5:
        assert res.noise == pytest.approx(mm / 1000, rel=0.25)
    assert mm / 1000 * 0.75 < res.noise < 0.5e-3 * 1.25
    assert np.sqrt(np.mean((res.weights - W) ** 2)) < 0.8 * np.sqrt(np.mean((W - W.mean(0)) ** 2))
    with pytest.raises(SolveError, match="noise"):  # no complete frame: nothing to estimate from
        PriorLSQSolver.from_basis(x0, deltas, weights=W).predict(np.where(np.eye(6, dtype=bool)[np.arange(30) % 6], np.nan, X[:30]))
    assert np.isfinite(PriorLSQSolver.from_basis(x0, deltas, weights=W, noise=1e-4).predict(X[:30])).all()


def test_ridge_and_exact_gp_match_scikit_learn(pairs):
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    Xt = tracks.reshape(len(Wt), -1)
    ours = RidgeSolver(alpha=1e-6).fit(X, Y).predict(Xt)
    np.testing.assert_allclose(ours, Ridge(alpha=1e-6).fit(X, Y).predict(Xt), atol=1e-8)
    gp = ExactGPSolver(n_subsample=80, optimize=False, linear=False, length_scale=0.05, noise=1e-2, random_state=1).fit(X, Y)
    idx = np.sort(np.random.default_rng(1).choice(len(X), 80, replace=False))
    T = (Y - gp.y_mean_) / gp.y_scale_
    ref = GaussianProcessRegressor(ConstantKernel(1.0, "fixed") * RBF(0.05, "fixed"), alpha=1e-2, optimizer=None).fit(X[idx], T[idx])
    mean, std = gp.predict(Xt[:50], return_std=True)
    want, want_std = ref.predict(Xt[:50], return_std=True)
    np.testing.assert_allclose(mean, want * gp.y_scale_ + gp.y_mean_, atol=1e-8)
    np.testing.assert_allclose(std / gp.y_scale_, want_std, atol=1e-8)


def test_exact_gp_fits_hyperparameters_on_part_of_its_subsample(pairs):
    """Hyperparameters from n_hyper frames predict about as well as from the whole subsample, which the model keeps."""
    layout, X, Y, Wt, tracks, x0, deltas = pairs
    Xn = (X - X.mean(0)) / X.std(0).mean()
    Xn = Xn + np.random.default_rng(0).normal(scale=0.05, size=Xn.shape)
    full = ExactGPSolver(n_subsample=300, n_hyper=None, linear=False).fit(Xn, Y)
    part = ExactGPSolver(n_subsample=300, n_hyper=120, linear=False).fit(Xn, Y)
    assert part.X_train_.shape == full.X_train_.shape == (300, X.shape[1])
    np.testing.assert_array_equal(part.X_train_, full.X_train_)
    assert full.length_scale_ != part.length_scale_
    Xt = (tracks.reshape(len(Wt), -1) - X.mean(0)) / X.std(0).mean()
    err = lambda gp: np.sqrt(np.mean((gp.predict(Xt) - Wt) ** 2))  # noqa: E731
    assert err(part) < 1.2 * err(full)
    with pytest.raises(ValueError, match="n_hyper"):
        ExactGPSolver(n_hyper=1).fit(Xn, Y)


@pytest.mark.parametrize("name, cls", [("sogp", SOGPRegressor), ("gp", ExactGPSolver), ("ridge", RidgeSolver),
                                       ("lsq", BoundedLSQSolver), ("prior", PriorLSQSolver)])
def test_solvers_are_registered(name, cls):
    assert registry.get("mocaptools.solvers", name) is cls


def test_bad_bounds_and_parameters(pairs):
    layout, X, Y, *_ = pairs
    with pytest.raises(SolveError, match="'bounds'"):
        BoundedLSQSolver(bounds=(1.0, 0.0)).fit(X, Y)
    with pytest.raises(SolveError, match="'alpha'"):
        BoundedLSQSolver(alpha=-1).fit(X, Y)
    with pytest.raises(SolveError, match="'smooth'"):
        PriorLSQSolver(smooth="lots").fit(X, Y)
    with pytest.raises(SolveError, match="x0 \\(K, 3\\)"):
        BoundedLSQSolver.from_basis(np.zeros((3, 2)), np.zeros((2, 3, 2)))


ORDER_DEPENDENT = {
    "check_methods_sample_order_invariance": "adapts its prior to the take and couples frames over time",
    "check_methods_subset_invariance": "adapts its prior to the take and couples frames over time",
    "check_regressors_train": "models markers as a linear function of the weights, not the reverse",
}


with warnings.catch_warnings():  # scikit-learn's API from mocaptools.sklearn_api, not scikit-learn's base class
    warnings.filterwarnings("ignore", "Estimator .* does not inherit from `sklearn.base.BaseEstimator`", UserWarning)
    _CONTRACT = parametrize_with_checks(
        [RidgeSolver(), ExactGPSolver(n_subsample=40, optimize=False), BoundedLSQSolver(bounds=None), BoundedLSQSolver(),
         PriorLSQSolver(bounds=None)],
        expected_failed_checks=lambda est: ORDER_DEPENDENT if isinstance(est, PriorLSQSolver)
        else {"check_regressors_train": "weights are bounded to [0, 1]"} if getattr(est, "bounds", None) else {},
    )


@_CONTRACT
def test_sklearn_estimator_contract(estimator, check):
    check(estimator)


def test_thin_svd_falls_back_to_gesvd(monkeypatch):
    from mocaptools.linalg import thin_svd

    X = np.random.default_rng(0).normal(size=(40, 6)) @ np.random.default_rng(1).normal(size=(6, 9))  # rank 6
    want = np.linalg.svd(X, compute_uv=False)

    def fails(*a, **k):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(np.linalg, "svd", fails)
    U, s, Vt = thin_svd(X)
    assert U.shape == (40, 9) and Vt.shape == (9, 9)
    np.testing.assert_allclose(s, want, atol=1e-10)
    np.testing.assert_allclose((U * s) @ Vt, X, atol=1e-10)


def test_blas_threads_limits_every_blas_library_and_restores_it():
    from threadpoolctl import threadpool_info

    from mocaptools.linalg import blas_threads

    def counts():
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    before = counts()
    assert before  # numpy's and scipy's BLAS are loaded
    with blas_threads(1):
        assert counts() == [1] * len(before)
        with blas_threads(1):  # nested, as a solver inside a session does
            assert counts() == [1] * len(before)
        assert counts() == [1] * len(before)
    assert counts() == before


def test_ridge_survives_an_svd_that_lapack_gesdd_cannot_converge(shared_data):
    """Noise-free mpeg4-53 markers on ICT actor_D: 159 rank-deficient inputs on which numpy's SVD fails."""
    from threadpoolctl import threadpool_limits

    from mocaptools.io import read_rig
    from mocaptools.layout import empirical
    from mocaptools.paper import derive_seed
    from mocaptools.solve import Normaliser
    from mocaptools.solve.linear import fit_ridge
    from mocaptools.synth import rom

    rig = read_rig(shared_data / "ict-facekit" / "actor_D.glb")
    W = rom(rig.shape_names, seed=derive_seed(0, "rom", 3)).weights
    X = empirical.place("mpeg4-53", rig, check_spacing=False).tracks(rig, W).reshape(len(W), -1)
    Xn = Normaliser.fit(X).transform(X)
    with threadpool_limits(1):
        fit = fit_ridge(Xn, W)
    assert np.sqrt(np.mean((fit.predict(Xn) - W) ** 2)) < 1e-3
