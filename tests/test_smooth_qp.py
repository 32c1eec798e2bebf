"""The smoothed solve's ADMM (``mocaptools.solve.qp._admm``): its relaxation, tolerance and Anderson acceleration."""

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


def _admm(H, R, lam, tol, relax, dual_start=False, W0=None, memory=None):
    """The smoothed solve's ADMM relaxed by ``relax``, with Anderson's memory ``memory`` (default: the module's)."""
    lo, hi = qp._bounds(0.0, 1.0, H.shape[0])
    W0 = np.clip(np.linalg.solve(H, R.T).T, 0, 1) if W0 is None else W0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "SMOOTH_RELAX", relax)
        if memory is not None:
            mp.setattr(qp, "AA_MEMORY", memory)
        return qp._admm(H, lam, R, lo, hi, W0, tol=tol, max_iter=3000, dual_start=dual_start)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 120), L=st.integers(1, 8), warm=st.booleans())
def test_the_relaxed_admm_reaches_the_answer_of_the_previous_relaxation(seed, n, L, warm):
    """ADMM relaxed by :data:`~mocaptools.solve.qp.SMOOTH_RELAX` (1.8) stops as close to the exact minimiser (the
    tight, polished solve) as the previous relaxation 1.6 at the same tolerance, cold or warm-started with its dual:
    its distance and its objective's excess at most a small multiple of the old one's. Without Anderson
    acceleration, with which the relaxation was chosen (with it, 1.0 to 1.9 need the same iterations within 5 % on a
    face take's windows)."""
    H, R, lam = smooth_problem(seed, n, L)
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-11, max_iter=20_000, polish=10)
    W0 = None
    if warm:
        W0 = np.clip(exact + np.random.default_rng(seed).normal(scale=0.01, size=exact.shape), 0, 1)
    new = _admm(H, R, lam, 1e-5, qp.SMOOTH_RELAX, warm, W0, memory=0)
    old = _admm(H, R, lam, 1e-5, 1.6, warm, W0, memory=0)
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


def _admm_counted(H, R, lam, tol, memory, dual_start=False, W0=None):
    """The smoothed solve's ADMM with Anderson's memory ``memory`` (0: the plain iteration): answer, iterations."""
    its = []
    iterations = qp._admm_iterations

    def counted(*args, **kwargs):
        out = iterations(*args, **kwargs)
        its.append(out[3])
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qp, "_admm_iterations", counted)
        W = _admm(H, R, lam, tol, qp.SMOOTH_RELAX, dual_start, W0, memory)
    return W, sum(its)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 150), L=st.integers(1, 8), scale=st.sampled_from([0.01, 0.1]),
       tol=st.sampled_from([1e-4, 1e-5, 1e-7]))
def test_anderson_acceleration_stops_about_as_close_to_the_minimiser_as_the_plain_iteration(seed, n, L, scale, tol):
    """A warm-started solve (its dual too), accelerated by Anderson (:data:`~mocaptools.solve.qp.AA_MEMORY`), stops
    under the same stopping test about as close to the exact minimiser (the tight, polished solve) as the plain
    iteration, in float32 then float64 or in float64 only: its objective's excess at most a small multiple of the
    plain one's (or a tenth of the tolerance's scale: both stop where their residuals meet it, not at a set
    distance), its distance at most ten times (the same stopping test leaves either one up to about six times
    closer than the other: 600 random draws); the answer stays in the box."""
    H, R, lam = smooth_problem(seed, n, L)
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-11, max_iter=20_000, polish=10)
    W0 = np.clip(exact + np.random.default_rng(seed).normal(scale=scale, size=exact.shape), 0, 1)
    fast = _admm_counted(H, R, lam, tol, qp.AA_MEMORY, True, W0)[0]
    plain = _admm_counted(H, R, lam, tol, 0, True, W0)[0]
    f = lambda W: qp._objective(H, lam, R, W)  # noqa: E731
    assert fast.dtype == np.float64 and ((fast >= 0) & (fast <= 1)).all()
    assert np.abs(fast - exact).max() <= 10 * np.abs(plain - exact).max() + 10 * tol
    assert f(fast) - f(exact) <= 2.5 * (f(plain) - f(exact)) + 0.1 * tol * (1.0 + abs(f(exact)))


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("tol", [1e-4, 1e-5])
def test_anderson_acceleration_needs_no_more_iterations_on_a_take_like_problem(seed, tol):
    """On a take-like problem a warm-started solve meets the tolerance in no more iterations than the plain
    iteration (1 to 8× fewer on these); a cold one is the plain iteration, bytes for bytes."""
    H, R, lam = smooth_problem(seed, 400, 8)
    W0 = np.clip(_admm_counted(H, R, lam, 1e-3, 0)[0], 0, 1)
    fast = _admm_counted(H, R, lam, tol, qp.AA_MEMORY, True, W0)[1]
    plain = _admm_counted(H, R, lam, tol, 0, True, W0)[1]
    assert fast <= plain
    np.testing.assert_array_equal(_admm_counted(H, R, lam, tol, qp.AA_MEMORY)[0], _admm_counted(H, R, lam, tol, 0)[0])


@pytest.mark.parametrize("seed", range(4))
def test_the_starting_rho_needs_fewer_iterations_than_the_unit_one_with_few_markers(seed, monkeypatch):
    """With a few markers' rig (a weakly observed direction: h_min ≪ 1) ADMM from :func:`~mocaptools.solve.qp.
    initial_rho` meets the tolerance in at most half the iterations it needs from ρ = 1 (2 to 9× fewer on these),
    and reaches the same minimiser."""
    H, R, lam = smooth_problem(seed, 400, 8)
    sc = 1.0 / np.sqrt(lam)
    h = np.linalg.eigvalsh(H * sc[:, None] * sc[None, :])
    assert qp.initial_rho(h) < 0.5
    ruled, n_ruled = _admm_counted(H, R, lam, 1e-4, 0)
    monkeypatch.setattr(qp, "initial_rho", lambda h: 1.0)
    unit, n_unit = _admm_counted(H, R, lam, 1e-4, 0)
    assert n_ruled <= n_unit / 2
    exact = qp.smooth_box_qp(H, R, lam, tol=1e-11, max_iter=20_000, polish=10)
    assert np.abs(ruled - exact).max() <= 10 * np.abs(unit - exact).max() + 1e-3


@given(h=st.lists(st.floats(0.0, 1e6), min_size=1, max_size=60))
def test_the_starting_rho_stays_in_its_range(h):
    rho = qp.initial_rho(np.sort(np.asarray(h)))
    assert qp.RHO_RANGE[0] <= rho <= qp.RHO_RANGE[1]
