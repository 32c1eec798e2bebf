"""The ROM prior of the ``prior`` solver: well-posed for any ROM, its strength chosen on the ROM."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.solve import PriorLSQSolver
from mocaptools.solve.rigaware import STRENGTH_GRID
from mocaptools.solve.prior import diagnose_rom, rom_prior


def degenerate_rom(rng, n: int, L: int, *, tie: int, still: int, dup_frames: bool) -> np.ndarray:
    """ROM weights with the defects real files have: tied columns, never-moved shapes, repeated frames."""
    W = np.clip(rng.normal(0.3, 0.25, size=(n, L)), 0, 1)
    for i in range(min(tie, L // 2)):
        W[:, 2 * i + 1] = W[:, 2 * i]  # one Live Link column drives both halves
    if still:
        W[:, -min(still, L):] = 0.0
    if dup_frames:
        W = np.vstack([W, W])
    return W


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 80), L=st.integers(1, 20), tie=st.integers(0, 4), still=st.integers(0, 3),
       dup=st.booleans(), seed=st.integers(0, 2**16))
def test_rom_prior_is_positive_definite_for_any_rom(n, L, tie, still, dup, seed):
    W = degenerate_rom(np.random.default_rng(seed), n, L, tie=tie, still=still, dup_frames=dup)
    mean, cov = rom_prior(W)
    np.testing.assert_allclose(mean, W.mean(0))
    np.testing.assert_allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    np.linalg.cholesky(cov)
    moving = W.std(0) > 1e-6
    np.testing.assert_allclose(np.diag(cov)[moving], W.var(0)[moving], rtol=1e-5)  # variances are the ROM's own
    np.testing.assert_allclose(np.diag(cov)[~moving], 1 / 12)  # still shapes: flat on [0, 1]


def test_rom_prior_keeps_the_correlations_of_a_healthy_rom():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(5000, 1))
    W = np.hstack([z, 0.8 * z + 0.6 * rng.normal(size=(5000, 1)), rng.normal(size=(5000, 3))])
    _, cov = rom_prior(W)
    corr = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
    assert corr == pytest.approx(np.corrcoef(W.T)[0, 1], abs=0.02)


def test_diagnosis_names_tied_and_still_shapes():
    rng = np.random.default_rng(1)
    W = degenerate_rom(rng, 200, 6, tie=1, still=1, dup_frames=False)
    names = ["browInnerUp_L", "browInnerUp_R", "jawOpen", "mouthClose", "eyeBlink_L", "tongueOut"]
    d = diagnose_rom(W, names)
    assert d.tied == [("browInnerUp_L", "browInnerUp_R")] and d.still == ["tongueOut"]
    msg = d.message("rom.csv")
    assert msg.startswith("rom.csv: ") and "browInnerUp_L=browInnerUp_R" in msg and "tongueOut" in msg
    assert diagnose_rom(np.clip(rng.normal(0.5, 0.2, (200, 3)), 0, 1), names[:3]).message() is None


@pytest.mark.parametrize("n", [3, 20, 400])
def test_prior_solver_trains_and_solves_on_a_degenerate_rom(n):
    """Tied, still and duplicated channels, and ROMs shorter than the shape count, used to raise
    'a covariance matrix of the solve is not positive definite'."""
    rng = np.random.default_rng(n)
    L, K = 12, 8
    x0, deltas = rng.normal(size=(K, 3)) * 0.05, rng.normal(scale=0.004, size=(L, K, 3))
    W = degenerate_rom(rng, n, L, tie=2, still=2, dup_frames=True)
    est = PriorLSQSolver.from_basis(x0, deltas, weights=W)
    assert est.prior_strength_ in STRENGTH_GRID
    take = np.clip(rng.normal(0.3, 0.2, size=(50, L)), 0, 1)
    X = x0.ravel() + take @ deltas.reshape(L, -1) + rng.normal(scale=1e-4, size=(50, 3 * K))
    Wh = est.predict(X)
    assert np.isfinite(Wh).all() and (Wh >= 0).all() and (Wh <= 1).all()


def test_prior_strength_is_chosen_on_the_rom_and_saved(tmp_path):
    """"auto" picks ν by held-out ROM blocks (no test take involved); a number is taken as given."""
    rng = np.random.default_rng(2)
    L, K = 10, 12
    x0, deltas = rng.normal(size=(K, 3)) * 0.05, rng.normal(scale=0.004, size=(L, K, 3))
    W = np.clip(rng.normal(0.3, 0.2, size=(1200, L)), 0, 1)
    auto = PriorLSQSolver.from_basis(x0, deltas, weights=W)
    scores = auto.strength_scores_
    assert set(scores) == set(STRENGTH_GRID) and scores[auto.prior_strength_] == min(scores.values())
    again = PriorLSQSolver.from_basis(x0, deltas, weights=W)
    assert again.prior_strength_ == auto.prior_strength_  # seeded
    fixed = PriorLSQSolver.from_basis(x0, deltas, weights=W, prior_strength=30.0)
    assert fixed.prior_strength_ == 30.0 and not hasattr(fixed, "strength_scores_")
    meta, arrays = auto.to_state()
    assert PriorLSQSolver.from_state(meta, arrays).prior_strength_ == auto.prior_strength_
    del meta["prior_strength_"]  # a model written before the strength was chosen
    assert PriorLSQSolver.from_state(meta, arrays)._strength() == 10.0


def test_the_strength_is_chosen_with_the_solver_s_own_em():
    """The held-out ROM blocks are solved by the class being fitted, so a subclass that changes the EM
    (a variant of the take-adapted prior) has its strength chosen for that EM, not for the base class's."""
    seen = []

    class Variant(PriorLSQSolver):
        def _adapt_prior(self, B, obs, AtA, inv_s2):
            seen.append(type(self))
            return super()._adapt_prior(B, obs, AtA, inv_s2)

    rng = np.random.default_rng(4)
    L, K = 6, 8
    x0, deltas = rng.normal(size=(K, 3)) * 0.05, rng.normal(scale=0.004, size=(L, K, 3))
    W = np.clip(rng.normal(0.3, 0.2, size=(400, L)), 0, 1)
    est = Variant.from_basis(x0, deltas, weights=W, em_iter=2)
    assert len(seen) == 4 * len(STRENGTH_GRID) and set(seen) == {Variant}
    assert est.strength_scores_[est.prior_strength_] == min(est.strength_scores_.values())


def _take(rng, n, L=10, K=12):
    x0, deltas = rng.normal(size=(K, 3)) * 0.05, rng.normal(scale=0.004, size=(L, K, 3))
    W = np.clip(rng.normal(0.3, 0.2, size=(600, L)), 0, 1)
    est = PriorLSQSolver.from_basis(x0, deltas, weights=W)
    truth = np.clip(rng.normal(0.3, 0.25, size=(n, L)), 0, 1)
    X = x0.ravel() + truth @ deltas.reshape(L, -1) + rng.normal(scale=1e-4, size=(n, 3 * K))
    return est, X, truth


def test_a_warm_started_solve_finds_the_same_weights_and_can_skip_the_polish():
    """``W0`` only starts the bounded solve (and its dual: a solve started at its own answer stays there);
    ``polish=False`` stops at the ADMM answer, within its tolerance of the exact one."""
    est, X, _ = _take(np.random.default_rng(5), 300)
    first = est.solve(X)
    again = est.solve(X, W0=first.weights)
    # this take's cold polish leaves 3 weights off the KKT conditions; the warm one settles, 1.1e-3 away
    assert np.abs(again.weights - first.weights).max() < 5e-3
    np.testing.assert_allclose(est.solve(X, W0=again.weights).weights, again.weights, atol=1e-12)
    rough = est.solve(X, polish=False)
    assert 0 < np.abs(rough.weights - first.weights).max() < 1e-2


def _from_both_starts(seed: int, missing: bool = False):
    """A 120-frame take's solve (started from the EM's clipped means), the same coupled solve started from the
    per-frame bounded solve instead, the estimator and the inputs."""
    from mocaptools.solve.rigaware import _inv_spd

    rng = np.random.default_rng(seed)
    est, X, _ = _take(rng, 120)
    if missing:
        X[rng.random(X.shape) < 0.05] = np.nan
    got = est.solve(X)
    B, obs, lo, hi = est._inputs(X)
    inv_s2 = 1.0 / got.noise**2
    prec = _inv_spd(got.prior_cov)
    H = est._gram() * inv_s2 + prec
    per_frame = est._per_frame(H, B, obs, prec, prec @ got.prior_mean, inv_s2, lo, hi)
    old = est._smoothed(H, B, obs, prec @ got.prior_mean, inv_s2, got.smooth, lo, hi, per_frame)
    return got, old, est, X


def test_the_smoothed_solve_settles_on_the_same_answer_from_either_start():
    """Where the pivoting settles (this take), both starts give the exact bounded MAP, to rounding."""
    got, old, _, _ = _from_both_starts(5)
    assert np.abs(got.weights - old).max() < 1e-9


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16), missing=st.booleans())
def test_the_smoothed_solve_needs_no_per_frame_start(seed, missing):
    """Started from the EM's clipped posterior means, the coupled solve finds the same bounded MAP as started from
    the per-frame bounded solve (the problem is strictly convex); without the polish it stays within the ADMM
    tolerance; the same inputs give the same bytes."""
    got, old, est, X = _from_both_starts(seed, missing)
    assert got.smooth.any()
    # the same answer within the solver's accuracy: on these short takes ADMM stops at its 300-iteration cap, and
    # its one pivoting step settles on the exact answer (then both agree to 1e-9) for about 94 % of them, else
    # leaves up to 1.5e-3 (7 of 120 seeds); missing coordinates are re-filled a fixed number of times, from the
    # other start (up to 1e-3 apart on 40 random takes). A start that changed the answer would be 1e-2 or more apart.
    assert np.abs(got.weights - old).max() < 5e-3
    assert np.abs(est.solve(X, polish=False).weights - got.weights).max() < 5e-3
    assert est.solve(X).weights.tobytes() == got.weights.tobytes()


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**16), window=st.integers(30, 120))
def test_the_smoothed_solve_in_windows_equals_the_whole(seed, window):
    """Windows with :func:`smoothing_overlap` frames of context each side give the whole input's MAP: exactly
    without bounds (the decay the overlap is computed for), within the ADMM tolerance with them."""
    from mocaptools.solve import rigaware

    est, X, _ = _take(np.random.default_rng(seed), 400)
    for bounds, atol in ((None, 1e-6), ((0.0, 1.0), 5e-3)):  # no overlap: 4e-4 without bounds
        est.bounds = bounds
        whole = est.solve(X)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(rigaware, "SMOOTH_WINDOW", window)
            parts = est.solve(X)
        H = est._gram() / whole.noise**2 + np.linalg.inv(whole.prior_cov)
        assert 0 < rigaware.smoothing_overlap(H, whole.smooth) < window  # windowed indeed
        np.testing.assert_allclose(parts.weights, whole.weights, rtol=0, atol=atol)


def test_em_on_a_subsample_of_a_long_take(monkeypatch):
    """The EM steps see an even subsample (sums scaled to the take): the same prior, to sampling error."""
    from mocaptools.solve import rigaware

    est, X, truth = _take(np.random.default_rng(6), 3000)
    full = est.solve(X)
    monkeypatch.setattr(rigaware, "EM_FRAMES", 600)
    sub = est.solve(X)
    assert np.abs(sub.prior_mean - full.prior_mean).max() < 0.02
    assert np.abs(np.sqrt(np.diag(sub.prior_cov)) - np.sqrt(np.diag(full.prior_cov))).max() < 0.02
    err = lambda W: np.sqrt(((W - truth) ** 2).mean())  # noqa: E731
    assert err(sub.weights) < 1.05 * err(full.weights)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_the_em_with_missing_coordinates_matches_a_frame_by_frame_em(seed):
    """The EM's E-steps (the likelihood precision of each incomplete frame computed once for all steps) give the
    take's prior and posterior means of the textbook EM, written frame by frame."""
    rng = np.random.default_rng(seed)
    est, X, _ = _take(rng, 60)
    est.em_iter, est.prior_strength_ = 3, 10.0
    X[rng.random(X.shape) < 0.1] = np.nan
    B, obs, lo, hi = est._inputs(X)
    sigma = 1e-4
    inv_s2 = 1.0 / sigma**2
    mu, cov, M, _ = est._adapt_prior(B, obs, est._gram() * inv_s2, inv_s2)
    m, c, posterior = _textbook_em(est, B, obs, lo, hi, inv_s2, 3, np.arange(len(B)))
    np.testing.assert_allclose(mu, m, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cov, c, rtol=1e-6, atol=1e-9 * np.abs(c).max())
    np.testing.assert_allclose(M, posterior(m, c, np.arange(len(B)))[0], rtol=1e-6, atol=1e-8)


def _textbook_em(est, B, obs, lo, hi, inv_s2: float, n_iter: int, rows: np.ndarray):
    """The prior's EM written frame by frame on the frames ``rows`` (sums scaled to the take): ``m, c, posterior``."""
    A, L = est.A_, est.A_.shape[1]
    n = len(B)
    nu, mu0, cov0 = est._strength(), est.prior_mean_, est.prior_cov_
    m, c = mu0.copy(), cov0 + np.diag(np.broadcast_to((hi - lo) ** 2 / 12.0, (L,)))
    scale = n / rows.size

    def posterior(m, c, rows):
        prec = np.linalg.inv(c)
        out, P_sum = [], np.zeros((L, L))
        for r in rows:
            o = obs[r]
            Pn = np.linalg.inv(A[o].T @ A[o] * inv_s2 + prec)
            out.append(Pn @ (A[o].T @ B[r, o] * inv_s2 + prec @ m))
            P_sum += Pn
        return np.array(out), P_sum

    for _ in range(n_iter):
        Mn, P_sum = posterior(m, c, rows)
        m = (nu * mu0 + scale * Mn.sum(0)) / (nu + n)
        d0, dM = m - mu0, Mn - m
        c = (nu * (cov0 + np.outer(d0, d0)) + scale * (dM.T @ dM + P_sum)) / (nu + n)
    return m, c, posterior


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16), missing=st.sampled_from(["none", "some frames", "most frames"]),
       subsample=st.booleans())
def test_the_em_on_complete_and_incomplete_frames_matches_the_textbook_em(seed, missing, subsample):
    """The EM gives the prior and posterior means of the textbook EM written frame by frame, on every frame or
    on the even subsample of a longer take (sums scaled to the take), with complete and incomplete frames mixed."""
    from mocaptools.solve import rigaware

    rng = np.random.default_rng(seed)
    n = 90
    est, X, _ = _take(rng, n)
    est.em_iter, est.prior_strength_ = 4, 30.0
    if missing == "some frames":
        X[rng.choice(n, 7, replace=False), rng.integers(0, X.shape[1])] = np.nan
    elif missing == "most frames":
        X[rng.random(X.shape) < 0.1] = np.nan
    B, obs, lo, hi = est._inputs(X)
    inv_s2 = 1.0 / 1e-4**2
    with pytest.MonkeyPatch.context() as mp:
        if subsample:
            mp.setattr(rigaware, "EM_FRAMES", 40)
        mu, cov, M, _ = est._adapt_prior(B, obs, est._gram() * inv_s2, inv_s2)

    rows = np.unique(np.linspace(0, n - 1, 40).round().astype(int)) if subsample else np.arange(n)
    m, c, posterior = _textbook_em(est, B, obs, lo, hi, inv_s2, 4, rows)
    np.testing.assert_allclose(mu, m, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cov, c, rtol=1e-6, atol=1e-9 * np.abs(c).max())
    np.testing.assert_allclose(M, posterior(m, c, np.arange(n))[0], rtol=1e-6, atol=1e-8)


def test_a_noise_free_take_with_fewer_marker_coordinates_than_shapes_is_solved():
    """σ at its floor and AᵀA/σ² huge and rank-deficient (as in the paper's noise-free 10- and 15-marker cells):
    the EM's covariance stays positive definite and bounded weights are found."""
    rng = np.random.default_rng(4)
    est, X, truth = _take(rng, 400, L=10, K=3)
    X = est.x0_ + truth @ est.A_.T  # noise-free
    est.noise = 1e-7  # the floor, where the paper's noise-free cells put it
    res = est.solve(X)
    assert np.linalg.eigvalsh(res.prior_cov).min() > 0
    assert np.isfinite(res.weights).all() and ((res.weights >= 0) & (res.weights <= 1)).all()


@pytest.mark.shared
def test_a_noise_free_take_on_fifteen_ict_markers_keeps_the_em_covariance_positive_definite(ict_rig):
    """σ at its floor and fewer marker coordinates (45) than shapes (53), as in the paper's noise-free 15-marker
    cells: AᵀA/σ² is of order 1e14, where the complete frames' scatter computed as P·FᵀF·P lost its positive
    definiteness to rounding (the cells failed); as a Gram matrix (R P)ᵀ(R P) it keeps it."""
    from mocaptools import synth
    from mocaptools.layout.empirical import place

    names = list(ict_rig.shape_names)
    rom, perf = synth.rom(names, seconds=100, seed=0).weights, synth.performance(names, seconds=60, seed=1).weights
    layout = place("man15-like", ict_rig)
    est = PriorLSQSolver().fit(layout.tracks(ict_rig, rom).reshape(len(rom), -1), rom)
    res = est.solve(layout.tracks(ict_rig, perf).reshape(len(perf), -1))
    assert res.noise == pytest.approx(1e-7)  # the floor: the rig explains the noise-free markers exactly
    assert np.linalg.eigvalsh(res.prior_cov).min() > 0
    assert np.isfinite(res.weights).all() and ((res.weights >= 0) & (res.weights <= 1)).all()
