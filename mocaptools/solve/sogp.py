"""Sparse online Gaussian process regression (Csató & Opper 2002), multi-output.

Implements ``reference/SOGP.md`` step by step, in float64. The posterior is
tied to at most ``capacity`` basis vectors (BV) ``b_1..b_t``::

    mean(x)   = k_B(x)ᵀ α                (α: t × D, D outputs)
    cov(x,x') = k0(x,x') + k_B(x)ᵀ C k_B(x')
    Q         = K_B⁻¹

One kernel and one noise level serve every output, so only α carries the
output dimension. Each training pair is one rank-one update: a *sparse*
(projection) update when its feature-space distance γ from the span of the
BVs is small relative to k0(x, x) (``γ < novelty · k0(x,x)``), else a *full*
update that adds it as a BV; past ``capacity`` the BV with the smallest score
``ε_i = ‖α_i‖² / (Q_ii + C_ii)`` is deleted. ``Q`` is recomputed from ``K_B``
(kept alongside) every ``refresh_every`` steps, which keeps ``Q·K_B ≈ I``
over thousands of updates even for noise-free inputs.

The linear part (``linear=True``): a ridge map from inputs to outputs, with
the penalty chosen by generalised cross-validation, is fitted first and the
GP learns the residual. A linear blendshape rig makes the marker → weight
map nearly linear, so the sum is never much worse than that linear map and
the GP only models what it misses. The GP targets are the residuals (or the
centred outputs when ``linear=False``) divided by one common scale
``y_scale_`` (their RMS), so that ``signal_variance=1`` and one noise level
fit every output.

Hyperparameter rules (all overridable):

- ``length_scale=None``: median of the pairwise distances of a seeded
  subsample of up to 1,000 training inputs (the median heuristic).
- ``length_scale="ml"``: length scale and noise maximising the marginal
  likelihood of an exact GP (scikit-learn) on a seeded 500-frame subsample
  of the GP targets, started from the median heuristic.
- ``noise=None``: ``1e-2`` of the GP target variance (which is 1 after the
  scaling above).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import linalg
from scipy.linalg import blas
from ..sklearn_api import BaseEstimator, RegressorMixin
from ..sklearn_api import check_array, check_is_fitted, check_X_y

from ..errors import SolveError
from ..linalg import blas_threads
from .kernels import (KERNELS, NOISE_FRACTION, kernel_from_sq, lbfgs_capped, median_length_scale, squared_distances,
                      summed_gradient_gpr)
from .linear import fit_ridge
from ..params import COUNT, NON_NEGATIVE_INT, POSITIVE, RANDOM_STATE, Interval, Real, StrOptions
from .params import saved_params, validate

#: Below ``GAMMA_FLOOR · k0(x, x)`` a point is never added as a BV, whatever ``novelty`` says.
GAMMA_FLOOR = 1e-10
#: Jitter (relative to the signal variance) added to K_B when Q is recomputed.
REFRESH_JITTER = 1e-12
ML_SUBSAMPLE = 500
PREDICT_CHUNK = 2048


class SOGPRegressor(RegressorMixin, BaseEstimator):
    """Sparse online GP regression from inputs (N, d) to outputs (N, D).

    Parameters
    ----------
    kernel : {"rbf", "matern52"}, default="rbf"
    length_scale : float, "ml" or None, default=None
        Kernel length scale in input units; None = median heuristic,
        "ml" = marginal likelihood on a subsample (see module docstring).
    signal_variance : float, default=1.0
        Prior variance of the GP (targets are scaled to unit variance).
    noise : float or None, default=None
        Observation noise variance s2 of the scaled targets; None = 1e-2.
    capacity : int or None, default=300
        Maximum number of basis vectors; None = unlimited.
    novelty : float, default=1e-3
        Relative novelty threshold ε: a point becomes a BV only when
        ``γ ≥ ε·k0(x,x)``. 1e-6 (the libsogp default) loses all precision on
        noise-free marker data; 1e-4…1e-2 stays healthy.
    linear : bool, default=True
        Fit a ridge linear map first and let the GP model its residual.
    n_passes : int, default=1
        Passes over the training data in :meth:`fit` (in the given order).
    refresh_every : int, default=200
        Recompute Q from K_B every this many training steps; 0 = never.
    random_state : int, default=0
        Seed of the subsamples used to choose hyperparameters.

    Attributes
    ----------
    basis_, alpha_, C_, Q_, gram_ : arrays of the current state (t BVs)
    length_scale_, noise_, signal_variance_ : float
        Hyperparameters in use.
    linear_ : LinearMap or None
    y_mean_ : array (D,), y_scale_ : float
        Output centring (when ``linear=False``) and the common target scale.
    n_basis_, n_seen_, n_full_updates_, n_deletions_ : int
    q_drift_ : float
        Largest ``|Q·K_B − I|`` seen before a refresh (health of the inverse).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(200, 3)); Y = np.c_[np.sin(X[:, 0]), X[:, 1]]
    >>> model = SOGPRegressor(capacity=50).fit(X, Y)
    >>> model.predict(X[:2]).shape
    (2, 2)
    """

    _parameter_constraints: dict = {
        "kernel": [StrOptions(set(KERNELS))],
        "length_scale": [POSITIVE, StrOptions({"ml"}), None],
        "signal_variance": [POSITIVE],
        "noise": [POSITIVE, None],
        "capacity": [COUNT, None],
        "novelty": [Interval(Real, 0, 1, closed="both")],
        "linear": ["boolean"],
        "n_passes": [COUNT],
        "refresh_every": [NON_NEGATIVE_INT],
        "random_state": [RANDOM_STATE],
    }

    def __init__(
        self,
        *,
        kernel: str = "rbf",
        length_scale: float | str | None = None,
        signal_variance: float = 1.0,
        noise: float | None = None,
        capacity: int | None = 300,
        novelty: float = 1e-3,
        linear: bool = True,
        n_passes: int = 1,
        refresh_every: int = 200,
        random_state: int = 0,
    ) -> None:
        self.kernel = kernel
        self.length_scale = length_scale
        self.signal_variance = signal_variance
        self.noise = noise
        self.capacity = capacity
        self.novelty = novelty
        self.linear = linear
        self.n_passes = n_passes
        self.refresh_every = refresh_every
        self.random_state = random_state

    # -- scikit-learn plumbing --------------------------------------------------
    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = True
        return tags

    # -- public API -------------------------------------------------------------
    def fit(self, X: np.ndarray, Y: np.ndarray) -> "SOGPRegressor":
        """Learn from pairs in the given (temporal) order, ``n_passes`` times."""
        validate(self)
        X, Y = self._check_xy(X, Y, reset=True)
        self._initialise(X, Y)
        T = self._targets(X, Y)
        for _ in range(self.n_passes):
            self._run(X, T)
        return self

    def partial_fit(self, X: np.ndarray, Y: np.ndarray) -> "SOGPRegressor":
        """Online update with more pairs.

        The first call (on an unfitted model) also fixes the linear part, the
        target scaling and the hyperparameters from its batch; later calls
        only update the GP state.
        """
        first = not hasattr(self, "alpha_buffer_")
        if first:
            validate(self)
        X, Y = self._check_xy(X, Y, reset=first)
        if first:
            self._initialise(X, Y)
        elif Y.shape[1] != self.n_outputs_:
            raise ValueError(f"Y has {Y.shape[1]} outputs, the model was fitted with {self.n_outputs_}")
        self._run(X, self._targets(X, Y))
        return self

    def predict(self, X: np.ndarray, return_std: bool = False):
        """Posterior mean (N, D) (and latent standard deviation (N, D)) for inputs (N, d).

        One kernel block per chunk of 2,048 frames: two matrix products, no
        per-frame work (single-threaded BLAS, measured 3× faster than threaded
        on such blocks on a 2-core machine).
        The standard deviation is that of the latent function (no noise added),
        like scikit-learn's ``GaussianProcessRegressor``.
        """
        check_is_fitted(self, "alpha_buffer_")
        X = check_array(X, dtype=np.float64)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features, but {type(self).__name__} is expecting {self.n_features_in_} features as input")
        n = X.shape[0]
        D = self.n_outputs_
        B, A = self.basis_, self.alpha_ * self.y_scale_
        C = self.C_ if return_std else None
        b_sq = np.einsum("ij,ij->i", B, B)
        if self.linear_ is not None:
            coef = self.linear_.coef
            offset = self.linear_.y_mean - self.linear_.x_mean @ coef
        mean = np.empty((n, D))
        std = np.empty(n) if return_std else None
        with blas_threads(1):
            for s in range(0, n, PREDICT_CHUNK):
                Xc = X[s : s + PREDICT_CHUNK]
                Kx = kernel_from_sq(squared_distances(Xc, B, b_sq=b_sq), self.kernel, self.length_scale_, self.signal_variance_)
                out = mean[s : s + PREDICT_CHUNK]
                np.matmul(Kx, A, out=out)
                if self.linear_ is not None:
                    out += Xc @ coef
                    out += offset
                else:
                    out += self.y_mean_
                if return_std:
                    var = self.signal_variance_ + np.einsum("ij,ij->i", Kx @ C, Kx)
                    std[s : s + PREDICT_CHUNK] = np.sqrt(np.maximum(var, 0.0))
        if not np.isfinite(mean).all():
            raise SolveError("SOGP prediction is not finite: the inputs are far outside the training range or contain inf")
        if self._y_1d:
            mean = mean[:, 0]
        if not return_std:
            return mean
        std *= self.y_scale_
        return mean, (std if self._y_1d else np.repeat(std[:, None], D, axis=1))

    # -- state views (full symmetric copies of the stored upper triangles) -------
    @property
    def n_basis_(self) -> int:
        return self._t

    @property
    def basis_(self) -> np.ndarray:
        return self.basis_buffer_[: self._t]

    @property
    def alpha_(self) -> np.ndarray:
        return self.alpha_buffer_[: self._t]

    @property
    def C_(self) -> np.ndarray:
        return _full(self.C_buffer_, self._t)

    @property
    def Q_(self) -> np.ndarray:
        return _full(self.Q_buffer_, self._t)

    @property
    def gram_(self) -> np.ndarray:
        return _full(self.gram_buffer_, self._t)

    def inverse_error(self) -> float:
        """``max |Q·K_B − I|`` of the current state: 0 for an exact inverse."""
        check_is_fitted(self, "alpha_buffer_")
        return float(np.abs(self.Q_ @ self.gram_ - np.eye(self._t)).max()) if self._t else 0.0

    # -- initialisation --------------------------------------------------------
    def _check_xy(self, X, Y, *, reset: bool) -> tuple[np.ndarray, np.ndarray]:
        X, Y = check_X_y(X, Y, dtype=np.float64, multi_output=True, y_numeric=True)
        if reset:
            self._y_1d = Y.ndim == 1
            self.n_features_in_ = X.shape[1]
        elif X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features, but {type(self).__name__} is expecting {self.n_features_in_} features as input")
        return X, (Y[:, None] if Y.ndim == 1 else Y)

    def _initialise(self, X: np.ndarray, Y: np.ndarray) -> None:
        """Linear part, target scale, hyperparameters and an empty state."""
        self.n_outputs_ = Y.shape[1]
        self.linear_ = fit_ridge(X, Y) if self.linear else None
        self.y_mean_ = Y.mean(0)
        R = (Y - self.linear_.predict(X)) if self.linear_ is not None else (Y - self.y_mean_)
        rms = float(np.sqrt((R * R).mean()))
        total = float(np.sqrt(((Y - self.y_mean_) ** 2).mean()))
        self.y_scale_ = max(rms, 1e-9 * total, 1e-300) if (rms > 0 or total > 0) else 1.0
        self.signal_variance_ = float(self.signal_variance)
        T = R / self.y_scale_
        ls = self.length_scale
        self.noise_ = float(self.noise) if self.noise is not None else NOISE_FRACTION * float((T * T).mean() or 1.0)
        if ls is None:
            self.length_scale_ = median_length_scale(X, seed=self.random_state)
        elif ls == "ml":
            self.length_scale_, self.noise_ = self._marginal_likelihood(X, T)
        else:
            self.length_scale_ = float(ls)
        d, D = X.shape[1], Y.shape[1]
        cap = 16 if self.capacity is None else min(self.capacity + 1, max(16, X.shape[0] + 1))
        self.basis_buffer_ = np.zeros((cap, d))
        self.alpha_buffer_ = np.zeros((cap, D), order="F")
        self.C_buffer_ = np.zeros((cap, cap), order="F")
        self.Q_buffer_ = np.zeros((cap, cap), order="F")
        self.gram_buffer_ = np.zeros((cap, cap), order="F")
        self._t = 0
        self.n_seen_ = 0
        self.n_full_updates_ = 0
        self.n_deletions_ = 0
        self.q_drift_ = 0.0

    def _marginal_likelihood(self, X: np.ndarray, T: np.ndarray) -> tuple[float, float]:
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

        rng = np.random.default_rng(self.random_state)
        idx = np.sort(rng.choice(X.shape[0], min(ML_SUBSAMPLE, X.shape[0]), replace=False))
        ls0 = median_length_scale(X[idx], seed=self.random_state)
        shape = RBF(ls0, (ls0 * 1e-2, ls0 * 1e2)) if self.kernel == "rbf" else Matern(ls0, (ls0 * 1e-2, ls0 * 1e2), nu=2.5)
        white = WhiteKernel(self.noise_, "fixed" if self.noise is not None else (1e-8, 1e1))
        kern = ConstantKernel(self.signal_variance_, "fixed") * shape + white
        gp = summed_gradient_gpr()(kern, optimizer=lbfgs_capped, normalize_y=False, random_state=self.random_state)
        with blas_threads(1):  # small matrices: threads only contend
            gp.fit(X[idx], T[idx])
        params = gp.kernel_.get_params()
        return float(params["k1__k2__length_scale"]), float(params["k2__noise_level"])

    def _targets(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        base = self.linear_.predict(X) if self.linear_ is not None else self.y_mean_
        return (Y - base) / self.y_scale_

    def _kvec(self, x: np.ndarray) -> np.ndarray:
        diff = self.basis_buffer_[: self._t] - x
        return kernel_from_sq(np.einsum("ij,ij->i", diff, diff), self.kernel, self.length_scale_, self.signal_variance_)

    def _grow(self) -> None:
        old = self.C_buffer_.shape[0]
        new = old * 2
        grown = np.zeros((new, self.basis_buffer_.shape[1]))
        grown[:old] = self.basis_buffer_
        self.basis_buffer_ = grown
        grown = np.zeros((new, self.alpha_buffer_.shape[1]), order="F")
        grown[:old] = self.alpha_buffer_
        self.alpha_buffer_ = grown
        for name in ("C_buffer_", "Q_buffer_", "gram_buffer_"):
            grown = np.zeros((new, new), order="F")
            grown[:old, :old] = getattr(self, name)
            setattr(self, name, grown)

    def _pad(self, v: np.ndarray) -> np.ndarray:
        """``v`` zero-padded to the buffer size, so BLAS updates the whole buffer in place."""
        out = np.zeros(self.C_buffer_.shape[0])
        out[: v.size] = v
        return out

    # -- the online algorithm ---------------------------------------------------
    # C, Q and K_B are symmetric and stored as the upper triangle of Fortran-ordered
    # buffers, updated in place by the symmetric BLAS routines (dsyr rank-one
    # updates, dsymv products). That is the "symmetrise after every update and
    # deletion" of SOGP.md by construction: the lower triangle is never read, so
    # no asymmetry can accumulate; a zero-padded vector touches only the live
    # t × t block.
    def _run(self, X: np.ndarray, T: np.ndarray) -> None:
        refresh = self.refresh_every
        # one BLAS thread: the steps are tiny matrix-vector operations, which
        # threaded BLAS slows down by an order of magnitude
        # numerical trouble is reported by the explicit checks (SolveError), not by numpy warnings
        with blas_threads(1), np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for i in range(X.shape[0]):
                self._step(X[i], T[i])
                self.n_seen_ += 1
                if refresh and self.n_seen_ % refresh == 0:
                    self._refresh(i)
        self._check_finite(X.shape[0] - 1)

    def _step(self, x: np.ndarray, y: np.ndarray) -> None:
        """One training pair (SOGP.md steps 1–8)."""
        s2 = self.noise_
        kstar = self.signal_variance_
        t = self._t
        if t == 0:
            self.basis_buffer_[0] = x
            self.alpha_buffer_[0] = y / (kstar + s2)
            self.C_buffer_[0, 0] = -1.0 / (kstar + s2)
            self.Q_buffer_[0, 0] = 1.0 / kstar
            self.gram_buffer_[0, 0] = kstar
            self._t = 1
            self.n_full_updates_ += 1
            return
        k = self._kvec(x)
        kp = self._pad(k)
        Ck = blas.dsymv(1.0, self.C_buffer_, kp)
        var = max(kstar + float(kp @ Ck), 1e-12)
        m = k @ self.alpha_buffer_[:t]
        denom = s2 + var
        r = -1.0 / denom
        q = (y - m) / denom
        e = blas.dsymv(1.0, self.Q_buffer_, kp)
        gamma = max(kstar - float(kp @ e), 0.0)
        if not (np.isfinite(gamma) and np.isfinite(q).all()):
            raise SolveError(
                f"SOGP state became non-finite at training frame {self.n_seen_ + 1}; raise 'novelty' (e.g. 1e-3) or 'noise'"
            )
        if gamma < max(self.novelty, GAMMA_FLOOR) * kstar:
            eta = 1.0 / (1.0 + gamma * r)
            s = Ck + e
            blas.dger(eta, s, q, a=self.alpha_buffer_, overwrite_a=True)
            blas.dsyr(r * eta, s, a=self.C_buffer_, overwrite_a=True)
            return
        if t + 1 > self.C_buffer_.shape[0]:
            self._grow()
            Ck, e = self._pad(Ck[:t]), self._pad(e[:t])
        s = Ck
        s[t] = 1.0
        ee = e
        ee[t] = -1.0
        # row/column t of the buffers are zero here (cleared on deletion, zero when grown)
        blas.dger(1.0, s, q, a=self.alpha_buffer_, overwrite_a=True)
        blas.dsyr(r, s, a=self.C_buffer_, overwrite_a=True)
        blas.dsyr(1.0 / gamma, ee, a=self.Q_buffer_, overwrite_a=True)
        self.gram_buffer_[:t, t] = k
        self.gram_buffer_[t, t] = kstar
        self.basis_buffer_[t] = x
        self._t = t + 1
        self.n_full_updates_ += 1
        while self.capacity is not None and self._t > self.capacity:
            self._delete_lowest()

    def scores(self) -> np.ndarray:
        """Deletion score of every BV, ``‖α_i‖² / (Q_ii + C_ii)`` (SOGP.md step 8)."""
        t = self._t
        dq = np.diagonal(self.Q_buffer_)[:t] + np.diagonal(self.C_buffer_)[:t]
        a = self.alpha_buffer_[:t]
        a2 = np.einsum("ij,ij->i", a, a)
        safe = np.where(dq > 0, dq, 1.0)
        return np.where(dq > 0, a2 / safe, np.inf)

    def _delete_lowest(self) -> None:
        self._delete(int(np.argmin(self.scores())))

    def _delete(self, j: int) -> None:
        """Remove BV j (SOGP.md step 9); the last BV moves into slot j."""
        t = self._t
        last = t - 1
        C, Q = self.C_buffer_, self.Q_buffer_
        qs, cs = Q[j, j], C[j, j]
        if not (qs > 0 and qs + cs > 0):
            self._refresh(self.n_seen_)
            qs, cs = Q[j, j], C[j, j]
            if not (qs > 0 and qs + cs > 0):
                raise SolveError(
                    f"SOGP lost precision deleting a basis vector after {self.n_seen_} training frames "
                    f"(Q_jj = {qs:.3g}, Q_jj + C_jj = {qs + cs:.3g}); raise 'novelty' (e.g. 1e-3) or 'noise'"
                )
        # columns j of C and Q without entry j, in the order after the move
        Qs = _column(Q, j, t)
        Cs = _column(C, j, t)
        Qs[j], Cs[j] = Qs[last], Cs[last]
        Qs, QCs = self._pad(Qs[:last]), self._pad(Qs[:last] + Cs[:last])
        a_star = self.alpha_buffer_[j].copy()
        A = self.alpha_buffer_
        A[j] = A[last]
        A[last] = 0.0
        self.basis_buffer_[j] = self.basis_buffer_[last]
        for M in (C, Q, self.gram_buffer_):
            _move_last(M, j, last)
        self._t = last
        blas.dger(-1.0 / (qs + cs), QCs, a_star, a=A, overwrite_a=True)
        blas.dsyr(1.0 / qs, Qs, a=C, overwrite_a=True)
        blas.dsyr(-1.0 / (qs + cs), QCs, a=C, overwrite_a=True)
        blas.dsyr(-1.0 / qs, Qs, a=Q, overwrite_a=True)
        self.n_deletions_ += 1

    def _refresh(self, frame: int) -> None:
        """Recompute Q = K_B⁻¹ from K_B (with a tiny jitter) to stop the drift of rank-one updates."""
        t = self._t
        if t == 0:
            return
        K = _full(self.gram_buffer_, t)
        eye = np.eye(t)
        self.q_drift_ = max(self.q_drift_, float(np.abs(_full(self.Q_buffer_, t) @ K - eye).max()))
        jitter = REFRESH_JITTER * self.signal_variance_
        for _ in range(8):
            try:
                factor = linalg.cho_factor(K + jitter * eye, lower=False, check_finite=True)
                break
            except (linalg.LinAlgError, ValueError):
                jitter *= 100.0
        else:
            raise SolveError(
                f"SOGP basis Gram matrix is singular after {frame + 1} training frames; raise 'novelty' (e.g. 1e-3)"
            )
        self.Q_buffer_[:t, :t] = linalg.cho_solve(factor, eye)
        self._check_finite(frame)

    def _check_finite(self, frame: int) -> None:
        t = self._t
        ok = (np.isfinite(self.alpha_buffer_[:t]).all() and np.isfinite(np.triu(self.C_buffer_[:t, :t])).all()
              and np.isfinite(np.triu(self.Q_buffer_[:t, :t])).all())
        if not ok:
            raise SolveError(
                f"SOGP state became non-finite by training frame {frame + 1}; raise 'novelty' (e.g. 1e-3) or 'noise'"
            )

    # -- persistence (no pickle) ---------------------------------------------------
    def to_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """JSON-able settings and the arrays that rebuild this fitted model."""
        check_is_fitted(self, "alpha_buffer_")
        meta = {
            "params": self.get_params(),
            "length_scale_": self.length_scale_, "noise_": self.noise_, "signal_variance_": self.signal_variance_,
            "y_scale_": self.y_scale_, "n_features_in_": self.n_features_in_, "n_outputs_": self.n_outputs_,
            "y_1d": bool(self._y_1d), "n_seen_": self.n_seen_, "n_full_updates_": self.n_full_updates_,
            "n_deletions_": self.n_deletions_, "q_drift_": self.q_drift_,
            "linear_alpha": None if self.linear_ is None else self.linear_.alpha,
        }
        arrays = {"basis": self.basis_, "alpha": self.alpha_, "C": self.C_, "Q": self.Q_, "gram": self.gram_, "y_mean": self.y_mean_}
        if self.linear_ is not None:
            arrays |= {"lin_x_mean": self.linear_.x_mean, "lin_y_mean": self.linear_.y_mean, "lin_coef": self.linear_.coef}
        return meta, arrays

    @classmethod
    def from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> "SOGPRegressor":
        from .linear import LinearMap

        est = cls(**saved_params(meta["params"]))
        for key in ("length_scale_", "noise_", "signal_variance_", "y_scale_", "n_features_in_", "n_outputs_",
                    "n_seen_", "n_full_updates_", "n_deletions_", "q_drift_"):
            setattr(est, key, meta[key])
        est._y_1d = bool(meta["y_1d"])
        est.y_mean_ = np.asarray(arrays["y_mean"], dtype=np.float64)
        est.linear_ = None
        if meta.get("linear_alpha") is not None:
            est.linear_ = LinearMap(arrays["lin_x_mean"], arrays["lin_y_mean"], arrays["lin_coef"], float(meta["linear_alpha"]))
        t = arrays["basis"].shape[0]
        cap = max(t + 1, 16 if est.capacity is None else est.capacity + 1)
        est.basis_buffer_ = np.zeros((cap, arrays["basis"].shape[1]))
        est.alpha_buffer_ = np.zeros((cap, arrays["alpha"].shape[1]), order="F")
        est.basis_buffer_[:t] = arrays["basis"]
        est.alpha_buffer_[:t] = arrays["alpha"]
        for name, key in (("C_buffer_", "C"), ("Q_buffer_", "Q"), ("gram_buffer_", "gram")):
            buf = np.zeros((cap, cap), order="F")
            buf[:t, :t] = arrays[key]
            setattr(est, name, buf)
        est._t = t
        return est


def _full(M: np.ndarray, t: int) -> np.ndarray:
    """The symmetric t × t matrix whose upper triangle is stored in ``M``."""
    U = np.triu(M[:t, :t])
    return U + np.triu(U, 1).T


def _column(M: np.ndarray, j: int, t: int) -> np.ndarray:
    """Column j (length t) of the symmetric matrix stored as the upper triangle of ``M``."""
    col = np.empty(t)
    col[:j] = M[:j, j]
    col[j:] = M[j, j:t]
    return col


def _move_last(M: np.ndarray, j: int, last: int) -> None:
    """Move index ``last`` into slot ``j`` of an upper-stored symmetric matrix and clear ``last``."""
    if j != last:
        col = M[:last, last].copy()
        M[:j, j] = col[:j]
        M[j, j + 1 : last] = col[j + 1 :]
        M[j, j] = M[last, last]
    M[: last + 1, last] = 0.0
    M[last, : last + 1] = 0.0
