"""The smoothed solve's compiled loops (``mocaptools.solve.banded``) against dense algebra and numpy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.errors import SolveError
from mocaptools.solve.banded import PentaFactor, relax_project
from mocaptools.solve.qp import second_difference_gram


def dense(n: int, shift: float) -> np.ndarray:
    D = np.diff(np.eye(n), 2, axis=0)  # the (n − 2, n) second difference
    return D.T @ D + shift * np.eye(n)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_every_column_is_solved_as_its_own_dense_system(n, L, seed):
    rng = np.random.default_rng(seed)
    shift = 10.0 ** rng.uniform(-4, 2, size=L)
    b = rng.normal(size=(n, L))
    fac = PentaFactor(second_difference_gram(n), shift)
    x = fac.solve(b.copy())
    for l in range(L):
        A = dense(n, shift[l])
        want = np.linalg.solve(A, b[:, l])
        np.testing.assert_allclose(x[:, l], want, rtol=0, atol=1e-9 * np.linalg.cond(A) * np.abs(want).max())


def test_float32_solves_agree_with_float64_to_single_precision():
    rng = np.random.default_rng(1)
    fac = PentaFactor(second_difference_gram(500), np.array([0.05, 1.0, 30.0]))
    b = rng.normal(size=(500, 3))
    x64 = fac.solve(b.copy())
    x32 = fac.solve(b.astype(np.float32))
    assert x32.dtype == np.float32
    np.testing.assert_allclose(x32, x64, rtol=0, atol=1e-4 * np.abs(x64).max())


def test_a_singular_system_is_one_solve_error():
    with pytest.raises(SolveError, match="not positive definite"):
        PentaFactor(second_difference_gram(10), np.array([1.0, 0.0]))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 30), st.integers(1, 7), st.floats(0.05, 1.0), st.integers(0, 2**32 - 1))
def test_the_band_of_the_free_variables_is_the_dense_matrix_restricted_to_them(n, L, p_free, seed):
    from mocaptools.solve.banded import band_of_free

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(L, L))
    H, lam = A @ A.T + 0.1 * np.eye(L), rng.uniform(0.1, 5.0, L)
    free = rng.random((n, L)) < p_free
    free[rng.integers(n), rng.integers(L)] = True
    D = np.diff(np.eye(n), 2, axis=0)
    idx = np.flatnonzero(free.ravel())  # frame-major, as the band orders them
    want = (np.kron(np.eye(n), H) + np.kron(D.T @ D, np.diag(lam)))[np.ix_(idx, idx)]
    ab = band_of_free(H, lam, free, second_difference_gram(n))
    u = ab.shape[0] - 1
    assert ab.shape[1] == idx.size and ab.flags.f_contiguous  # LAPACK factorises it in place
    assert not np.triu(want, u + 1).any()  # nothing outside the band
    got = np.zeros_like(want)
    for j in range(idx.size):
        for i in range(max(0, j - u), j + 1):
            got[i, j] = got[j, i] = ab[u + i - j, j]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_prepare_compiles_every_kernel_for_both_precisions():
    from mocaptools.solve import banded

    banded.prepare()
    subst, fill = banded._COMPILED[banded._substitute], banded._COMPILED[banded._fill_band]
    kinds = {str(sig[-1].dtype) for sig in subst.signatures}
    step = {str(sig[0].dtype) for sig in banded._COMPILED[banded._relax_project].signatures}
    assert {"float32", "float64"} <= kinds and {"float32", "float64"} <= step and fill.signatures
    assert banded._COMPILED[banded._factor].signatures


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 9), st.sampled_from([np.float32, np.float64]), st.booleans(),
       st.integers(0, 2**32 - 1))
def test_an_admm_step_in_one_pass_is_the_step_written_in_numpy(n, L, dtype, residual, seed):
    """The image, its projection on the box, the dual, the next W-step's input, the residual and the six norms."""
    rng = np.random.default_rng(seed)
    Wa, Z, U = (rng.normal(size=(n, L)).astype(dtype) for _ in range(3))
    lo = rng.uniform(-1, 0, size=L).astype(dtype)
    hi = (lo + rng.uniform(0.1, 2, size=L)).astype(dtype)
    alpha = 1.6
    F, Zn, D, G = (np.full((n, L), np.nan, dtype=dtype) for _ in range(4))
    U_in, sums = U.copy(), np.empty(6)
    relax_project(Wa, Z, U, F, Zn, D, G, lo, hi, alpha, residual, sums)
    w, z, u = (a.astype(np.float64) for a in (Wa, Z, U_in))
    f = u + w + (1 - alpha) * z
    zn = np.clip(f, lo, hi)
    g = w - alpha * z
    tol = dict(rtol=1e-5 if dtype == np.float32 else 1e-12, atol=1e-5 if dtype == np.float32 else 1e-12)
    for got, want in ((F, f), (Zn, zn), (U, f - zn), (D, 2 * zn - f)):
        np.testing.assert_allclose(got, want, **tol)
    assert np.isnan(G).all() != residual
    if residual:
        np.testing.assert_allclose(G, g, **tol)
    sq = lambda a: float((a * a).sum())  # noqa: E731
    want = [sq(w - alpha * zn), sq(zn - z), sq(w), sq(zn), sq(f - zn), sq(g) if residual else 0.0]
    np.testing.assert_allclose(sums, want, rtol=1e-4 if dtype == np.float32 else 1e-10, atol=1e-6)


def test_a_prior_session_model_says_it_smooths_and_a_plain_fit_does_not(sample_rig):
    from mocaptools.session import SessionModel
    from mocaptools.solve import train_model
    from solve_helpers import per_shape_layout, rom

    layout = per_shape_layout(sample_rig)
    curves = rom(sample_rig, 20.0)
    smooths = {s: SessionModel.from_model(train_model(sample_rig, layout, curves, solver=s), sample_rig).meta["smooths"]
               for s in ("prior", "lsq")}
    assert smooths == {"prior": True, "lsq": False}
