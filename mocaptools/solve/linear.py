"""Ridge regression with the penalty chosen by generalised cross-validation.

Shared by the ridge baseline and the linear mean of the Gaussian-process
solvers. One SVD of the centred inputs gives the leave-one-out-like GCV
score of every penalty on a grid at the cost of a few matrix products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..linalg import blas_threads, thin_svd
from ..params import NON_NEGATIVE, validate_params

#: Penalty grid, relative to the mean squared singular value of the centred inputs.
RELATIVE_ALPHAS = np.logspace(-10, 1, 23)


@dataclass
class LinearMap:
    """``Y ≈ (X − x_mean) @ coef + y_mean``."""

    x_mean: np.ndarray
    y_mean: np.ndarray
    coef: np.ndarray
    alpha: float

    def predict(self, X: np.ndarray) -> np.ndarray:
        return (X - self.x_mean) @ self.coef + self.y_mean


@validate_params({"X": ["array-like"], "Y": ["array-like"], "alpha": [NON_NEGATIVE, None]}, prefer_skip_nested_validation=True)
def fit_ridge(X: np.ndarray, Y: np.ndarray, alpha: float | None = None) -> LinearMap:
    """Ridge regression of ``Y`` (N, D) on ``X`` (N, d) with an intercept.

    ``alpha=None`` picks the penalty minimising the GCV score
    ``N ‖(I − H) Y‖² / (N − tr H)²`` over :data:`RELATIVE_ALPHAS` times the
    mean squared singular value; a number is used as the absolute penalty.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    x_mean = X.mean(0)
    y_mean = Y.mean(0)
    Xc = X - x_mean
    Yc = Y - y_mean
    with blas_threads(1):  # a tall-thin SVD: threads only contend
        U, s, Vt = thin_svd(Xc)
    UtY = U.T @ Yc
    s2 = s * s
    if alpha is None:
        n = X.shape[0]
        base = float(s2.mean()) if s2.size and s2.mean() > 0 else 1.0
        total = float((Yc * Yc).sum())
        explained = float((UtY * UtY).sum())
        best, best_score = 0.0, np.inf
        for rel in RELATIVE_ALPHAS:
            a = rel * base
            f = s2 / (s2 + a)
            resid = total - explained + float((((1 - f)[:, None] * UtY) ** 2).sum())
            dof = n - f.sum()
            score = n * max(resid, 0.0) / dof**2 if dof > 0 else np.inf
            if score < best_score:
                best, best_score = a, score
        alpha = best
    alpha = float(alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(s2 + alpha > 0, s / (s2 + alpha), 0.0)
    coef = Vt.T @ (d[:, None] * UtY)
    return LinearMap(x_mean, y_mean, coef, alpha)
