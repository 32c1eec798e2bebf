"""Rigid head motion: per-frame rotations and translations, and the batched fits behind them.

Convention everywhere: a pose maps head (rig) coordinates to capture
coordinates, ``x_capture = R @ x_head + t``. Stabilising a take applies the
inverse, ``x_head = R.T @ (x_capture - t)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .linalg import finite_points
from .errors import LayoutError, MocapError

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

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
        return np.matmul(P, self.rotations)  # row-vector form of Rᵀ(x − t); batched 3 × 3 einsum is ~6× slower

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
    from scipy.spatial.transform import Rotation

    return rotation_to_euler(Rotation.from_matrix(np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)), order,
                             unwrap=unwrap)


def rotation_to_euler(rotations: Rotation, order: str = "ZXY", *, unwrap: bool = True) -> np.ndarray:
    """:func:`matrix_to_euler` of a scipy ``Rotation`` (of several), for a caller that already holds one."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: scipy still returns a valid triple
        A = rotations.as_euler(_check_order(order), degrees=True).reshape(-1, 3)
    return np.degrees(np.unwrap(np.radians(A), axis=0)) if unwrap and len(A) > 1 else A


#: Newton steps on the characteristic polynomial (QCP), and the relative change that stops them.
QCP_STEPS, QCP_TOL = 50, 1e-11
#: Largest residual ``‖(N − λI) q‖`` (relative to the spread) at which the quaternion is accepted; the SVD does the rest.
QCP_ACCEPT = 1e-9


def _det3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Determinants of the 3 × 3 matrices with rows a, b, c (each (3, n)), elementwise over n."""
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def _det4(N: np.ndarray) -> np.ndarray:
    """Determinants of the 4 × 4 matrices ``N`` (4, 4, n), elementwise over n: the Laplace expansion along rows
    0 and 1 (six products of 2 × 2 minors), as QCP computes its constant term; LAPACK's batched LU (numpy's
    ``det``) costs ten times more on a window of frames."""
    def minors(r: int) -> dict[tuple[int, int], np.ndarray]:
        return {(i, j): N[r, i] * N[r + 1, j] - N[r, j] * N[r + 1, i] for i in range(4) for j in range(i + 1, 4)}

    a, b = minors(0), minors(2)
    return (a[0, 1] * b[2, 3] - a[0, 2] * b[1, 3] + a[0, 3] * b[1, 2]
            + a[1, 2] * b[0, 3] - a[1, 3] * b[0, 2] + a[2, 3] * b[0, 1])


def _qcp(H: np.ndarray, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations ``R`` maximising ``tr(R H)`` for cross-covariances ``H = Σ w s xᵀ`` (n, 3, 3), and which are sure.

    Horn's quaternion form (the rotation is the top eigenvector of a 4 × 4
    symmetric matrix N) with Theobald's QCP: the top eigenvalue by Newton
    steps on N's characteristic polynomial from ``e0`` (an upper bound of
    it: from above, Newton's steps fall monotonically onto it), the eigenvector as the
    generalised cross product of three rows of ``N − λI``. Elementwise over
    the frames, no per-frame LAPACK call: several times faster than a batched
    SVD. Frames whose quaternion does not solve ``(N − λI) q = 0`` to
    :data:`QCP_ACCEPT` (collinear markers, a double top eigenvalue) are not sure.
    """
    n = H.shape[0]
    S = H.reshape(n, 9).T
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = S
    N = np.empty((4, 4, n))
    N[0, 0] = sxx + syy + szz
    N[0, 1] = N[1, 0] = syz - szy
    N[0, 2] = N[2, 0] = szx - sxz
    N[0, 3] = N[3, 0] = sxy - syx
    N[1, 1] = sxx - syy - szz
    N[1, 2] = N[2, 1] = sxy + syx
    N[1, 3] = N[3, 1] = szx + sxz
    N[2, 2] = -sxx + syy - szz
    N[2, 3] = N[3, 2] = syz + szy
    N[3, 3] = -sxx - syy + szz
    c2 = -2.0 * (S * S).sum(0)
    c1 = -8.0 * _det3(S[0:3], S[3:6], S[6:9])
    c0 = _det4(N)
    lam = np.array(e0, dtype=np.float64)
    act = np.arange(n)
    for _ in range(QCP_STEPS):
        l, a2, a1 = lam[act], c2[act], c1[act]
        l2 = l * l
        p = (l2 + a2) * l2 + a1 * l + c0[act]
        dp = 4.0 * l2 * l + 2.0 * a2 * l + a1
        new = l - p / np.where(dp != 0, dp, 1.0)
        lam[act] = new
        act = act[np.abs(new - l) > QCP_TOL * np.abs(new)]
        if act.size == 0:
            break
    M = N.copy()
    for i in range(4):
        M[i, i] -= lam
    q = np.zeros((4, n))
    qn = np.zeros(n)
    for skip in range(4):  # the null vector from the three other rows; the largest of the four candidates
        a, b, c = (M[r] for r in range(4) if r != skip)
        cand = np.stack([(-1.0) ** i * _det3(a[cols], b[cols], c[cols])
                         for i, cols in enumerate(([1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]))])
        size = (cand * cand).sum(0)
        bigger = size > qn
        q[:, bigger], qn[bigger] = cand[:, bigger], size[bigger]
    q /= np.sqrt(np.where(qn > 0, qn, 1.0))
    w, x, y, z = q
    R = np.empty((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = 2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
    resid = np.sqrt(sum((M[i] * q).sum(0) ** 2 for i in range(4)))
    sure = (qn > 0) & np.isfinite(resid) & (resid <= QCP_ACCEPT * np.maximum(e0, 1e-300))
    return R, sure


def _nearest_rotation(H: np.ndarray, e0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R maximising ``tr(R H)`` for each cross-covariance ``H`` (n, 3, 3), and ok.

    QCP where it is sure (a well-spread marker set: nearly every frame), the
    SVD for the rest (Kabsch: ``R = V diag(1, 1, d) Uᵀ`` of ``H = U S Vᵀ``).
    ``ok`` is False where the second singular value vanishes.
    """
    R, sure = _qcp(H, e0)
    M = np.matmul(H.transpose(0, 2, 1), H)
    tr = np.trace(M, axis1=1, axis2=2)
    pairs = 0.5 * (tr * tr - (M * M).sum((1, 2)))  # Σ σi² σj²: about 0 when the markers are collinear
    sure &= pairs > 1e-20 * tr * tr  # a rotation about their line is free: the SVD says so
    ok = np.ones(len(H), dtype=bool)
    rest = np.flatnonzero(~sure)
    if rest.size:
        U, sv, Vt = np.linalg.svd(H[rest])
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
    for masked in (False, True):
        if masked:  # a NaN or inf sample, even of weight 0, made a centroid non-finite: leave those points out
            bad = ~finite_points(X) | ~finite_points(S)
            W = np.where(bad, 0.0, W)
            X = np.where(bad[..., None], 0.0, X)
            S = np.where(bad[..., None], 0.0, np.broadcast_to(S, X.shape))
        sw = W.sum(1)
        safe = np.where(sw > 0, sw, 1.0)[:, None]
        Wn = W / safe  # normalised weights: centroids and cross-covariance in one pass each
        xbar = np.matmul(Wn[:, None, :], X)[:, 0]  # a batched product: ~8× faster than WX.sum(1) over the middle axis
        sbar = Wn @ S if S.ndim == 2 else np.matmul(Wn[:, None, :], S)[:, 0]
        # every sample finite ⟺ both centroids finite (0·NaN is NaN): the check costs (n, 3), not two (n, K, 3) passes
        if masked or (np.isfinite(xbar).all() and np.isfinite(sbar).all()):
            break
    WX = Wn[..., None] * X
    if S.ndim == 2:
        H = np.matmul(S.T, WX) - sbar[:, :, None] * xbar[:, None, :]
    else:
        H = np.matmul(S.transpose(0, 2, 1), WX) - sbar[:, :, None] * xbar[:, None, :]
    # QCP's start: the top eigenvalue, σ1 + σ2 ± σ3 of H, is at most √3 ‖H‖_F
    e0 = np.sqrt(3.0 * (H * H).sum((1, 2)))
    R, ok = _nearest_rotation(H, e0)
    t = xbar - np.einsum("nij,nj->ni", R, sbar)
    ok &= np.count_nonzero(W > 0, axis=1) >= 3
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
