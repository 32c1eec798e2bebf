"""The smoothed solve's ADMM (``mocaptools.solve.qp._admm``): its relaxation and its tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.solve import qp


def smooth_problem(seed: int, n: int, L: int):
    """A take-like coupled problem: a few markers' rig (columns of very different strength), bounded weights that
    sit on a bound in a fifth of the samples, a second-difference penalty per shape."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3 * L, L)) * np.logspace(0, -1.5, L)
    t = np.arange(n)[:, None] / n
    W = np.clip(0.5 + 0.6 * np.sin(2 * np.pi * (t * rng.uniform(1, 4, L) + rng.random(L))), 0, 1)
    B = W @ A.T + rng.normal(scale=0.05, size=(n, 3 * L))
    H = A.T @ A + 1e-3 * np.eye(L)
    lam = 10.0 ** rng.uniform(-1, 2, L)
    return H, B @ A, lam


def _admm(H, R, lam, tol, relax, dual_start=False, W0=None):
    lo, hi = qp._bounds(0.0, 1.0, H.shape[0])
    W0 = np.clip(np.linalg.solve(H, R.T).T, 0, 1) if W0 is None else W0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "SMOOTH_RELAX", relax)
        return qp._admm(H, lam, R, lo, hi, W0, tol=tol, max_iter=3000, dual_start=dual_start)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 120), L=st.integers(1, 8), warm=st.booleans())
def test_the_relaxed_admm_reaches_the_answer_of_the_previous_relaxation(seed, n, L, warm):
    """ADMM relaxed by :data:`~mocaptools.solve.qp.SMOOTH_RELAX` (1.8) stops as close to the exact minimiser (the
    tight, polished solve) as the previous relaxation 1.6 at the same tolerance, cold or warm-started with its dual:
    its distance and its objective's excess at most a small multiple of the old one's."""
    H, R, lam = smooth_problem(seed, n, L)
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-11, max_iter=20_000, polish=10)
    W0 = None
    if warm:
        W0 = np.clip(exact + np.random.default_rng(seed).normal(scale=0.01, size=exact.shape), 0, 1)
    new = _admm(H, R, lam, 1e-5, qp.SMOOTH_RELAX, warm, W0)
    old = _admm(H, R, lam, 1e-5, 1.6, warm, W0)
    f = lambda W: qp._objective(H, lam, R, W)  # noqa: E731
    assert ((new >= 0) & (new <= 1)).all()
    assert np.abs(new - exact).max() <= 2.5 * np.abs(old - exact).max() + 1e-4
    assert f(new) - f(exact) <= 2.5 * (f(old) - f(exact)) + 1e-7 * (1.0 + abs(f(exact)))


def test_a_tighter_tolerance_gives_a_closer_answer():
    """The relaxed ADMM converges: each tenth of the tolerance brings the answer closer to the exact one."""
    H, R, lam = smooth_problem(3, 400, 6)
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-12, max_iter=50_000, polish=10)
    errs = [np.abs(_admm(H, R, lam, tol, qp.SMOOTH_RELAX) - exact).max() for tol in (1e-3, 1e-5, 1e-7)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-2 * errs[0]


def _admm_f64(H, R, lam, tol, dual_start=False, W0=None):
    """ADMM in float64 throughout (no float32 phase)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "FLOAT32_TOL", np.inf)
        return _admm(H, R, lam, tol, qp.SMOOTH_RELAX, dual_start, W0)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 150), L=st.integers(1, 8), warm=st.booleans(),
       tol=st.sampled_from([1e-4, 1e-5]))
def test_float32_iterations_with_a_float64_finish_are_as_close_as_float64_throughout(seed, n, L, warm, tol):
    """At a tolerance float32 can meet, its iterations and a float64 finish stop as close to the exact minimiser
    as float64 throughout (distance and objective excess within a small multiple), and return float64."""
    H, R, lam = smooth_problem(seed, n, L)
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-11, max_iter=20_000, polish=10)
    W0 = None
    if warm:
        W0 = np.clip(exact + np.random.default_rng(seed).normal(scale=0.01, size=exact.shape), 0, 1)
    mixed = _admm(H, R, lam, tol, qp.SMOOTH_RELAX, warm, W0)
    f64 = _admm_f64(H, R, lam, tol, warm, W0)
    f = lambda W: qp._objective(H, lam, R, W)  # noqa: E731
    assert mixed.dtype == np.float64 and ((mixed >= 0) & (mixed <= 1)).all()
    assert np.abs(mixed - exact).max() <= 2.5 * np.abs(f64 - exact).max() + 10 * tol
    assert f(mixed) - f(exact) <= 2.5 * (f(f64) - f(exact)) + 1e-7 * (1.0 + abs(f(exact)))


def test_a_tolerance_below_float32s_reach_runs_in_float64_only():
    """Below :data:`~mocaptools.solve.qp.FLOAT32_TOL` the iterations are float64's, bytes for bytes."""
    H, R, lam = smooth_problem(5, 200, 5)
    tight = qp.FLOAT32_TOL / 10
    np.testing.assert_array_equal(_admm(H, R, lam, tight, qp.SMOOTH_RELAX), _admm_f64(H, R, lam, tight))
    assert not np.array_equal(_admm(H, R, lam, qp.FLOAT32_TOL, qp.SMOOTH_RELAX), _admm_f64(H, R, lam, qp.FLOAT32_TOL))
