"""Head stabilisation: remove the rigid head motion from a take before solving.

Per frame, a robust rigid fit (Kabsch, no scale) of the stabilisation markers
to their neutral positions. Brow raises move forehead markers, so the fit is
iteratively reweighted with Tukey's biweight (markers that moved away from
the rigid pattern get zero weight), from a start that needs no fit: markers
whose distances to the others changed are down-weighted, since rigid motion
keeps distances. This holds while fewer than half of the markers move.
Optional Huber steps first suit starts far from the answer. Frames where fewer than ``min_markers`` stabilisation markers
are seen fall back to every visible marker with the same reweighting (the
quasi-rigid ones dominate). All frames are fitted at once (batched SVD).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..linalg import finite_points, point_norms, point_sq_norms
from ..errors import MocapError
from ..markers import MarkerTake
from ..pose import RigidMotion, weighted_kabsch

#: Tukey biweight and Huber tuning constants (95 % efficiency under Gaussian noise).
TUKEY_C = 4.685
HUBER_K = 1.345


@dataclass(eq=False)
class Stabilised:
    """Result of :func:`stabilise`.

    Attributes
    ----------
    positions : array (n_frames, n_markers, 3)
        Markers in head (reference) coordinates, metres; NaN where missing or
        where no fit was possible.
    motion : RigidMotion
        The head pose per frame (``x_capture = R @ x_head + t``); NaN where
        no fit was possible.
    residual_mm : array (n_frames,)
        Robust RMS distance (mm) of the markers used in the fit to their
        neutral positions, weighted by the final weights; NaN without a fit.
    weights : array (n_frames, n_markers)
        Final weights (0 = rejected or not used).
    valid : array (n_frames,)
        A fit was possible.
    fallback : array (n_frames,)
        Frames fitted on all visible markers (too few stabilisation markers).
    """

    positions: np.ndarray
    motion: RigidMotion
    residual_mm: np.ndarray
    weights: np.ndarray
    valid: np.ndarray
    fallback: np.ndarray

    def summary(self) -> dict[str, float]:
        """Figures for a report: residual median / 95th percentile / max (mm), frames without a fit."""
        r = self.residual_mm[self.valid]
        if r.size == 0:
            return {"frames": int(self.valid.size), "unfitted": int(self.valid.size)}
        return {
            "frames": int(self.valid.size),
            "unfitted": int((~self.valid).sum()),
            "fallback": int(self.fallback.sum()),
            "residual_median_mm": float(np.median(r)),
            "residual_p95_mm": float(np.percentile(r, 95)),
            "residual_max_mm": float(r.max()),
        }


def _tukey(r: np.ndarray, c: np.ndarray) -> np.ndarray:
    u = r / c
    return np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)


def _huber(r: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.where(r <= c, 1.0, c / np.maximum(r, 1e-300))


def lower_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per row, the lower median of the masked values (the ⌈m/2⌉-th smallest of m); NaN for empty rows.

    The lower median stays at the good values as long as at most half of
    them are outliers, even for the small even counts of a few markers.
    """
    v = np.sort(np.where(mask, values, np.inf), axis=-1)
    m = mask.sum(-1)
    idx = np.maximum((m - 1) // 2, 0)
    out = np.take_along_axis(v, idx[..., None], axis=-1)[..., 0]
    return np.where(m > 0, out, np.nan)


def _robust_scale(r: np.ndarray, mask: np.ndarray, floor: float) -> np.ndarray:
    """Per-frame 1.4826 × lower-median residual over the used markers (at least ``floor``)."""
    med = lower_median(r, mask)
    return np.maximum(1.4826 * np.where(np.isfinite(med), med, floor), floor)[:, None]


def distance_consistency(reference: np.ndarray, observed: np.ndarray, used: np.ndarray, *, chunk: int = 1024) -> np.ndarray:
    """Per frame and marker, the lower-median change (m) of its distances to the other used markers.

    Rigid motion keeps distances, so markers that deformed away from the
    rigid pattern (a forehead marker in a brow raise) score high whatever the
    head pose: a starting point for the robust fit that needs no fit.
    """
    n, K, _ = observed.shape
    D0 = np.linalg.norm(reference[:, None] - reference[None], axis=-1)
    out = np.full((n, K), np.nan)
    off_diag = ~np.eye(K, dtype=bool)
    for s in range(0, n, chunk):
        X = np.where(used[s : s + chunk, :, None], observed[s : s + chunk], 0.0)
        u = used[s : s + chunk]
        dev = np.abs(np.linalg.norm(X[:, :, None] - X[:, None], axis=-1) - D0)
        pair = u[:, :, None] & u[:, None, :] & off_diag
        out[s : s + chunk] = lower_median(dev, pair)
    return np.where(used, out, np.nan)


def _initial_weights(reference: np.ndarray, observed: np.ndarray, used: np.ndarray, floor: float) -> np.ndarray:
    score = distance_consistency(reference, observed, used)
    ok = used & np.isfinite(score)
    scale = _robust_scale(np.nan_to_num(score, nan=0.0), ok, floor)
    w = np.where(ok, _tukey(np.nan_to_num(score, nan=np.inf), TUKEY_C * scale), 0.0)
    few = (w > 0).sum(1) < 3
    w[few] = used[few]
    return w


def robust_rigid_fit(reference: np.ndarray, observed: np.ndarray, mask: np.ndarray, *, huber_steps: int = 0,
                     tukey_steps: int = 8, noise_floor: float = 1e-5, tol: float = 1e-2,
                     init: str = "distances") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IRLS rigid fit of ``reference`` (K, 3) onto ``observed`` (n, K, 3) over markers in ``mask`` (n, K).

    ``init="distances"`` starts from :func:`distance_consistency` (O(K²) per
    frame: safe when up to half the markers move); ``"plain"`` from one
    unweighted fit (O(K): for markers chosen to barely move, such as the
    rig's quietest ones).

    Returns R (n, 3, 3), t (n, 3), final weights (n, K) and ok (n,).
    ``noise_floor`` (metres) bounds the robust scale from below, so a noise-free
    take does not reject markers for micrometre residuals. A frame stops
    iterating once no weight changes by more than ``tol``: most frames need
    one or two refits, so the batched SVDs shrink as the fit converges.
    """
    used = mask & finite_points(observed)
    X = np.where(used[..., None], observed, 0.0)
    W = _initial_weights(reference, X, used, noise_floor) if init == "distances" else used.astype(np.float64)
    R, t, ok = weighted_kabsch(reference, X, W)
    active = np.arange(X.shape[0])
    for step in range(huber_steps + tukey_steps):
        Xa, ua = X[active], used[active]
        r = point_norms(np.matmul(reference, R[active].transpose(0, 2, 1)) + t[active, None] - Xa)
        scale = _robust_scale(r, ua, noise_floor)
        w = _huber(r, HUBER_K * scale) if step < huber_steps else _tukey(r, TUKEY_C * scale)
        w = np.where(ua, w, 0.0)
        few = (w > 0).sum(1) < 3  # reweighting left too few markers: back to all of them
        w[few] = ua[few]
        moved = np.abs(w - W[active]).max(1) > tol
        W[active] = w
        active = active[moved]
        if active.size == 0:
            break
        R[active], t[active], ok[active] = weighted_kabsch(reference, X[active], W[active])
    return R, t, W, ok


def _fit_columns(ref: np.ndarray, X: np.ndarray, use: np.ndarray, cols: np.ndarray, frames: np.ndarray,
                 R: np.ndarray, t: np.ndarray, W: np.ndarray, ok: np.ndarray, **fit: Any) -> None:
    """Fit ``frames`` on the marker columns ``cols`` only, writing into R, t, W, ok."""
    if frames.size == 0 or cols.size == 0:
        return
    sub = np.ix_(frames, cols)
    r, tt, w, good = robust_rigid_fit(ref[cols], X[sub], use[sub], **fit)
    R[frames], t[frames], ok[frames] = r, tt, good
    W[sub] = w


def rigid_poses(X: np.ndarray, reference: np.ndarray, mask: np.ndarray, *, min_markers: int = 3,
                noise_floor_mm: float = 0.01, huber_steps: int = 0, tukey_steps: int = 8,
                init: str = "distances") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The head poses :func:`stabilise` finds, without the stabilised positions and residuals it adds.

    ``X`` (n, K, 3) metres, NaN = missing; ``reference`` (K, 3); ``mask`` (K,)
    the stabilisation markers. Returns R (n, 3, 3) and t (n, 3), NaN where
    there is no fit, the final weights (n, K), ok (n,) and fallback (n,):
    the frames that saw fewer than ``min_markers`` stabilisation markers and
    were fitted on every visible marker.
    """
    if min_markers < 3:
        raise MocapError(f"stabilise: min_markers must be at least 3, got {min_markers}")
    if init not in ("distances", "plain"):
        raise MocapError(f"stabilise: init must be 'distances' or 'plain', got {init!r}")
    seen = finite_points(X)
    fallback = (seen & mask).sum(1) < min_markers
    n, K = X.shape[:2]
    R, t = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    W, ok = np.zeros((n, K)), np.zeros(n, dtype=bool)
    fit = {"huber_steps": huber_steps, "tukey_steps": tukey_steps, "noise_floor": noise_floor_mm * 1e-3, "init": init}
    # most frames see their stabilisation markers: fit those on the stable columns only
    _fit_columns(reference, X, seen, np.flatnonzero(mask), np.flatnonzero(~fallback), R, t, W, ok, **fit)
    _fit_columns(reference, X, seen, np.arange(K), np.flatnonzero(fallback), R, t, W, ok, **fit)
    R[~ok] = np.nan  # no pose rather than a made-up one: writers refuse NaN, callers can interpolate
    t[~ok] = np.nan
    return R, t, W, ok, fallback & ok


def stabilise(take: MarkerTake | np.ndarray, reference: np.ndarray, stable: np.ndarray | list[str] | None = None, *,
              min_markers: int = 3, rate: float | None = None, noise_floor_mm: float = 0.01,
              huber_steps: int = 0, tukey_steps: int = 8, init: str = "distances") -> Stabilised:
    """Remove the rigid head motion from marker trajectories.

    Parameters
    ----------
    take : MarkerTake or array of shape (n_frames, n_markers, 3)
        Metres, NaN = missing.
    reference : array of shape (n_markers, 3)
        Neutral marker positions in head coordinates (e.g. ``layout.positions(rig)``).
    stable : boolean mask (n_markers,), labels, or None
        The stabilisation markers (head band, forehead, temples, nose
        bridge). None: every marker (reweighting keeps the quasi-rigid ones).
    min_markers : int, default=3
        Fewer visible stabilisation markers than this → that frame is fitted
        on all visible markers (``fallback``).
    noise_floor_mm : float, default=0.01
        Smallest robust scale: residuals below a few times this are never rejected.
    init : {"distances", "plain"}
        Start of the reweighting (:func:`robust_rigid_fit`).
    """
    if isinstance(take, MarkerTake):
        X, labels, rate = take.positions, take.labels, take.rate
    else:
        X, labels = np.asarray(take, dtype=np.float64), None
        rate = 1.0 if rate is None else rate
    ref = np.asarray(reference, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3 or ref.shape != (X.shape[1], 3):
        raise MocapError(f"stabilise: positions (n, K, 3) and reference (K, 3) do not match: {X.shape} and {ref.shape}")
    if not np.isfinite(ref).all():
        raise MocapError("stabilise: reference positions must be finite")
    K = X.shape[1]
    if stable is None:
        mask = np.ones(K, dtype=bool)
    elif len(stable) and isinstance(next(iter(stable)), str):
        if labels is None:
            raise MocapError("stabilise: stabilisation markers given by label need a MarkerTake")
        unknown = [s for s in stable if s not in labels]
        if unknown:
            raise MocapError(f"stabilise: no markers labelled {unknown}")
        mask = np.isin(labels, list(stable))
    else:
        mask = np.asarray(stable, dtype=bool)
        if mask.shape != (K,):
            raise MocapError(f"stabilise: stable mask must have {K} entries, got {mask.shape}")
    R, t, W, ok, fallback = rigid_poses(X, ref, mask, min_markers=min_markers, noise_floor_mm=noise_floor_mm,
                                        huber_steps=huber_steps, tukey_steps=tukey_steps, init=init)
    motion = RigidMotion(R, t, rate, {"method": "irls-tukey", "stable": int(mask.sum())})
    out = motion.remove(X)
    pred = np.matmul(ref, np.nan_to_num(R).transpose(0, 2, 1)) + np.nan_to_num(t)[:, None]
    r2 = np.where(W > 0, point_sq_norms(pred - X), 0.0)  # a weight is > 0 only on a seen marker: NaN is not picked
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.sqrt((W * r2).sum(1) / W.sum(1)) * 1e3
    res[~ok] = np.nan
    return Stabilised(out, motion, res, W, ok, fallback)


# -- head markers from the motion ---------------------------------------------------
#: Pairs whose distance varies by more than this (mm, 95th percentile of |d - median d|) are not rigid.
RIGID_MM = 1.0
#: A marker seen in fewer than this share of the frames is never a head marker.
MIN_HEAD_VISIBILITY = 0.5
#: Pairs seen together in fewer frames than this (and than 10 % of the take) are not judged.
MIN_PAIR_FRAMES = 20
#: Stiffest pairs the head group is grown from.
SEEDS = 10
#: Name hints of head (stabilisation) markers, as vendors spell them: a tie-break only.
HEAD_HINTS = ("head", "hd", "root", "stab", "skull", "cap", "band", "hat", "rfhd", "lfhd", "rbhd", "lbhd")


@dataclass(eq=False)
class RigidGroup:
    """Result of :func:`rigid_group`: the head markers found from the motion, and why.

    Attributes
    ----------
    members : list of int
        Column indices of the group (empty when no rigid group of 3 was found).
    spread_mm : array (K, K)
        95th percentile of each pair's distance change (NaN: never judged).
    visibility : array (K,)
        Share of the frames each column is seen in.
    reason : str
    """

    members: list[int]
    spread_mm: np.ndarray
    visibility: np.ndarray
    reason: str


def pair_spread(positions: np.ndarray, *, min_frames: int = MIN_PAIR_FRAMES) -> np.ndarray:
    """Per pair of columns (K, K), the 95th percentile (mm) of how far their distance strays from its median.

    Rigid motion keeps distances; gaps are ignored (each pair over the frames
    that see both); pairs seen together in fewer than ``min_frames`` frames are NaN.
    """
    X = np.asarray(positions, dtype=np.float64)
    n, K, _ = X.shape
    out = np.full((K, K), np.nan)
    seen = np.isfinite(X[..., 0])
    for i in range(K):
        both = seen[:, i, None] & seen[:, i + 1 :]
        d = np.linalg.norm(X[:, i, None] - X[:, i + 1 :], axis=-1)
        d = np.where(both, d, np.nan)
        ok = both.sum(0) >= min_frames
        if not ok.any():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(d[:, ok], axis=0)
            s = np.nanpercentile(np.abs(d[:, ok] - med), 95, axis=0) * 1e3
        cols = np.flatnonzero(ok) + i + 1
        out[i, cols] = out[cols, i] = s
    np.fill_diagonal(out, 0.0)
    return out


def _grow(spread: np.ndarray, seed: tuple[int, int], limit: float) -> list[int]:
    """A group grown from a seed pair: each step adds the marker whose worst spread to the group is smallest."""
    group = list(seed)
    worst = np.fmax(spread[seed[0]], spread[seed[1]])
    worst = np.where(np.isnan(spread[seed[0]]) | np.isnan(spread[seed[1]]), np.inf, worst)
    worst[group] = np.inf
    while True:
        k = int(np.argmin(worst))
        if not worst[k] <= limit:
            return group
        group.append(k)
        row = np.where(np.isnan(spread[k]), np.inf, spread[k])
        worst = np.maximum(worst, row)
        worst[group] = np.inf


def rigid_group(positions: np.ndarray, labels: list[str], *, rigid_mm: float = RIGID_MM,
                min_visibility: float = MIN_HEAD_VISIBILITY, exclude: np.ndarray | None = None) -> RigidGroup:
    """The head markers of a take: the largest group of columns that stay rigid with each other.

    Candidates are seen in at least ``min_visibility`` of the frames. Groups
    grow from each of the :data:`SEEDS` stiffest pairs, adding the marker
    whose worst distance change to the group is smallest while it stays
    within ``rigid_mm`` (so a cap or band, rigid to the noise, comes in
    first); the largest group wins, then the one with more head-like names
    (:data:`HEAD_HINTS`), then the stiffer one.
    """
    import fnmatch

    X = np.asarray(positions, dtype=np.float64)
    n, K, _ = X.shape
    vis = np.isfinite(X[..., 0]).mean(0) if n else np.zeros(K)
    spread = pair_spread(X, min_frames=max(MIN_PAIR_FRAMES, int(0.1 * n)))
    cand = vis >= min_visibility
    if exclude is not None:
        cand &= ~np.asarray(exclude, dtype=bool)
    idx = np.flatnonzero(cand)
    if idx.size < 3:
        return RigidGroup([], spread, vis, f"fewer than 3 markers are seen in {min_visibility:.0%} of the frames")
    sub = spread[np.ix_(idx, idx)].copy()
    np.fill_diagonal(sub, np.nan)
    iu = np.triu_indices(idx.size, 1)
    order = np.argsort(np.nan_to_num(sub[iu], nan=np.inf))[:SEEDS]
    seeds = [(int(iu[0][o]), int(iu[1][o])) for o in order if sub[iu][o] <= rigid_mm]
    np.fill_diagonal(sub, 0.0)
    groups = [g for g in {tuple(sorted(_grow(sub, sd, rigid_mm))) for sd in seeds} if len(g) >= 3]
    groups = [list(g) for g in groups]
    if not groups:
        return RigidGroup([], spread, vis, f"no 3 markers keep their distances within {rigid_mm:g} mm")

    def hints(g: list[int]) -> int:
        return sum(any(fnmatch.fnmatch(labels[idx[i]].casefold(), f"*{h}*") for h in HEAD_HINTS) for i in g)

    def stiffness(g: list[int]) -> float:
        sub = spread[np.ix_(idx[g], idx[g])]
        return float(np.nanmean(sub[~np.eye(len(g), dtype=bool)]))

    best = max(groups, key=lambda g: (len(g), hints(g), -stiffness(g)))
    members = sorted(int(idx[i]) for i in best)
    why = (f"the largest rigid group ({len(members)} markers keep their distances within {rigid_mm:g} mm, "
           f"worst pair {np.nanmax(spread[np.ix_(members, members)]):.2f} mm)")
    return RigidGroup(members, spread, vis, why)


# -- pose refinement: every marker, the rig's expression space projected out ------------------
#: Ridge term of the expression space behind the pose refinement (relative to the mean diagonal of AᵀA).
POSE_ALPHA = 1e-5
#: Gauss-Newton steps of the pose refinement at most. Only the rotation is non-linear: what a step leaves is of
#: the order of its angle squared times the markers' lever arm, and of its angle times its translation (the turn
#: is linearised where the markers were before the step moved them). A frame whose step turned it by less than
#: :data:`POSE_STEP_TOL_RAD` and whose angle times translation is below :data:`POSE_STEP_TOL_M` (a tenth of the
#: least jitter of a marker capture) is done: one step for nearly every frame of a take; a 0.2° turn with a
#: 17 mm shift took one step and was left 0.05 mm off.
POSE_STEPS = 10
POSE_STEP_TOL_RAD = 5e-3
POSE_STEP_TOL_M = 1e-5
#: After the refinement, a marker farther than this many robust scales of its frame's residuals (and than
#: :data:`POSE_OUTLIER_FLOOR_M`) from the rig's best expression is an outlier (a ghost, a swapped label): its frame
#: is refined again without it. Tukey's usual cut for a normal residual's robust scale.
POSE_OUTLIER_K = 4.685
POSE_OUTLIER_FLOOR_M = 1e-3
#: Fewest markers a frame is refined on once its outliers are left out (else it keeps the first fit's pose).
POSE_MIN_MARKERS = 6


@dataclass(frozen=True)
class PoseBasis:
    """The layout's expression space, factored for :func:`refine_poses`.

    ``Q = C⁻¹ Aᵀ`` with ``C Cᵀ = AᵀA + λI`` and ``A`` (3K, L) the marker deltas,
    so ``QᵀQ`` projects marker offsets onto what the rig's shapes can explain.
    ``Q`` is kept in float32: the products with it dominate the cost, and
    their rounding (1e-7 relative) is far below marker noise.
    """

    neutral: np.ndarray
    Q: np.ndarray
    Q_by_axis: np.ndarray
    Q_sums: np.ndarray
    deltas: np.ndarray
    alpha: float

    @classmethod
    def of(cls, neutral: np.ndarray, deltas: np.ndarray, alpha: float = POSE_ALPHA) -> "PoseBasis":
        from scipy import linalg

        L = deltas.shape[0]
        A = deltas.reshape(L, -1).T
        G = A.T @ A
        G += alpha * max(np.trace(G) / max(L, 1), 1e-30) * np.eye(L)
        Q = linalg.solve_triangular(linalg.cholesky(G, lower=True), A.T, lower=True)
        by_axis = np.concatenate([Q[:, c::3] for c in range(3)], axis=0)  # (3L, K): x, y, z blocks
        sums = np.stack([Q[:, c::3].sum(1) for c in range(3)], axis=1)  # (L, 3)
        return cls(np.asarray(neutral, dtype=np.float64), Q.astype(np.float32), by_axis.astype(np.float32), sums,
                   np.asarray(deltas), alpha)

    def subset(self, keep: np.ndarray) -> "PoseBasis":
        """The same expression space seen by the markers ``keep`` (K,) only."""
        return PoseBasis.of(self.neutral[keep], self.deltas[:, keep], self.alpha)


def _pose_step(S: np.ndarray, basis: PoseBasis) -> np.ndarray:
    """One Gauss-Newton step (n, 6): rotation vector and head-frame translation that best explain
    complete head-frame markers ``S`` (n, K, 3) as the neutral plus any expression of the rig.

    Minimises ``eᵀ M e`` over a rigid correction, ``e = s − x0`` and ``M = I − QᵀQ``
    the residual after the best (ridge) blendshape fit: the expression is
    projected out, so markers that move with the face (a forehead in a brow
    raise) no longer pull the head pose. All frames at once, closed-form
    Jacobian blocks, one batched 6 × 6 solve; products with ``Q`` in float32,
    sums in float64.
    """
    n, K, _ = S.shape
    Lq = basis.Q.shape[0]
    St = np.ascontiguousarray(S.transpose(0, 2, 1))  # (n, 3, K)
    x0 = basis.neutral
    Qe = (S.reshape(n, -1).astype(np.float32) @ basis.Q.T).astype(np.float64) - x0.reshape(-1) @ basis.Q.T.astype(np.float64)
    p = (St.reshape(n * 3, K).astype(np.float32) @ basis.Q_by_axis.T).reshape(n, 3, 3, Lq)  # p[:, c, d] = s_c Q_dᵀ
    Qr = np.empty((n, 3, Lq), dtype=np.float32)  # rotation columns of Q·J; the translation ones are −Q_sums
    Qr[:, 0] = p[:, 2, 1] - p[:, 1, 2]
    Qr[:, 1] = p[:, 0, 2] - p[:, 2, 0]
    Qr[:, 2] = p[:, 1, 0] - p[:, 0, 1]
    SS = St @ S
    H = np.zeros((n, 6, 6))
    H[:, :3, :3] = np.trace(SS, axis1=1, axis2=2)[:, None, None] * np.eye(3) - SS
    m = St.sum(2)
    sk = np.zeros((n, 3, 3))
    sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -m[:, 2], m[:, 1], -m[:, 0]
    sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = m[:, 2], -m[:, 1], m[:, 0]
    rt = sk + (Qr.reshape(n * 3, Lq) @ basis.Q_sums.astype(np.float32)).reshape(n, 3, 3)
    H[:, :3, 3:] = rt
    H[:, 3:, :3] = rt.transpose(0, 2, 1)
    H[:, 3:, 3:] = K * np.eye(3) - basis.Q_sums.T @ basis.Q_sums
    for i in range(3):
        for j in range(i, 3):
            H[:, i, j] -= np.einsum("nl,nl->n", Qr[:, i], Qr[:, j], dtype=np.float64)
            H[:, j, i] = H[:, i, j]
    g = np.empty((n, 6))  # Jᵀe with e = s − x0: Σ e_k × s_k = Σ s_k × x0_k, and −Σ e_k
    g[:, 0] = St[:, 1] @ x0[:, 2] - St[:, 2] @ x0[:, 1]
    g[:, 1] = St[:, 2] @ x0[:, 0] - St[:, 0] @ x0[:, 2]
    g[:, 2] = St[:, 0] @ x0[:, 1] - St[:, 1] @ x0[:, 0]
    g[:, 3:] = x0.sum(0) - m + Qe @ basis.Q_sums
    g[:, :3] -= np.einsum("nil,nl->ni", Qr, Qe.astype(np.float32), dtype=np.float64)
    return -np.linalg.solve(H, g[..., None])[..., 0]


def _projected_residuals(S: np.ndarray, basis: PoseBasis) -> np.ndarray:
    """Per-marker distance (n, K) of complete head-frame markers ``S`` from the neutral plus their best expression."""
    n, K, _ = S.shape
    e = (S - basis.neutral).astype(np.float32).reshape(n, -1)  # offsets of millimetres: float32 keeps micrometres
    e -= (e @ basis.Q.T) @ basis.Q
    e = e.reshape(n, K, 3)
    return np.sqrt(np.einsum("nkc,nkc->nk", e, e))


def _gauss_newton(S: np.ndarray, basis: PoseBasis, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``E``, ``d`` and the corrected markers of :func:`refine_poses`, every marker counted."""
    n = S.shape[0]
    E = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    d = np.zeros((n, 3))
    cur = S
    todo = slice(None)  # every frame takes the first step; the few that turned far take more
    for _ in range(steps):
        step = _pose_step(cur[todo], basis)
        step = np.where(np.isfinite(step).all(1, keepdims=True), step, 0.0)
        d[todo] += np.einsum("nij,nj->ni", E[todo], step[:, 3:])  # (cur − t) Eᵢ = (S − d − t Eᵀ) E Eᵢ: d gains E t
        E[todo] = E[todo] @ Rotation.from_rotvec(step[:, :3]).as_matrix()
        if isinstance(todo, slice):
            cur = np.matmul(S - d[:, None], E)
            todo = np.arange(n)
        else:
            cur[todo] = np.matmul(S[todo] - d[todo, None], E[todo])
        turn = np.linalg.norm(step[:, :3], axis=1)
        todo = todo[(turn > POSE_STEP_TOL_RAD) | (turn * np.linalg.norm(step[:, 3:], axis=1) > POSE_STEP_TOL_M)]
        if not todo.size:
            break
    return E, d, cur


def refine_poses(S: np.ndarray, basis: PoseBasis, *, steps: int = POSE_STEPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expression-aware correction of head poses from complete head-frame markers ``S`` (n, K, 3).

    Returns ``E`` (n, 3, 3), ``d`` (n, 3) and ``ok`` (n,): the corrected
    markers are ``(s − d) @ E`` and the corrected pose ``R' = R E``,
    ``t' = t + R d``. Gauss-Newton steps, each frame until a step turns it by
    less than :data:`POSE_STEP_TOL_RAD` (and its turn times its shift is
    below :data:`POSE_STEP_TOL_M`). The correction's size is no test:
    where the stabilisation markers move with the face (a layout without
    head markers, whose quietest skin markers stand in) the first fit can be
    several degrees off. Least squares over every marker would let an
    outlier (a ghost, a swapped label) pull the pose, so markers that the
    corrected pose and the rig's best expression leave far out
    (:data:`POSE_OUTLIER_K`) are left out and their frames refined again.
    ``ok`` is False where too few markers were left (those keep the pose).
    """
    n = S.shape[0]
    E, d, cur = _gauss_newton(S, basis, steps)
    ok = np.ones(n, dtype=bool)
    r = _projected_residuals(cur, basis)
    out = r > np.maximum(POSE_OUTLIER_K * 1.4826 * np.median(r, axis=1, keepdims=True), POSE_OUTLIER_FLOOR_M)
    rows = np.flatnonzero(out.any(1))
    if rows.size:
        masks, group = np.unique(out[rows], axis=0, return_inverse=True)
        for g, mask in enumerate(masks):  # frames that lost the same markers share one basis
            sel = rows[group.ravel() == g]
            keep = ~mask
            if keep.sum() < POSE_MIN_MARKERS:
                E[sel], d[sel], ok[sel] = np.eye(3), 0.0, False
                continue
            E[sel], d[sel], _ = _gauss_newton(S[sel][:, keep], basis.subset(keep), steps)
    return E, d, ok
