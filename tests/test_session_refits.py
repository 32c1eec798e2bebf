"""The pose refits (mocaptools.session.steps): the second fit (``_pose_refit_again``), where frames whose fit cannot
have changed take the last fit after the move instead of a new one, and which frames each refit solves again."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocaptools.session import steps


def _model(rng: np.random.Generator, K: int, L: int) -> SimpleNamespace:
    """The parts of a SessionModel that the pose fit reads: a face of K markers, L shapes of ~mm motion."""
    return SimpleNamespace(skin=np.ones(K, dtype=bool), deltas=rng.normal(scale=2e-3, size=(L, K, 3)),
                           neutral=rng.normal(scale=0.04, size=(K, 3)), rigidity=rng.uniform(0.2, 2.0, K))


def _rigid(rng: np.random.Generator, n: int, deg: float, mm: float) -> tuple[np.ndarray, np.ndarray]:
    return Rotation.from_rotvec(rng.normal(scale=np.radians(deg), size=(n, 3))).as_matrix(), rng.normal(scale=mm * 1e-3, size=(n, 3))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), n=st.integers(1, 30), K=st.integers(4, 40), stray=st.booleans(),
       move_mm=st.sampled_from([1e-3, 0.05, 0.5]))
def test_a_frame_moved_rigidly_within_the_floor_gets_the_fit_it_would_get_again(seed, n, K, stray, move_mm):
    rng = np.random.default_rng(seed)
    model = _model(rng, K, 6)
    W = rng.random((n, 6))
    fit = np.einsum("nl,lkc->nkc", W, model.deltas) + model.neutral
    E0, d0 = _rigid(rng, n, 0.01, 0.05)
    inputs0 = np.matmul(fit - d0[:, None], E0) + rng.normal(scale=3e-5, size=fit.shape)  # a pose off by ~0.05 mm
    if stray:  # a marker 2 mm off in the first frame: its Huber weight is < 1, so that frame is fitted again
        inputs0[0, 0] += 2e-3
    Ek, dk, rmax = steps._pose_from_fit(inputs0, W, model)
    Ea, da = _rigid(rng, n, move_mm / 40.0, move_mm)  # the (smoothed) correction the refit applied
    inputs1 = np.matmul(inputs0 - da[:, None], Ea)
    move = np.abs(inputs1 - inputs0).max((1, 2))
    solved = np.zeros(n, dtype=bool)
    E, d, bound = steps._pose_refit_again(inputs1, W, model, np.arange(n), (Ek, dk, rmax, Ea, da, move, solved))
    Ef, df, rf = steps._pose_from_fit(inputs1, W, model)
    np.testing.assert_allclose(E, Ef, atol=1e-9)
    np.testing.assert_allclose(d, df, atol=1e-11)
    reused = np.isfinite(rmax) & (rmax + np.sqrt(3.0) * move <= steps.ROBUST_K * steps.ROBUST_FLOOR_M * (1 - 1e-9))
    assert not (stray and reused[0])
    assert (bound[reused] >= rf[reused]).all()  # the bound carried on holds the residuals it stands for
    np.testing.assert_allclose(bound[~reused], rf[~reused], rtol=1e-12)  # the others were fitted again, as before


def test_frames_solved_again_are_fitted_again():
    """A frame whose solved face changed (solved again after the refit) gets a new fit, not the last one moved."""
    rng = np.random.default_rng(3)
    model = _model(rng, 12, 4)
    W = rng.random((5, 4))
    inputs = np.einsum("nl,lkc->nkc", W, model.deltas) + model.neutral
    Ek, dk, rmax = steps._pose_from_fit(inputs, W, model)
    W2 = W.copy()
    W2[2] = rng.random(4)  # frame 2 solved again: another face
    eye = np.broadcast_to(np.eye(3), (5, 3, 3)).copy()
    solved = np.zeros(5, dtype=bool)
    solved[2] = True
    E, d, _ = steps._pose_refit_again(inputs, W2, model, np.arange(5), (Ek, dk, rmax, eye, np.zeros((5, 3)), np.zeros(5), solved))
    Ef, df, _ = steps._pose_from_fit(inputs, W2, model)
    np.testing.assert_allclose(E[2], Ef[2], atol=1e-12)  # fitted as one of fewer frames: the same to rounding
    np.testing.assert_allclose(d[2], df[2], atol=1e-15)
    assert not np.allclose(E[2], Ek[2]) or not np.allclose(d[2], dk[2])


def _refit_calls(final: bool, n: int = 40) -> tuple[list[tuple[int, float | None]], int]:
    """The solves ``_pose_refits`` asks of a ``fast`` that returns its start, on a take whose poses are ~0.5 mm off."""
    rng = np.random.default_rng(5)
    model = _model(rng, 12, 4)
    calls: list[tuple[int, float | None]] = []

    def fast(P, W0=None, polish=False, tol=None):
        calls.append((len(P), tol))
        return np.array(W0, dtype=np.float64), None

    fast.final = final
    model.fast = fast
    model.meta = {"rig_aware": False}  # no Huber steps: one solve per refit's moved frames
    W = rng.random((n, 4))
    fit = np.einsum("nl,lkc->nkc", W, model.deltas) + model.neutral
    E0, d0 = _rigid(rng, n, 0.3, 0.5)
    inputs = np.matmul(fit - d0[:, None], E0)
    inputs[::3] = fit[::3]  # every third frame is where its face is: not moved by the refit
    R, t = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))
    ok = np.ones(n, dtype=bool)
    seen = np.ones(inputs.shape[:2], dtype=bool)
    steps._pose_refits(model, ok, ok, W, inputs.copy(), inputs, inputs, R, t, seen, quick=True)
    return calls, n


def test_a_solver_that_couples_frames_ends_with_a_solve_of_every_frame():
    """The refits solve only the moved frames, which a smoothing or per-take solver sees as one sequence; the
    chunk's last solve (``fast.final``) is of every frame, to :data:`~mocaptools.session.steps.FINAL_TOL`."""
    calls, n = _refit_calls(final=True)
    assert calls[-1] == (n, steps.FINAL_TOL)
    assert calls[0][0] == n - len(range(0, n, 3)) and all(m < n for m, _ in calls[:-1])


def test_a_per_frame_solver_solves_only_the_moved_frames_again():
    calls, n = _refit_calls(final=False)
    assert calls and all(m < n and tol is None for m, tol in calls) and len(calls) <= steps.POSE_REFITS
    assert calls[0][0] == n - len(range(0, n, 3))  # the frames the first refit moved
