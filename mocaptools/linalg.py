"""Numerics shared by layouts, solvers and capture."""

from __future__ import annotations

import numpy as np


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
