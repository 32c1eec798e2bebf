"""Learned solvers: a map from normalised marker inputs to weights, trained on the ROM.

- :class:`ExactGPSolver`: scikit-learn's exact GP on a seeded subsample
  (hyperparameters by marginal likelihood), plus the same linear part as SOGP
  (:class:`~mocaptools.solve.sogp.SOGPRegressor`, the paper's solver).
- :class:`RidgeSolver`: a linear map learned on the ROM (penalty by GCV).
"""

from __future__ import annotations

import numpy as np

from ..linalg import blas_threads
from ..sklearn_api import BaseEstimator, RegressorMixin
from ..sklearn_api import check_is_fitted

from ..params import COUNT, NON_NEGATIVE, POSITIVE, RANDOM_STATE, Integral, Interval, StrOptions
from .estimator import StateMixin, check_features, check_training, multi_output_tags
from .kernels import KERNELS, NOISE_FRACTION, kernel_matrix, lbfgs_capped, median_length_scale, summed_gradient_gpr
from .linear import fit_ridge
from .params import validate


class RidgeSolver(StateMixin, RegressorMixin, BaseEstimator):
    """Ridge regression from (normalised) marker inputs to weights, learned on a ROM.

    Parameters
    ----------
    alpha : float or None, default=None
        Penalty; None = chosen by generalised cross-validation.
    """

    input_space = "normalised"
    _json_state = ("n_features_in_", "n_outputs_", "y_1d_")
    _array_state = ()
    _has_linear = True
    _parameter_constraints: dict = {"alpha": [NON_NEGATIVE, None]}

    def __init__(self, *, alpha: float | None = None) -> None:
        self.alpha = alpha

    def __sklearn_tags__(self):
        return multi_output_tags(self, super().__sklearn_tags__())

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "RidgeSolver":
        validate(self)
        X, Y = check_training(self, X, Y)
        self.linear_ = fit_ridge(X, Y, self.alpha)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        check_is_fitted(self)
        X = check_features(self, X)
        out = self.linear_.predict(X)
        return out[:, 0] if self.y_1d_ else out


class ExactGPSolver(StateMixin, RegressorMixin, BaseEstimator):
    """Exact GP regression (scikit-learn) on a seeded subsample of the ROM.

    Same model as :class:`~mocaptools.solve.sogp.SOGPRegressor` (linear part,
    common target scale, one kernel) with the basis replaced by a random
    subsample and the hyperparameters fitted by marginal likelihood.

    Parameters
    ----------
    n_subsample : int, default=500
        Training frames kept (the cost grows as its cube).
    n_hyper : int or None, default=200
        Frames of that subsample (its first, seeded) on which the marginal
        likelihood is maximised: each step costs a Cholesky factorisation
        (n³) and the gradient's n²·(outputs + hyperparameters), so 200 frames
        fit several times faster than 500 and land on nearly the same
        hyperparameters. None = the whole subsample.
    kernel : {"rbf", "matern52"}, default="rbf"
    length_scale : float or None, default=None
        Start (or, with ``optimize=False``, value) of the length scale; None = median heuristic.
    noise : float or None, default=None
        Start (or fixed value) of the noise variance; None = 1e-2 of the target variance.
    optimize : bool, default=True
        Fit length scale, signal variance and noise by marginal likelihood
        (L-BFGS-B, at most 50 iterations).
    linear : bool, default=True
    random_state : int, default=0
        Seed of the subsample.
    """

    input_space = "normalised"
    _json_state = ("n_features_in_", "n_outputs_", "y_1d_", "length_scale_", "signal_variance_", "noise_", "y_scale_")
    _array_state = ("X_train_", "dual_coef_", "chol_", "y_mean_")
    _has_linear = True
    _parameter_constraints: dict = {
        "n_subsample": [COUNT],
        "n_hyper": [Interval(Integral, 2, None, closed="left"), None],
        "kernel": [StrOptions(set(KERNELS))],
        "length_scale": [POSITIVE, None],
        "noise": [POSITIVE, None],
        "optimize": ["boolean"],
        "linear": ["boolean"],
        "random_state": [RANDOM_STATE],
    }

    def __init__(
        self, *, n_subsample: int = 500, n_hyper: int | None = 200, kernel: str = "rbf",
        length_scale: float | None = None, noise: float | None = None, optimize: bool = True, linear: bool = True,
        random_state: int = 0,
    ) -> None:
        self.n_subsample = n_subsample
        self.n_hyper = n_hyper
        self.kernel = kernel
        self.length_scale = length_scale
        self.noise = noise
        self.optimize = optimize
        self.linear = linear
        self.random_state = random_state

    def __sklearn_tags__(self):
        return multi_output_tags(self, super().__sklearn_tags__())

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "ExactGPSolver":
        from scipy import linalg
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

        validate(self)
        X, Y = check_training(self, X, Y)
        self.linear_ = fit_ridge(X, Y) if self.linear else None
        self.y_mean_ = Y.mean(0)
        R = Y - (self.linear_.predict(X) if self.linear_ is not None else self.y_mean_)
        rms = float(np.sqrt((R * R).mean()))
        self.y_scale_ = rms if rms > 0 else 1.0
        T = R / self.y_scale_
        rng = np.random.default_rng(self.random_state)
        order = rng.choice(X.shape[0], min(self.n_subsample, X.shape[0]), replace=False)
        idx = np.sort(order)
        Xs, Ts = X[idx], T[idx]
        hyper = np.sort(order[: self.n_hyper]) if self.optimize and self.n_hyper is not None else idx
        ls0 = float(self.length_scale) if self.length_scale is not None else median_length_scale(Xs, seed=self.random_state)
        s0 = float(self.noise) if self.noise is not None else NOISE_FRACTION
        fixed = not self.optimize
        ls_b = "fixed" if fixed else (ls0 * 1e-2, ls0 * 1e2)
        shape = RBF(ls0, ls_b) if self.kernel == "rbf" else Matern(ls0, ls_b, nu=2.5)
        kern = ConstantKernel(1.0, "fixed" if fixed else (1e-3, 1e3)) * shape + WhiteKernel(s0, "fixed" if fixed else (1e-8, 1e1))
        gp = summed_gradient_gpr()(kern, optimizer=lbfgs_capped if self.optimize else None, random_state=self.random_state)
        with blas_threads(1):  # n_hyper² and n_subsample² matrices: threads only contend
            gp.fit(X[hyper], T[hyper])
            p = gp.kernel_.get_params()
            self.length_scale_ = float(p["k1__k2__length_scale"])
            self.signal_variance_ = float(p["k1__k1__constant_value"])
            self.noise_ = float(p["k2__noise_level"])
            K = kernel_matrix(Xs, Xs, kind=self.kernel, length_scale=self.length_scale_, signal_variance=self.signal_variance_)
            K[np.diag_indices_from(K)] += self.noise_
            self.chol_ = linalg.cholesky(K, lower=True)
            self.dual_coef_ = linalg.cho_solve((self.chol_, True), Ts)
        self.X_train_ = Xs
        return self

    def predict(self, X: np.ndarray, return_std: bool = False):
        """Posterior mean (and latent standard deviation), one kernel block per 2,048 frames."""
        from scipy import linalg

        check_is_fitted(self)
        X = check_features(self, X)
        n = X.shape[0]
        mean = np.empty((n, self.n_outputs_))
        std = np.empty(n) if return_std else None
        with blas_threads(1):
            for s in range(0, n, 2048):
                Kx = kernel_matrix(X[s : s + 2048], self.X_train_, kind=self.kernel,
                                   length_scale=self.length_scale_, signal_variance=self.signal_variance_)
                mean[s : s + 2048] = Kx @ self.dual_coef_
                if return_std:
                    v = linalg.solve_triangular(self.chol_, Kx.T, lower=True)
                    std[s : s + 2048] = np.sqrt(np.maximum(self.signal_variance_ - (v * v).sum(0), 0.0))
        mean *= self.y_scale_
        mean += self.linear_.predict(X) if self.linear_ is not None else self.y_mean_
        out = mean[:, 0] if self.y_1d_ else mean
        if not return_std:
            return out
        std *= self.y_scale_
        return out, (std if self.y_1d_ else np.repeat(std[:, None], self.n_outputs_, axis=1))
