"""Rig-aware solvers (``input_space = "metric"``) read metric marker positions
and invert the rig itself, ``x = x0 + A w`` with ``A`` the blendshape deltas
at the markers:

- :class:`BoundedLSQSolver`: bounded least squares per frame (weights in
  [0, 1]), with an optional Tikhonov pull towards zero and second-difference
  temporal smoothing.
- :class:`PriorLSQSolver`: the maximum a posteriori weights under a Gaussian
  prior learned on the ROM and adapted to each take, a temporal smoothness
  prior estimated from the take, the bounds, and a marker noise level
  estimated from the take.

Both learn ``x0`` and ``A`` in :meth:`fit` by regressing the ROM markers on
the ROM weights (exact for a linear rig), or take them from the rig with
:meth:`~_RigAwareSolver.from_basis`. Missing marker coordinates (NaN) are
dropped frame by frame: each frame is solved from the markers it has.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from ..sklearn_api import BaseEstimator, RegressorMixin
from ..sklearn_api import check_is_fitted

from ..errors import SolveError
from ..linalg import thin_svd
from ..params import NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, Interval, Real, StrOptions
from .estimator import StateMixin, check_features, check_training, multi_output_tags
from .prior import rom_prior
from .params import TYPICAL_NOISE_MM, validate
from .qp import box_qp, single_blas, smooth_box_qp

#: Marker noise (metres) below which the noise estimate is floored: far below any capture's.
NOISE_FLOOR = 1e-7
#: Smallest temporal-prior variance, as a fraction of the raw estimate (limits smoothing to 10×).
SMOOTH_FLOOR = 0.1
#: Iterations re-filling missing coordinates when smoothing couples frames.
MISSING_ITERATIONS = 4
#: Prior strengths (frames) the ``prior`` solver chooses from on the ROM.
STRENGTH_GRID = (1.0, 3.0, 10.0, 30.0, 100.0, 1000.0, float("inf"))
#: Prior strength without a ROM to choose it on (or a ROM too short to hold out blocks).
FALLBACK_STRENGTH = 10.0
#: Frames the prior's EM steps look at (an even subsample of a longer take, e.g. a whole take passed at once; the
#: last E-step sees every frame). A session's chunks (4,096 frames by default) are shorter.
EM_FRAMES = 8192
#: ADMM tolerance of the smoothed solve (relative residuals) before its exact polish, and without the polish
#: (``polish=False``, the session's quick refits: 1e-4 moves no vertex RMS of the ICT takes by 0.0001 mm and
#: needs about half the iterations of 1e-5).
SMOOTH_TOL, QUICK_TOL = 1e-5, 1e-4
#: Frames per window of the smoothed solve (its memory: the banded factor of a window, not of the input).
SMOOTH_WINDOW = 2048
#: Held-out ROM parts, frames per held-out block, and the shortest block worth scoring.
CV_FOLDS, CV_BLOCK, CV_MIN_BLOCK = 4, 300, 10



def estimate_noise(A: np.ndarray, B: np.ndarray) -> float:
    """Marker noise σ (per coordinate, input units) from the least-squares residual of a take.

    Each frame's residual ``b − A ŵ`` (unbounded fit) is noise projected on
    the ``m − rank(A)`` directions the rig cannot produce, so
    ``E‖r‖² = σ² (m − rank)``. The median over frames (with the χ² median
    correction) ignores frames spoilt by a swapped or misplaced marker.
    Frames with missing coordinates use their own observed rows. Returns
    NaN when no frame has more observed coordinates than the rig's rank.
    """
    B = np.asarray(B, dtype=np.float64)
    obs = ~np.isnan(B)
    ss, dof = [], []
    full = obs.all(1)
    if full.any():
        U, s, _ = thin_svd(A)
        U = U[:, s > s.max() * 1e-10]
        Bf = B if full.all() else B[full]
        P = Bf @ U  # ‖r‖² = ‖b‖² − ‖Uᵀb‖² (U orthonormal): one product, not two
        bb = np.einsum("ij,ij->i", Bf, Bf)
        r2 = bb - np.einsum("ij,ij->i", P, P)
        close = np.flatnonzero(r2 <= 1e-6 * bb)  # the difference lost most of its digits (a noise-free frame)
        if close.size:
            r = Bf[close] - P[close] @ U.T
            r2[close] = np.einsum("ij,ij->i", r, r)
        ss.append(r2)
        dof.append(np.full(Bf.shape[0], A.shape[0] - U.shape[1]))
    for n in np.flatnonzero(~full):
        o = obs[n]
        Ao = A[o]
        if not o.any():
            continue
        U, s, _ = thin_svd(Ao)
        U = U[:, s > (s.max() if s.size else 0) * 1e-10] if s.size and s.max() > 0 else U[:, :0]
        k = int(o.sum()) - U.shape[1]
        if k > 0:
            r = B[n, o] - U @ (U.T @ B[n, o])
            ss.append(np.array([float(r @ r)]))
            dof.append(np.array([k]))
    if not ss:
        return float("nan")
    ss, dof = np.concatenate(ss), np.concatenate(dof)
    good = dof > 0
    if not good.any():
        return float("nan")
    ratio = ss[good] / (dof[good] * (1 - 2 / (9 * dof[good])) ** 3)
    return float(np.sqrt(np.median(ratio)))


def estimate_noise_marginal(A: np.ndarray, B: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """Marker noise σ by maximum marginal likelihood under a weight prior ``N(mean, cov)``.

    The fallback of :func:`estimate_noise` when the rig fit leaves nothing
    over (fewer marker coordinates than shapes): the frames are modelled as
    ``b ~ N(A μ, A Σ Aᵀ + σ² I)`` and σ is the most likely value (a 1-D
    search on log σ). Complete frames only; NaN when there are none. The
    estimate also absorbs any mismatch between the prior and the take.
    """
    from scipy.optimize import minimize_scalar

    B = np.asarray(B, dtype=np.float64)
    B = B[~np.isnan(B).any(1)]
    if not B.shape[0]:
        return float("nan")
    lam, Q = np.linalg.eigh(A @ cov @ A.T)
    lam = np.maximum(lam, 0.0)
    y2 = ((B - A @ mean) @ Q) ** 2
    s2 = y2.mean(0)

    def nll(log_var: float) -> float:
        v = lam + np.exp(log_var)
        return float(np.sum(np.log(v) + s2 / v))

    top = np.log(max(float(s2.max()), NOISE_FLOOR**2) * 10.0)
    res = minimize_scalar(nll, bounds=(2 * np.log(NOISE_FLOOR) - 2.0, top), method="bounded", options={"xatol": 1e-4})
    return float(np.exp(res.x / 2.0))


@dataclass
class RigSolveResult:
    """What a rig-aware solve found, besides the weights (for reports and diagnostics)."""

    weights: np.ndarray
    noise: float
    smooth: np.ndarray
    prior_mean: np.ndarray | None = None
    prior_cov: np.ndarray | None = None


class _RigAwareSolver(StateMixin, RegressorMixin, BaseEstimator):
    """Shared part of the rig-aware solvers: the marker basis ``x = x0 + A w``."""

    input_space = "metric"
    _json_state = ("n_features_in_", "n_outputs_", "y_1d_")
    _array_state = ("x0_", "A_")

    def __sklearn_tags__(self):
        return multi_output_tags(self, super().__sklearn_tags__(), allow_nan=True)

    def _check_bounds(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        b = self.bounds
        if b is None:
            return None, None
        try:
            lo, hi = (np.asarray(v, dtype=np.float64) for v in b)
        except (TypeError, ValueError):
            raise SolveError(f"The 'bounds' parameter of {type(self).__name__} must be a (low, high) pair or None. Got {b!r} instead.") from None
        if (lo > hi).any():
            raise SolveError(f"The 'bounds' parameter of {type(self).__name__} must have low <= high. Got {b!r} instead.")
        return lo, hi

    def _fit_basis(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        X, Y = check_training(self, X, Y, allow_nan=True)
        design = np.hstack([np.ones((Y.shape[0], 1)), Y])
        miss = np.isnan(X)
        if not miss.any():
            coef, *_ = np.linalg.lstsq(design, X, rcond=None)
        else:  # missing ROM samples: each coordinate from the frames that have it
            coef = np.zeros((design.shape[1], X.shape[1]))
            for c in range(X.shape[1]):
                ok = ~miss[:, c]
                if ok.any():
                    coef[:, c] = np.linalg.lstsq(design[ok], X[ok, c], rcond=None)[0]
        self.x0_ = coef[0]
        self.A_ = coef[1:].T.copy()
        return Y

    @classmethod
    def from_basis(cls, x0: np.ndarray, deltas: np.ndarray, **params: Any):
        """A solver for a known rig: marker neutral ``x0`` (K, 3) and deltas (L, K, 3), metres."""
        x0 = np.asarray(x0, dtype=np.float64)
        deltas = np.asarray(deltas, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != 3 or deltas.ndim != 3 or deltas.shape[1:] != x0.shape:
            raise SolveError(f"from_basis needs x0 (K, 3) and deltas (L, K, 3), got {x0.shape} and {deltas.shape}")
        est = cls(**params)
        est.x0_ = x0.ravel()
        est.A_ = deltas.reshape(deltas.shape[0], -1).T.copy()
        est.n_features_in_, est.n_outputs_ = est.A_.shape
        est.y_1d_ = False
        return est

    def _gram(self) -> np.ndarray:
        return self.A_.T @ self.A_

    def _scale(self) -> float:
        """Mean diagonal of AᵀA: the unit of the relative penalties."""
        d = float(np.mean(np.einsum("ij,ij->j", self.A_, self.A_)))
        return d if d > 0 else 1.0

    def _inputs(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any, Any]:
        """Of a solve: the marker displacements from the neutral, which are observed, and the bounds."""
        self._validate()
        check_is_fitted(self, "A_")
        B = check_features(self, X, allow_nan=True) - self.x0_
        return B, ~np.isnan(B), *self._check_bounds()

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Weights (N, L) for marker inputs (N, 3K); NaN coordinates are missing."""
        W = self.solve(X).weights
        return W[:, 0] if self.y_1d_ else W

    def _per_frame(self, Hc: np.ndarray, B: np.ndarray, obs: np.ndarray, prior_h: np.ndarray, prior_r: np.ndarray,
                   inv_s2: float, lo, hi, W0: np.ndarray | None = None) -> np.ndarray:
        """Per-frame bounded solve; frames with missing coordinates get their own normal matrix.

        ``W0`` (N, L): a guess whose bound set starts the pivoting (:func:`box_qp`).
        """
        N = B.shape[0]
        W = np.empty((N, self.A_.shape[1]))
        full = obs.all(1)
        Bz = np.where(obs, B, 0.0)
        R = (Bz @ self.A_) * inv_s2 + prior_r
        guess = (lambda rows: None) if W0 is None else (lambda rows: W0[rows])
        if full.any():
            W[full] = box_qp(Hc, R[full], lo, hi, W0=guess(full))
        part = np.flatnonzero(~full)
        for s in range(0, part.size, 256):
            rows = part[s : s + 256]
            Am = obs[rows][:, :, None] * self.A_[None]
            Hn = np.einsum("nmi,mj->nij", Am, self.A_) * inv_s2 + prior_h
            W[rows] = box_qp(Hn, R[rows], lo, hi, W0=guess(rows))
        return W

    def _smoothed(self, Hc, B, obs, prior_r, inv_s2, lam, lo, hi, W, polish: bool = True,
                  tol: float = SMOOTH_TOL, warm: bool = False) -> np.ndarray:
        """Frames coupled by smoothing, solved in windows of :data:`SMOOTH_WINDOW` frames (:func:`smoothing_overlap`
        frames of context each side), so that memory does not grow with the input. ``warm``: ``W`` is the answer
        to nearly the same problem (a refit's), which also starts ADMM's dual (``smooth_box_qp(dual_start=)``)."""
        N = B.shape[0]
        ov = smoothing_overlap(Hc, lam)
        if N <= SMOOTH_WINDOW + 2 * ov or ov > SMOOTH_WINDOW:
            return self._smoothed_window(Hc, B, obs, prior_r, inv_s2, lam, lo, hi, W, polish, tol, warm)
        out = np.empty_like(W)
        for s in range(0, N, SMOOTH_WINDOW):
            e = min(s + SMOOTH_WINDOW, N)
            a, b = max(s - ov, 0), min(e + ov, N)
            part = self._smoothed_window(Hc, B[a:b], obs[a:b], prior_r, inv_s2, lam, lo, hi, W[a:b], polish, tol, warm)
            out[s:e] = part[s - a : s - a + e - s]
        return out

    def _smoothed_window(self, Hc, B, obs, prior_r, inv_s2, lam, lo, hi, W, polish, tol, warm=False) -> np.ndarray:
        """One window; missing coordinates re-filled from the current fit (a majorise-minimise step)."""
        missing = ~obs
        gaps = bool(missing.any())
        for _ in range(MISSING_ITERATIONS if gaps else 1):
            Bf = np.where(missing, W @ self.A_.T, B) if gaps else B
            R = (Bf @ self.A_) * inv_s2 + prior_r
            W = smooth_box_qp(Hc, R, lam, lo, hi, W0=W, polish=int(polish), tol=tol, dual_start=warm)
        return W


def smoothing_overlap(H: np.ndarray, lam: np.ndarray) -> int:
    """Frames of context each side of a window for the smoothed solve to match the whole take's to 1e-8.

    Without bounds the answer's dependence on a frame ``n`` frames away decays
    like ``exp(−n h^{1/4}/√2)`` for the smallest eigenvalue ``h`` of
    ``Λ^{-1/2} H Λ^{-1/2}`` (the second-difference penalty ``Λ``); bounds only
    cut the coupling. The overlap is ``ln(1e8)`` of those decay lengths.
    """
    lam = np.asarray(lam, dtype=np.float64)
    lam = np.maximum(lam, 1e-9 * lam.max())  # as smooth_box_qp floors it
    sc = 1.0 / np.sqrt(lam)
    h = float(np.linalg.eigvalsh(H * sc[:, None] * sc[None, :])[0])
    if not (np.isfinite(h) and h > 0):
        return np.iinfo(np.int32).max
    return int(np.ceil(np.log(1e8) * np.sqrt(2.0) / h**0.25))


class BoundedLSQSolver(_RigAwareSolver):
    """Rig-aware bounded least squares: ``min ‖A w − (x − x0)‖² + α‖w‖² + λ‖D₂W‖²``, lo ≤ w ≤ hi.

    Parameters
    ----------
    alpha : float, default=0.0
        Tikhonov pull towards zero, relative to the mean diagonal of AᵀA.
    bounds : (low, high) or None, default=(0.0, 1.0)
    smooth : float, default=0.0
        Second-difference penalty over time, relative to the mean diagonal
        of AᵀA (0 = frames independent).

    Frames are solved together: one batched block-principal-pivoting solve
    (exact, no per-frame Python loop) or, with ``smooth > 0``, one coupled
    banded problem (:func:`~mocaptools.solve.qp.smooth_box_qp`).
    """

    _parameter_constraints: dict = {"alpha": [NON_NEGATIVE], "bounds": [tuple, list, None], "smooth": [NON_NEGATIVE]}

    def __init__(self, *, alpha: float = 0.0, bounds: tuple[float, float] | None = (0.0, 1.0), smooth: float = 0.0) -> None:
        self.alpha = alpha
        self.bounds = bounds
        self.smooth = smooth

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "BoundedLSQSolver":
        """Learn x0 and the marker deltas by regressing the markers ``X`` on the weights ``Y``."""
        self._validate()
        self._fit_basis(X, Y)
        return self

    def _validate(self) -> None:
        validate(self)
        self._check_bounds()

    @single_blas
    def solve(self, X: np.ndarray, *, W0: np.ndarray | None = None, polish: bool = True) -> RigSolveResult:
        """Weights of every frame (and the smoothing used).

        ``W0``: a guess (N, L) that starts the bounded solve (the previous
        refit of the same frames); ``polish=False`` keeps the smoothed
        solve's ADMM answer (within its tolerance: about 1e-5 on a face take) without the exact
        banded pivoting step (:func:`smooth_box_qp`), a third of the cost.
        """
        B, obs, lo, hi = self._inputs(X)
        L = self.A_.shape[1]
        scale = self._scale()
        reg = (self.alpha + 1e-12) * scale * np.eye(L)
        Hc = self._gram() + reg
        zero = np.zeros(L)
        W = self._per_frame(Hc, B, obs, reg, zero, 1.0, lo, hi, W0)
        lam = np.full(L, self.smooth * scale)
        if self.smooth > 0 and B.shape[0] >= 3:
            W = self._smoothed(Hc, B, obs, zero, 1.0, lam, lo, hi, W, polish)
        return RigSolveResult(W, float("nan"), lam)


class PriorLSQSolver(_RigAwareSolver):
    """Maximum a posteriori weights: rig-aware likelihood, ROM prior, smoothness, bounds.

    The model of a take of N frames::

        x_n = x0 + A w_n + ε_n,        ε_n ~ N(0, σ² I)            (markers)
        w_n ~ N(μ, Σ)                                                (pose prior)
        (w_{n−1} − 2 w_n + w_{n+1})_l ~ N(0, τ_l²)                   (smoothness)
        lo ≤ w_n ≤ hi                                                (bounds)

    and the answer is the most probable W, found with the frames coupled
    (:func:`~mocaptools.solve.qp.smooth_box_qp`, started from the EM's
    posterior means clipped to the bounds), or frame by frame without smoothing.
    Every scale comes from the data:

    - σ from the take: the residual of the rig fit (:func:`estimate_noise`),
      floored at 0.1 µm; or ``noise`` (metres) if given. With fewer marker
      coordinates than shapes nothing is left over, and σ is the marginal
      likelihood estimate under the ROM prior (:func:`estimate_noise_marginal`).
    - μ, Σ from the ROM (:meth:`fit`; Ledoit–Wolf shrinkage makes Σ
      positive definite for any ROM, :func:`~mocaptools.solve.prior.rom_prior`),
      then adapted to the take by EM (empirical Bayes): the ROM acts as an
      inverse-Wishart hyperprior worth ν frames, so a short take keeps the
      ROM's prior and a long one its own statistics (EM starts from the ROM's
      covariance plus a flat one, so that a shape the ROM barely moves can
      still grow when the take uses it). ν is chosen on the ROM
      alone (``prior_strength="auto"``): held-out ROM blocks, carrying
      :data:`~mocaptools.solve.params.TYPICAL_NOISE_MM` of simulated marker
      noise, are solved with the prior of the other blocks for each ν of
      :data:`STRENGTH_GRID`, and the ν with the smallest marker-space error
      ‖A(ŵ − w)‖ is kept (``prior_strength_``).
    - τ_l² from the take: the mean squared second difference of the
      per-frame posterior means minus the part the noise explains
      (``6·diag(P AᵀA P)/σ²``), floored at 10 % of the raw value; or
      ``smooth`` (a number, relative to the mean diagonal of AᵀA/σ²) or 0.

    Parameters
    ----------
    noise : float or None, default=None
        Marker noise σ in metres; None = estimated per take.
    prior_strength : "auto" or float, default="auto"
        Weight of the ROM prior, in frames, against the take's own statistics;
        ``inf`` keeps the ROM prior unchanged; "auto" = cross-validated on the
        ROM (without a ROM, :data:`FALLBACK_STRENGTH`).
    smooth : "auto", float or 0, default="auto"
    bounds : (low, high) or None, default=(0.0, 1.0)
    em_iter : int, default=30
    """

    _json_state = ("n_features_in_", "n_outputs_", "y_1d_", "prior_strength_")
    _array_state = ("x0_", "A_", "prior_mean_", "prior_cov_")
    _parameter_constraints: dict = {
        "noise": [POSITIVE, None],
        "prior_strength": [Interval(Real, 0, None, closed="both"), StrOptions({"auto"})],  # inf: the ROM prior unchanged
        "smooth": [NON_NEGATIVE, StrOptions({"auto"})],
        "bounds": [tuple, list, None],
        "em_iter": [NON_NEGATIVE_INT],
    }

    def __init__(
        self, *, noise: float | None = None, prior_strength: float | str = "auto", smooth: float | str = "auto",
        bounds: tuple[float, float] | None = (0.0, 1.0), em_iter: int = 30,
    ) -> None:
        self.noise = noise
        self.prior_strength = prior_strength
        self.smooth = smooth
        self.bounds = bounds
        self.em_iter = em_iter

    def _validate(self) -> None:
        validate(self)
        self._check_bounds()

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "PriorLSQSolver":
        """Learn the marker basis and the weight prior (mean, covariance) from ROM pairs."""
        self._validate()
        Y = self._fit_basis(X, Y)
        self._set_prior(Y)
        return self

    @classmethod
    def from_basis(cls, x0: np.ndarray, deltas: np.ndarray, *, weights: np.ndarray | None = None, **params: Any):
        """A solver for a known rig; ``weights`` (N, L) of a ROM give the prior (else a flat one)."""
        est = super().from_basis(x0, deltas, **params)
        L = est.A_.shape[1]
        if weights is None:
            lo, hi = est._check_bounds()
            lo = np.zeros(L) if lo is None else np.broadcast_to(lo, (L,))
            hi = np.ones(L) if hi is None else np.broadcast_to(hi, (L,))
            est.prior_mean_ = (lo + hi) / 2.0
            est.prior_cov_ = np.diag(((hi - lo) ** 2) / 12.0)
            est.prior_strength_ = FALLBACK_STRENGTH if est.prior_strength == "auto" else float(est.prior_strength)
        else:
            W = np.asarray(weights, dtype=np.float64)
            if W.ndim != 2 or W.shape[1] != L:
                raise SolveError(f"prior weights must be (n_frames, {L}), got {W.shape}")
            est._set_prior(W)
        return est

    def _set_prior(self, Y: np.ndarray) -> None:
        """The ROM prior (well-posed for any ROM) and, with "auto", its strength chosen on the ROM."""
        lo, hi = self._check_bounds()
        self.prior_mean_, self.prior_cov_ = rom_prior(Y, lo, hi)
        if self.prior_strength == "auto":
            self.prior_strength_, self.strength_scores_ = self._select_strength(Y, lo, hi)
        else:
            self.prior_strength_ = float(self.prior_strength)

    @single_blas
    def _select_strength(self, Y: np.ndarray, lo, hi) -> tuple[float, dict[float, float]]:
        """ν of :data:`STRENGTH_GRID` with the smallest held-out ROM error (RMS, metres, per marker coordinate).

        ``CV_FOLDS`` contiguous parts of the ROM; from the middle of each, a
        block of up to ``CV_BLOCK`` frames becomes a noisy take (seeded) and
        is solved with the prior of the other parts, scored on the EM's
        per-frame posterior means clipped to the bounds.
        """
        N, L = Y.shape
        block = min(CV_BLOCK, N // CV_FOLDS)
        if block < CV_MIN_BLOCK:
            return FALLBACK_STRENGTH, {}
        sigma = TYPICAL_NOISE_MM / 1000.0
        rng = np.random.default_rng(0)
        inv_s2 = 1.0 / sigma**2
        AtA = self._gram() * inv_s2
        sq = np.zeros(len(STRENGTH_GRID))
        for f in range(CV_FOLDS):
            a, b = f * N // CV_FOLDS, (f + 1) * N // CV_FOLDS
            start = a + (b - a - block) // 2
            Wt = Y[start : start + block]
            B = Wt @ self.A_.T + rng.normal(scale=sigma, size=(block, self.A_.shape[0]))
            trial = type(self)(em_iter=self.em_iter)  # a subclass's own EM
            trial.A_ = self.A_
            trial.prior_mean_, trial.prior_cov_ = rom_prior(np.vstack([Y[:a], Y[b:]]), lo, hi)
            obs = np.ones(B.shape, dtype=bool)
            for i, nu in enumerate(STRENGTH_GRID):
                trial.prior_strength_ = nu
                M = trial._adapt_prior(B, obs, AtA, inv_s2)[2]
                if lo is not None:
                    M = np.clip(M, lo, hi)
                d = (M - Wt) @ self.A_.T
                sq[i] += float((d * d).mean())
        rms = np.sqrt(sq / CV_FOLDS)
        return float(STRENGTH_GRID[int(np.argmin(rms))]), {float(nu): float(r) for nu, r in zip(STRENGTH_GRID, rms)}

    @single_blas
    def solve(self, X: np.ndarray, *, W0: np.ndarray | None = None, polish: bool = True,
              tol: float | None = None) -> RigSolveResult:
        """Weights and the noise, prior and smoothness the solve used (``W0``, ``polish``: as in
        :meth:`BoundedLSQSolver.solve`; ``tol``: the smoothed solve's ADMM tolerance, by default
        :data:`SMOOTH_TOL` with the polish and :data:`QUICK_TOL` without). A ``W0`` (a refit's last answer)
        also starts the smoothed solve's dual."""
        B, obs, lo, hi = self._inputs(X)
        N, L = B.shape[0], self.A_.shape[1]
        sigma = self._noise(B)
        inv_s2 = 1.0 / sigma**2
        AtA = self._gram() * inv_s2
        mu, cov, M, Pc = self._adapt_prior(B, obs, AtA, inv_s2)
        lam = self._smoothness(M, Pc, AtA)
        prec = _inv_spd(cov)
        Hc = AtA + prec
        prior_r = prec @ mu
        if lam.any() and N >= 3:
            # the coupled problem is strictly convex: any feasible start reaches its one answer, so the
            # per-frame bounded solve before it is not needed (the EM's posterior means, clipped, start it)
            start = np.asarray(W0, dtype=np.float64) if W0 is not None else M if lo is None else np.clip(M, lo, hi)
            if tol is None:
                tol = SMOOTH_TOL if polish else QUICK_TOL
            W = self._smoothed(Hc, B, obs, prior_r, inv_s2, lam, lo, hi, start, polish, tol=tol, warm=W0 is not None)
        else:
            W = self._per_frame(Hc, B, obs, prec, prior_r, inv_s2, lo, hi, W0)
        return RigSolveResult(W, sigma, lam, mu, cov)

    def _noise(self, B: np.ndarray) -> float:
        """σ (metres): the one given, else estimated from the take's displacements ``B``."""
        L = self.A_.shape[1]
        if self.noise is not None:
            return float(self.noise)
        est = estimate_noise(self.A_, B)
        if not np.isfinite(est):
            est = estimate_noise_marginal(self.A_, B, self.prior_mean_, self.prior_cov_)
        if not np.isfinite(est):
            raise SolveError(
                f"cannot estimate the marker noise: no frame has more than {L} observed coordinates "
                "and none is complete; pass noise= in metres"
            )
        return max(est, NOISE_FLOOR)

    def _adapt_prior(self, B, obs, AtA, inv_s2):
        """EM for the take's Gaussian weight prior, with the ROM prior as an inverse-Wishart hyperprior."""
        mu0, cov0 = self.prior_mean_, self.prior_cov_
        mu, cov = mu0.copy(), cov0.copy()
        if np.isfinite(self._strength()):
            # start broad: from the ROM's covariance EM cannot grow a shape the ROM barely moved (its
            # posterior stays shrunk to the ROM's mean), however much the take uses it
            lo, hi = self._check_bounds()
            span = np.ones(len(mu)) if lo is None else np.broadcast_to(hi - lo, mu.shape)
            cov = cov + np.diag(np.where(np.isfinite(span), span, 1.0) ** 2 / 12.0)
        N, L = B.shape[0], self.A_.shape[1]
        nu = self._strength()
        iters = self.em_iter if np.isfinite(nu) else 0
        # the EM steps on an even subsample (sums scaled up to the take), the last E-step on every frame
        sub = np.arange(N) if N <= EM_FRAMES else np.unique(np.linspace(0, N - 1, EM_FRAMES).round().astype(np.intp))
        scale = N / sub.size
        complete = obs.all(1)
        AtB = ((B if complete.all() else np.where(obs, B, 0.0)) @ self.A_) * inv_s2

        def likelihood(part: np.ndarray) -> np.ndarray:
            """The likelihood precision ``A_oᵀA_o/σ²`` of each incomplete frame of ``part``."""
            Am = obs[part][:, :, None] * self.A_[None]
            return np.einsum("nmi,mj->nij", Am, self.A_) * inv_s2

        if iters:
            # A complete frame's posterior mean is (AᵀB_n/σ² + Σ⁻¹μ) P with one P for all of them, so the EM
            # steps need only their count, the mean of their AᵀB_n/σ² and the triangular factor R of the centred
            # rows (FᵀF = RᵀR, computed once): O(L³) a step, not O(N L²). Their scatter is then (R P)ᵀ(R P), a
            # Gram matrix, positive semi-definite to rounding as the frame-by-frame sum is, where P FᵀF P is not
            # (σ at its floor: AᵀA/σ² of order 1e14). Each incomplete frame has its own precision (also once).
            full = complete[sub]
            F = AtB[sub[full]]
            n = len(F)
            mean = F.mean(0) if n else np.zeros(L)
            root = np.linalg.qr(F - mean, mode="r") if n else np.zeros((0, L))
            sub_part = sub[~full]
            G = likelihood(sub_part) if sub_part.size else None
        for _ in range(iters):
            prec = _inv_spd(cov)
            Pc = _inv_spd(AtA + prec)
            b = prec @ mu
            m_full = (mean + b) @ Pc  # the complete frames' mean posterior mean
            total, P_sum = m_full * n, Pc * n
            if G is not None:
                Pn = np.linalg.inv(G + prec)
                M_p = np.einsum("nij,nj->ni", Pn, AtB[sub_part] + b)
                total, P_sum = total + M_p.sum(0), P_sum + Pn.sum(0)
            mu = (nu * mu0 + scale * total) / (nu + N)
            d = m_full - mu
            X = root @ Pc
            spread = X.T @ X + n * np.outer(d, d)  # Σ (M_n − μ)(M_n − μ)ᵀ over the frames
            if G is not None:
                dM = M_p - mu
                spread = spread + dM.T @ dM
            d0 = mu - mu0
            cov = (nu * (cov0 + np.outer(d0, d0)) + scale * (spread + P_sum)) / (nu + N)
            cov = (cov + cov.T) / 2.0
        # the last E-step on every frame, each posterior mean
        prec = _inv_spd(cov)
        Pc = _inv_spd(AtA + prec)
        b = prec @ mu
        M = (AtB + b) @ Pc
        part = np.flatnonzero(~complete)
        if part.size:
            G = G if iters and sub.size == N else likelihood(part)  # the EM steps' own when they saw every frame
            M[part] = np.einsum("nij,nj->ni", np.linalg.inv(G + prec), AtB[part] + b)
        return mu, cov, M, Pc

    def _strength(self) -> float:
        """ν in use: the fitted one, else the number given (a model saved before "auto" existed)."""
        nu = getattr(self, "prior_strength_", None)
        if nu is None:
            nu = FALLBACK_STRENGTH if self.prior_strength == "auto" else self.prior_strength
        return float(nu)

    def _smoothness(self, M: np.ndarray, Pc: np.ndarray, AtA: np.ndarray) -> np.ndarray:
        L = self.A_.shape[1]
        if self.smooth == "auto":
            if M.shape[0] < 3:
                return np.zeros(L)
            d2 = M[:-2] - 2.0 * M[1:-1] + M[2:]
            raw = (d2 * d2).mean(0)
            noise = 6.0 * np.diag(Pc @ AtA @ Pc)
            tau2 = np.maximum(raw - noise, SMOOTH_FLOOR * raw)
            tau2 = np.maximum(tau2, 1e-12)
            return 1.0 / tau2
        return np.full(L, float(self.smooth) * float(np.mean(np.diag(AtA))))


def _inv_spd(M: np.ndarray) -> np.ndarray:
    from scipy import linalg

    try:
        c = linalg.cho_factor(M)
    except linalg.LinAlgError:
        raise SolveError("a covariance matrix of the solve is not positive definite (degenerate ROM or rig)") from None
    out = linalg.cho_solve(c, np.eye(M.shape[0]))
    return (out + out.T) / 2.0
