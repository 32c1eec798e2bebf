"""Head stabilisation: remove the rigid head motion from a take before solving.

Per frame, a robust rigid fit (Kabsch, no scale) of the stabilisation markers
to their neutral positions. Brow raises move forehead markers, so the fit is
iteratively reweighted from a start that needs no fit (markers whose
distances to the others changed are down-weighted: rigid motion keeps
distances), a few Huber steps, then Tukey's biweight, which gives markers
that moved away from the rigid pattern zero weight. Frames where fewer than ``min_markers`` stabilisation markers
are seen fall back to every visible marker with the same reweighting (the
quasi-rigid ones dominate). All frames are fitted at once (batched SVD).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MocapError
from ..markers import MarkerTake
from .pose import RigidMotion, weighted_kabsch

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
        The head pose per frame (``x_capture = R @ x_head + t``).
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


def _robust_scale(r: np.ndarray, mask: np.ndarray, floor: float) -> np.ndarray:
    """Per-frame 1.4826 × median residual over the used markers (at least ``floor``)."""
    rr = np.where(mask, r, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(rr, axis=1)
    med = np.where(np.isfinite(med), med, floor)
    return np.maximum(1.4826 * med, floor)[:, None]


def distance_consistency(reference: np.ndarray, observed: np.ndarray, used: np.ndarray, *, chunk: int = 1024) -> np.ndarray:
    """Per frame and marker, the median change (m) of its distances to the other used markers.

    Rigid motion keeps distances, so markers that deformed away from the
    rigid pattern (a forehead marker in a brow raise) score high whatever the
    head pose: a starting point for the robust fit that needs no fit.
    """
    import warnings

    n, K, _ = observed.shape
    D0 = np.linalg.norm(reference[:, None] - reference[None], axis=-1)
    out = np.full((n, K), np.nan)
    for s in range(0, n, chunk):
        X = observed[s : s + chunk]
        u = used[s : s + chunk]
        D = np.linalg.norm(X[:, :, None] - X[:, None], axis=-1)
        dev = np.abs(D - D0)
        pair = u[:, :, None] & u[:, None, :]
        pair[:, np.arange(K), np.arange(K)] = False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out[s : s + chunk] = np.nanmedian(np.where(pair, dev, np.nan), axis=2)
    return np.where(used, out, np.nan)


def _initial_weights(reference: np.ndarray, observed: np.ndarray, used: np.ndarray, floor: float) -> np.ndarray:
    score = distance_consistency(reference, observed, used)
    scale = _robust_scale(np.nan_to_num(score, nan=0.0), used, floor)
    w = np.where(used, _tukey(np.nan_to_num(score, nan=np.inf), TUKEY_C * scale), 0.0)
    few = (w > 0).sum(1) < 3
    w[few] = used[few]
    return w


def robust_rigid_fit(reference: np.ndarray, observed: np.ndarray, mask: np.ndarray, *, huber_steps: int = 3,
                     tukey_steps: int = 7, noise_floor: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IRLS rigid fit of ``reference`` (K, 3) onto ``observed`` (n, K, 3) over markers in ``mask`` (n, K).

    Returns R (n, 3, 3), t (n, 3), final weights (n, K) and ok (n,).
    ``noise_floor`` (metres) bounds the robust scale from below, so a noise-free
    take does not reject markers for micrometre residuals.
    """
    used = mask & np.isfinite(observed).all(-1)
    W = _initial_weights(reference, observed, used, noise_floor)
    R, t, ok = weighted_kabsch(reference, observed, W)
    for step in range(huber_steps + tukey_steps):
        pred = np.einsum("nij,kj->nki", R, reference) + t[:, None]
        r = np.linalg.norm(pred - np.where(used[..., None], observed, 0.0), axis=-1)
        s = _robust_scale(r, used, noise_floor)
        w = _huber(r, HUBER_K * s) if step < huber_steps else _tukey(r, TUKEY_C * s)
        w = np.where(used, w, 0.0)
        # keep a frame's previous fit if reweighting leaves too few markers
        enough = (w > 0).sum(1) >= 3
        w[~enough] = used[~enough]
        W = w
        R, t, ok = weighted_kabsch(reference, observed, W)
    return R, t, W, ok


def stabilise(take: MarkerTake | np.ndarray, reference: np.ndarray, stable: np.ndarray | list[str] | None = None, *,
              min_markers: int = 3, rate: float | None = None, noise_floor_mm: float = 0.01,
              huber_steps: int = 3, tukey_steps: int = 7) -> Stabilised:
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
    if min_markers < 3:
        raise MocapError(f"stabilise: min_markers must be at least 3, got {min_markers}")
    seen = np.isfinite(X).all(-1)
    n_stable = (seen & mask).sum(1)
    fallback = n_stable < min_markers
    use = np.where(fallback[:, None], seen, seen & mask)
    R, t, W, ok = robust_rigid_fit(ref, X, use, huber_steps=huber_steps, tukey_steps=tukey_steps,
                                   noise_floor=noise_floor_mm * 1e-3)
    motion = RigidMotion(R, t, rate, {"method": "irls-tukey", "stable": int(mask.sum())})
    out = motion.remove(X)
    out[~ok] = np.nan
    pred = np.einsum("nij,kj->nki", R, ref) + t[:, None]
    r2 = np.where(W > 0, ((pred - np.where(seen[..., None], X, 0.0)) ** 2).sum(-1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.sqrt((W * r2).sum(1) / W.sum(1)) * 1e3
    res[~ok] = np.nan
    return Stabilised(out, motion, res, W, ok, fallback & ok)
