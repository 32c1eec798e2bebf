"""Rigid head motion: per-frame rotations and translations, and the batched fits behind them.

Convention everywhere: a pose maps head (rig) coordinates to capture
coordinates, ``x_capture = R @ x_head + t``. Stabilising a take applies the
inverse, ``x_head = R.T @ (x_capture - t)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import LayoutError, MocapError

#: Euler orders a BVH joint can carry (rotation channels, applied left to right).
EULER_ORDERS = ("ZXY", "YXZ", "XYZ", "XZY", "YZX", "ZYX")


@dataclass(eq=False)
class RigidMotion:
    """Rigid motion over ``n_frames`` frames (``x_capture = R @ x_head + t``).

    Parameters
    ----------
    rotations : array of shape (n_frames, 3, 3)
        Proper rotation matrices.
    translations : array of shape (n_frames, 3)
        Metres.
    rate : float
        Frames per second, > 0.
    meta : dict
    """

    rotations: np.ndarray
    translations: np.ndarray
    rate: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        self.translations = np.asarray(self.translations, dtype=np.float64)
        self.rate = float(self.rate)
        n = self.rotations.shape[0] if self.rotations.ndim == 3 else -1
        if self.rotations.shape != (n, 3, 3) or self.translations.shape != (n, 3):
            raise MocapError(
                f"rigid motion: rotations must be (n, 3, 3) and translations (n, 3), "
                f"got {self.rotations.shape} and {self.translations.shape}"
            )
        if not np.isfinite(self.rate) or self.rate <= 0:
            raise MocapError(f"rigid motion: rate must be a positive number, got {self.rate}")

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    @classmethod
    def identity(cls, n_frames: int, rate: float, **meta: Any) -> "RigidMotion":
        return cls(np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy(), np.zeros((n_frames, 3)), rate, meta)

    @classmethod
    def from_euler(cls, angles_deg: np.ndarray, translations: np.ndarray, rate: float, *, order: str = "ZXY",
                   **meta: Any) -> "RigidMotion":
        """From Euler angles (degrees, one column per axis of ``order``, intrinsic) and translations (m)."""
        return cls(euler_to_matrix(angles_deg, order), translations, rate, meta)

    def euler(self, order: str = "ZXY", *, unwrap: bool = True) -> np.ndarray:
        """Euler angles in degrees (n_frames, 3), columns in ``order``; unwrapped over time by default."""
        return matrix_to_euler(self.rotations, order, unwrap=unwrap)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Head → capture coordinates: points (K, 3) or (n_frames, K, 3) → (n_frames, K, 3)."""
        P = np.asarray(points, dtype=np.float64)
        return np.einsum("nij,n...j->n...i", self.rotations, np.broadcast_to(P, (self.n_frames, *P.shape[-2:]))) + self.translations[:, None]

    def remove(self, points: np.ndarray) -> np.ndarray:
        """Capture → head coordinates (the stabilised points), (n_frames, K, 3)."""
        P = np.asarray(points, dtype=np.float64) - self.translations[:, None]
        return np.einsum("nji,nkj->nki", self.rotations, P)

    def inverse(self) -> "RigidMotion":
        Rt = self.rotations.transpose(0, 2, 1)
        return RigidMotion(Rt, -np.einsum("nij,nj->ni", Rt, self.translations), self.rate, dict(self.meta))

    def resample(self, rate: float) -> "RigidMotion":
        """The same motion at another rate: rotations slerped, translations linear (never past the last frame)."""
        from scipy.spatial.transform import Rotation, Slerp

        rate = float(rate)
        if not np.isfinite(rate) or rate <= 0:
            raise MocapError(f"rigid motion: rate must be a positive number, got {rate}")
        n = int(np.floor((self.n_frames - 1) * rate / self.rate + 1e-9)) + 1 if self.n_frames else 0
        t_old = np.arange(self.n_frames) / self.rate
        t_new = np.arange(n) / rate
        if self.n_frames < 2:
            return RigidMotion(self.rotations[:n].copy(), self.translations[:n].copy(), rate, dict(self.meta))
        R = Slerp(t_old, Rotation.from_matrix(self.rotations))(np.minimum(t_new, t_old[-1])).as_matrix()
        t = np.stack([np.interp(t_new, t_old, self.translations[:, k]) for k in range(3)], axis=1)
        return RigidMotion(R, t, rate, dict(self.meta, resampled_from=self.rate))

    def angle_deg(self) -> np.ndarray:
        """Rotation angle of every frame, degrees (n_frames,)."""
        tr = np.trace(self.rotations, axis1=1, axis2=2)
        return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))


def _check_order(order: str) -> str:
    order = str(order).upper()
    if order not in EULER_ORDERS:
        raise MocapError(f"Euler order must be one of {', '.join(EULER_ORDERS)}, got {order!r}")
    return order


def euler_to_matrix(angles_deg: np.ndarray, order: str = "ZXY") -> np.ndarray:
    """Rotation matrices (n, 3, 3) from intrinsic Euler angles in degrees (n, 3), e.g. ZXY → Rz @ Rx @ Ry."""
    from scipy.spatial.transform import Rotation

    A = np.atleast_2d(np.asarray(angles_deg, dtype=np.float64))
    return Rotation.from_euler(_check_order(order), A, degrees=True).as_matrix().reshape(-1, 3, 3)


def matrix_to_euler(rotations: np.ndarray, order: str = "ZXY", *, unwrap: bool = True) -> np.ndarray:
    """Intrinsic Euler angles in degrees (n, 3) of rotation matrices (n, 3, 3) (inverse of :func:`euler_to_matrix`)."""
    import warnings

    from scipy.spatial.transform import Rotation

    R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: scipy still returns a valid triple
        A = Rotation.from_matrix(R).as_euler(_check_order(order), degrees=True)
    return np.degrees(np.unwrap(np.radians(A), axis=0)) if unwrap and len(A) > 1 else A


#: Newton steps of the polar decomposition, and the orthogonality error that accepts its answer.
POLAR_STEPS, POLAR_TOL = 12, 1e-12


def _polar(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal polar factor of 3 × 3 matrices ``M`` (n, 3, 3) by scaled Newton steps ``X ← (γX + X⁻ᵀ/γ)/2``.

    Elementwise over the batch (cofactors by cross products): several times
    faster than a batched SVD of 3 × 3 matrices. Returns the factors and
    which frames converged (``M`` well conditioned, positive determinant).
    """
    X = M.copy()
    conv = np.zeros(len(M), dtype=bool)
    for _ in range(POLAR_STEPS):
        C = np.stack([np.cross(X[:, 1], X[:, 2]), np.cross(X[:, 2], X[:, 0]), np.cross(X[:, 0], X[:, 1])], axis=1)
        det = np.einsum("ni,ni->n", X[:, 0], C[:, 0])
        good = det > 0
        safe = np.where(good, det, 1.0)
        Xit = C / safe[:, None, None]  # X⁻ᵀ
        g = np.sqrt(np.sqrt((Xit * Xit).sum((1, 2)) / np.maximum((X * X).sum((1, 2)), 1e-300)))
        g = np.where(good & (g > 0), g, 1.0)
        X = np.where(good[:, None, None], 0.5 * (g[:, None, None] * X + Xit / g[:, None, None]), X)
        err = np.abs(np.einsum("nki,nkj->nij", X, X) - np.eye(3)).max((1, 2))
        conv = good & (err < POLAR_TOL)
        if conv.all():
            break
    return X, conv


def _nearest_rotation(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation nearest each ``M`` (n, 3, 3) (Kabsch: ``R = V diag(1, 1, d) Uᵀ`` of ``Mᵀ = U S Vᵀ``), and ok.

    The polar factor where it converges (a well-spread marker set: nearly
    every frame), the SVD for the rest (reflections, near-collinear markers).
    ``ok`` is False where the second singular value vanishes.
    """
    R, conv = _polar(M)
    ok = np.ones(len(M), dtype=bool)
    rest = np.flatnonzero(~conv)
    if rest.size:
        U, sv, Vt = np.linalg.svd(M[rest].transpose(0, 2, 1))
        V = Vt.transpose(0, 2, 1)
        Ut = U.transpose(0, 2, 1)
        d = np.sign(np.linalg.det(V @ Ut))
        d[d == 0] = 1.0
        V[:, :, 2] *= d[:, None]
        R[rest] = V @ Ut
        ok[rest] = sv[:, 1] > 1e-12 * np.maximum(sv[:, 0], 1e-300)
    return R, ok


def weighted_kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted rigid fit (no scale): ``R, t`` minimising ``sum w |R s + t - x|^2`` per frame.

    Parameters
    ----------
    source : array of shape (K, 3) or (n, K, 3)
    target : array of shape (n, K, 3)
        NaN entries must carry weight 0.
    weights : array of shape (n, K), >= 0

    Returns
    -------
    R (n, 3, 3), t (n, 3), ok (n,) — ``ok`` is False where fewer than 3
    markers carry weight or they are collinear (R = I, t = 0 there).
    """
    X = np.asarray(target, dtype=np.float64)
    n, K, _ = X.shape
    S = np.asarray(source, dtype=np.float64)
    W = np.asarray(weights, dtype=np.float64)
    bad = ~np.isfinite(X).all(-1) | ~np.isfinite(S).all(-1)
    if bad.any():
        W = np.where(bad, 0.0, W)
        X = np.where(bad[..., None], 0.0, X)
        S = np.where(bad[..., None], 0.0, np.broadcast_to(S, X.shape))
    sw = W.sum(1)
    safe = np.where(sw > 0, sw, 1.0)[:, None]
    Wn = W / safe  # normalised weights: centroids and cross-covariance in one pass each
    sbar = Wn @ S if S.ndim == 2 else np.einsum("nk,nkx->nx", Wn, S)
    xbar = np.einsum("nk,nkx->nx", Wn, X)
    if S.ndim == 2:
        H = np.matmul(S.T, Wn[..., None] * X) - sbar[:, :, None] * xbar[:, None, :]
    else:
        H = np.einsum("nk,nki,nkj->nij", Wn, S, X) - sbar[:, :, None] * xbar[:, None, :]
    R, ok = _nearest_rotation(H.transpose(0, 2, 1))
    t = xbar - np.einsum("nij,nj->ni", R, sbar)
    ok &= (W > 0).sum(1) >= 3
    R[~ok] = np.eye(3)
    t[~ok] = 0.0
    return R, t, ok


# -- capture → rig similarities (calibrate) -------------------------------------------
@dataclass(frozen=True)
class Similarity:
    """``y = scale * R @ x + t``: capture → rig coordinates."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        P = np.asarray(points, dtype=np.float64)
        return self.scale * P @ self.rotation.T + self.translation

    def to_dict(self) -> dict[str, Any]:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation_m": self.translation.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Similarity":
        R = np.asarray(data["rotation"], dtype=np.float64)
        t = np.asarray(data["translation_m"], dtype=np.float64)
        s = float(data["scale"])
        if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all() and s > 0):
            raise LayoutError("similarity: needs a scale > 0, a 3 x 3 rotation and 3 translation numbers")
        return cls(s, R, t)

    def inverse(self) -> "Similarity":
        return Similarity(1.0 / self.scale, self.rotation.T, -self.rotation.T @ self.translation / self.scale)


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, *,
            scale: bool = True) -> Similarity:
    """Weighted least-squares similarity (Umeyama 1991) taking ``source`` (n, 3) onto ``target`` (n, 3)."""
    X = np.asarray(source, dtype=np.float64)
    Y = np.asarray(target, dtype=np.float64)
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    if X.shape != Y.shape or X.ndim != 2 or X.shape[1] != 3 or w.shape != (len(X),):
        raise LayoutError(f"similarity fit: source {X.shape}, target {Y.shape} and weights {w.shape} do not match")
    if (w > 0).sum() < 3:
        raise LayoutError("similarity fit: needs at least 3 point pairs")
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    H = (Xc * w[:, None]).T @ Yc
    U, sv, Vt = np.linalg.svd(H)
    if sv[1] < 1e-9 * max(sv[0], 1e-300):
        raise LayoutError("similarity fit: the points are collinear (give at least 3 points not on one line)")
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    S = np.diag([1.0, 1.0, d])
    R = Vt.T @ S @ U.T
    var = float((w * (Xc**2).sum(1)).sum())
    s = float((sv * np.diag(S)).sum() / var) if scale and var > 0 else 1.0
    return Similarity(s, R, my - s * R @ mx)
