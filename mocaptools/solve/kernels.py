"""Kernels shared by the Gaussian-process solvers (SOGP and the exact GP): distances, kernels, heuristics.

Public helpers rather than private names of one solver, so that each GP
solver imports the same kernel code from here.
"""

from __future__ import annotations

from functools import cache

import numpy as np

KERNELS = ("rbf", "matern52")
#: Default noise variance, relative to the GP target variance.
NOISE_FRACTION = 1e-2
MEDIAN_SUBSAMPLE = 1000


def squared_distances(A: np.ndarray, B: np.ndarray, *, b_sq: np.ndarray | None = None) -> np.ndarray:
    """Pairwise squared Euclidean distances (n_a, n_b), clamped at 0 (``b_sq``: precomputed ``|b|²``)."""
    d2 = A @ B.T
    d2 *= -2.0
    d2 += np.einsum("ij,ij->i", A, A)[:, None]
    d2 += np.einsum("ij,ij->i", B, B)[None, :] if b_sq is None else b_sq[None, :]
    np.maximum(d2, 0.0, out=d2)
    return d2


def kernel_from_sq(d2: np.ndarray, kind: str, length_scale: float, signal_variance: float) -> np.ndarray:
    """Stationary kernel values from squared distances (``d2`` is overwritten when it is 2-D)."""
    if kind == "rbf":
        out = d2 if d2.ndim == 2 else d2.copy()
        out *= -0.5 / length_scale**2
        np.exp(out, out=out)
        out *= signal_variance
        return out
    r = np.sqrt(5.0 * d2) / length_scale
    return signal_variance * (1.0 + r + r * r / 3.0) * np.exp(-r)


def kernel_matrix(A: np.ndarray, B: np.ndarray, *, kind: str, length_scale: float, signal_variance: float) -> np.ndarray:
    """``k0(a_i, b_j)`` for all pairs: RBF ``σ² exp(−d²/2ℓ²)`` or Matérn 5/2."""
    return kernel_from_sq(squared_distances(A, B), kind, length_scale, signal_variance)


def median_length_scale(X: np.ndarray, *, n_subsample: int = MEDIAN_SUBSAMPLE, seed: int = 0) -> float:
    """Median pairwise distance of a seeded subsample of rows of ``X`` (1.0 if all rows coincide)."""
    rng = np.random.default_rng(seed)
    if X.shape[0] > n_subsample:
        X = X[np.sort(rng.choice(X.shape[0], n_subsample, replace=False))]
    d2 = squared_distances(X, X)
    iu = np.triu_indices(X.shape[0], 1)
    med = float(np.sqrt(np.median(d2[iu]))) if iu[0].size else 0.0
    return med if med > 0 else 1.0


def lbfgs_capped(obj_func, initial_theta, bounds, maxiter: int = 50):
    """Marginal-likelihood optimiser for scikit-learn's GP: L-BFGS-B capped at ``maxiter`` iterations."""
    from scipy.optimize import minimize

    res = minimize(obj_func, initial_theta, method="L-BFGS-B", jac=True, bounds=bounds, options={"maxiter": maxiter})
    return res.x, res.fun


@cache
def summed_gradient_gpr() -> type:
    """scikit-learn's ``GaussianProcessRegressor`` with a cheaper multi-target likelihood gradient.

    scikit-learn's gradient builds ``α_l α_lᵀ − K⁻¹`` for each of the ``t``
    targets, an (n, n, t) array contracted with ``∂K/∂θ`` by ``einsum``:
    O(n²·t·p) work outside BLAS, most of the exact GP's training time. Its
    sum over targets is ``0.5 Σ_ij (ααᵀ − t·K⁻¹)_ij (∂K/∂θ_k)_ji`` with
    ``ααᵀ`` one (n, n) matrix product: O(n²·(t + p)). The value, the kernels
    and everything else are scikit-learn's. The class is built on first use
    because importing scikit-learn costs about a second.
    """
    from scipy.linalg import cho_solve, cholesky
    from sklearn.gaussian_process import GaussianProcessRegressor

    class SummedGradientGPR(GaussianProcessRegressor):
        """``GaussianProcessRegressor`` whose ``log_marginal_likelihood`` gradient sums the targets first."""

        def log_marginal_likelihood(self, theta=None, eval_gradient=False, clone_kernel=True):
            """scikit-learn's log marginal likelihood (and gradient), the gradient as one trace over targets."""
            if theta is None or not eval_gradient:
                return super().log_marginal_likelihood(theta, eval_gradient, clone_kernel)
            if clone_kernel:
                kernel = self.kernel_.clone_with_theta(theta)
            else:
                kernel = self.kernel_
                kernel.theta = theta
            K, K_gradient = kernel(self.X_train_, eval_gradient=True)
            K[np.diag_indices_from(K)] += self.alpha
            try:
                L = cholesky(K, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                return -np.inf, np.zeros_like(theta)
            y_train = self.y_train_
            if y_train.ndim == 1:
                y_train = y_train[:, np.newaxis]
            alpha = cho_solve((L, True), y_train, check_finite=False)
            log_likelihood_dims = -0.5 * np.einsum("ik,ik->k", y_train, alpha)
            log_likelihood_dims -= np.log(np.diag(L)).sum()
            log_likelihood_dims -= K.shape[0] / 2 * np.log(2 * np.pi)
            log_likelihood = log_likelihood_dims.sum(axis=-1)
            K_inv = cho_solve((L, True), np.eye(K.shape[0]), check_finite=False)
            inner = alpha @ alpha.T
            inner -= y_train.shape[1] * K_inv
            gradient = 0.5 * np.tensordot(inner.T, K_gradient, axes=([0, 1], [0, 1]))
            return log_likelihood, gradient

    return SummedGradientGPR
