"""Numerics shared by layouts, solvers and capture."""

from __future__ import annotations

import numpy as np

_BLAS = None


def blas_threads(n: int):
    """A context manager that runs BLAS (numpy's and scipy's) on ``n`` threads.

    ``threadpoolctl.threadpool_limits`` looks for the loaded libraries every
    time (1 to 6 ms: it walks every shared object of the process), and the
    solvers enter such a limit per call, thousands of times in a study; the
    libraries found at the first call are kept here (numpy and scipy load
    theirs on import), and entering a limit then costs 20 µs.
    """
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController().select(user_api="blas")
    return _BLAS.limit(limits=n)


def thin_svd(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``U, s, Vt`` of ``X`` (``full_matrices=False``) that do not fail on rank-deficient data.

    LAPACK's divide-and-conquer driver (numpy's) can fail to converge on
    rank-deficient inputs, such as noise-free markers of a linear rig (53
    markers on 53 shapes); the QR-iteration driver ``gesvd`` is slower but
    does not, so it is the fallback.
    """
    try:
        return np.linalg.svd(X, full_matrices=False)
    except np.linalg.LinAlgError:
        from scipy import linalg

        return linalg.svd(X, full_matrices=False, lapack_driver="gesvd")


def finite_points(X: np.ndarray) -> np.ndarray:
    """Which points of ``X`` (..., 3) have three finite coordinates: ``np.isfinite(X).all(-1)``, five times faster.

    numpy's reduction over an axis of length 3 costs far more than the test
    itself; three strided ``&`` of the finite mask do not.
    """
    f = np.isfinite(X)
    return f[..., 0] & f[..., 1] & f[..., 2]


def point_norms(D: np.ndarray) -> np.ndarray:
    """Lengths of the vectors ``D`` (..., 3): ``np.linalg.norm(D, axis=-1)`` without its slow reduction over 3."""
    x, y, z = D[..., 0], D[..., 1], D[..., 2]
    return np.sqrt(x * x + y * y + z * z)


def point_sq_norms(D: np.ndarray) -> np.ndarray:
    """Squared lengths of the vectors ``D`` (..., 3): ``(D ** 2).sum(-1)``, faster."""
    x, y, z = D[..., 0], D[..., 1], D[..., 2]
    return x * x + y * y + z * z
