"""What the review page shows, computed from a take, its solved glTF and (optionally) the layout and the solve report.

The captured markers are shown in the rig's frame. With the layout (given,
or the one in the model the report names), each frame's head pose is the
rigid fit of the captured markers to the solved face's virtual markers
(a second fit without the markers far off the first, so a swapped label or a
slipped marker shows instead of tilting the head): what is left is exactly
what the solve did not explain. Without a layout, the markers are stabilised
on themselves (a robust fit to the frame that sees the most of them) and
drawn beside the face.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ReadError
from ..markers import MarkerTake

#: Flag threshold (mm) of the marker-fit residual when no report gives one (the default of ``solve --flag-mm``).
FLAG_MM = 2.0
#: Markers farther than this many times the frame's median distance (and 1 mm) from the first fit leave the second.
OUTLIER_FACTOR = 3.0
#: Flagged ranges listed in the page (the report keeps at most 1000).
MAX_RANGES = 1000


@dataclass(eq=False)
class Review:
    """Everything the page embeds.

    Attributes
    ----------
    markers : float32 array (n_frames, K, 3)
        Captured markers, stabilised, metres, rig frame (NaN where missing).
    labels : list of str
        Marker labels (layout order with a layout, else the capture's).
    rate : float
    virtual : (x0 (K, 3), D (L, K, 3)) or None
        The layout's point rig: virtual marker k at weights w is x0[k] + w @ D[:, k].
    residual_mm : float array (n_frames,) or None
        Marker-fit residual per frame (NaN where unknown).
    ranges : list of [start, stop)
        Flagged frame ranges.
    threshold_mm : float or None
    beside : bool
        Markers are drawn beside the face (not over it): no layout ties them to the rig.
    summary : dict
        The report's figures for the side panel (label → text).
    """

    markers: np.ndarray
    labels: list[str]
    rate: float
    virtual: tuple[np.ndarray, np.ndarray] | None
    residual_mm: np.ndarray | None
    ranges: list[list[int]]
    threshold_mm: float | None
    beside: bool
    summary: dict[str, str] = field(default_factory=dict)
    title: str = "review"

    @property
    def n_frames(self) -> int:
        return int(self.markers.shape[0])


def layout_from_report(report: dict[str, Any], report_path: Path):
    """The layout of the model a solve report names (``model_file``, absolute or beside the report), or None."""
    name = report.get("model_file")
    if not name:
        return None
    path = Path(name)
    if not path.exists() and not path.is_absolute():
        path = report_path.parent / name
    if not path.exists():
        return None
    from ..solve.model import load_model

    return load_model(path).layout


def fit_to_face(X: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Captured markers ``X`` (n, K, 3) brought onto virtual markers ``V`` (n, K, 3) by a per-frame rigid fit.

    Returns the stabilised markers and the frames that could be fitted (three
    markers seen). Markers far from the first fit are left out of the second.
    """
    from ..pose import weighted_kabsch

    seen = np.isfinite(X).all(-1)
    w = seen.astype(np.float64)
    for _ in range(2):
        R, t, ok = weighted_kabsch(V, X, w)
        S = np.matmul(X - t[:, None], R)  # R.T (x - t), row vectors
        d = np.linalg.norm(np.nan_to_num(S) - V, axis=-1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # frames seeing no marker
            med = np.nanmedian(np.where(seen, d, np.nan), axis=1, keepdims=True)
        keep = seen & (d <= np.maximum(OUTLIER_FACTOR * np.nan_to_num(med), 1e-3))
        w = np.where((keep.sum(1) >= 3)[:, None], keep, seen).astype(np.float64)
    S[~ok] = np.nan
    return S, ok


def self_stabilise(X: np.ndarray, rate: float) -> np.ndarray:
    """Markers stabilised on themselves: a robust rigid fit of every frame to the frame that sees the most."""
    from ..capture.stabilise import stabilise

    seen = np.isfinite(X).all(-1)
    ref_frame = int(np.argmax(seen.sum(1)))
    mask = seen[ref_frame]
    if mask.sum() < 3:
        raise ReadError("the take has no frame with three markers seen: nothing to stabilise")
    ref = np.where(mask[:, None], X[ref_frame], X[ref_frame][mask].mean(0))
    return stabilise(X, ref, mask, rate=rate).positions


def beside_face(S: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Markers ``S`` moved to the right of the face's vertices ``face`` (K, 3), centred at the face's height and depth."""
    lo, hi = face.min(0), face.max(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmean(S.reshape(-1, 3), axis=0)
        half = (np.nanmax(S[..., 0]) - np.nanmin(S[..., 0])) / 2
    target = (lo + hi) / 2
    target[0] = hi[0] + 0.2 * (hi[0] - lo[0]) + half
    return S + (target - centre)


def residual_mm(S: np.ndarray, V: np.ndarray, use: np.ndarray) -> np.ndarray:
    """RMS distance (mm) per frame between stabilised and virtual markers, over the ``use`` (K,) markers seen."""
    seen = np.isfinite(S).all(-1) & use[None]
    d2 = np.where(seen, ((np.nan_to_num(S) - V) ** 2).sum(-1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(d2.sum(1) / seen.sum(1)) * 1e3


def _report_summary(report: dict[str, Any]) -> dict[str, str]:
    out: dict[str, str] = {}
    if report.get("labels_summary"):
        out["labels"] = str(report["labels_summary"]).removeprefix("labels: ")
    g = report.get("gaps") or {}
    if g:
        out["gaps filled"] = (f"{g.get('spline', 0)} samples spline-filled, {g.get('rigid', 0)} rigid-filled, "
                              f"{g.get('from_rig', 0)} predicted from the rig")
    st = report.get("stabilisation") or {}
    q = st.get("residual_mm") or {}
    if q:
        out["stabilisation residual"] = (f"median {q['median']:.3f} mm, 95% {q['p95']:.3f} mm, max {q['max']:.3f} mm "
                                         f"on {st.get('markers', '?')} markers")
    r = report.get("residual_mm") or {}
    if r:
        out["marker-fit residual"] = f"median {r['median']:.3f} mm, 95% {r['p95']:.3f} mm, max {r['max']:.3f} mm"
    fl = report.get("flagged") or {}
    if fl:
        by = ", ".join(f"{k}: {v}" for k, v in (fl.get("by") or {}).items() if v)
        out["flagged"] = f"{fl.get('frames', 0)} of {report.get('frames', '?')} frames" + (f" ({by})" if by else "")
    if report.get("model"):
        out["model"] = str(report["model"])
    return out


def _quantiles(x: np.ndarray) -> str:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return "no frame with markers seen"
    return f"median {np.median(x):.3f} mm, 95% {np.percentile(x, 95):.3f} mm, max {x.max():.3f} mm"


def _check_report(report: dict[str, Any], path: Path, n: int) -> None:
    if not isinstance(report, dict) or "per_frame" not in report:
        raise ReadError(f"{path}: not a solve report (no \"per_frame\" entry; write one with solve --report)")
    frames = report.get("frames")
    if frames != n:
        raise ReadError(f"{path}: the report covers {frames} frames, the take and the solved curves {n}")


def build_review(take: MarkerTake, rig, curves, *, layout=None, report: dict[str, Any] | None = None,
                 report_path: Path | None = None, title: str = "review") -> Review:
    """The page's data from a take, the rig and curves of the solved glTF, and optionally the layout and report."""
    from ..session.calibrate import marker_rig
    from ..capture.gaps import runs
    from ..capture.labels import match_labels

    n = take.n_frames
    solved, src = curves.meta.get("source", "the solved curves"), take.meta.get("source", "the take")
    if curves.n_frames != n:
        raise ReadError(f"{solved}: {curves.n_frames} frames, but {src} has {n}: not the solve of this take")
    if abs(curves.fps - take.rate) > 1e-6 * take.rate:
        raise ReadError(f"{solved}: {curves.fps:g} fps, but {src} is at {take.rate:g} Hz: not the solve of this take")
    if report is not None:
        _check_report(report, report_path or Path("report"), n)
    summary: dict[str, str] = {}
    virtual = None
    res = None
    if layout is not None:
        layout.check(rig)
        match = match_labels(take.labels, layout.labels, original_labels=take.meta.get("labels_original"),
                             source=str(take.meta.get("source", "take")))
        X = match.apply(take.positions)
        x0, D, skin = marker_rig(layout, rig)
        W = curves.conform(rig.shape_names, source=title).weights.astype(np.float64)
        V = (W @ D.reshape(D.shape[0], -1)).reshape(n, -1, 3) + x0
        S, _ = fit_to_face(X, V)
        res = residual_mm(S, V, skin)
        labels = list(layout.labels)
        virtual = (x0, D)
        summary["labels"] = match.summary().removeprefix("labels: ")
        summary["marker-fit residual"] = _quantiles(res)
    else:
        S = beside_face(self_stabilise(take.positions, take.rate), rig.neutral)
        labels = list(take.labels)
    if report is not None:
        pf = report["per_frame"]
        res = np.array([np.nan if v is None else v for v in pf.get("residual_mm", [])], dtype=np.float64)
        if res.size != n:
            raise ReadError(f"{report_path}: {res.size} per-frame residuals for {n} frames")
        fl = report.get("flagged") or {}
        ranges = [[int(a), int(b)] for a, b in fl.get("ranges", [])]
        threshold = float(fl.get("threshold_mm", FLAG_MM))
        summary.update(_report_summary(report))
    elif res is not None:
        threshold = FLAG_MM
        ranges = [list(r) for r in runs(np.nan_to_num(res) > threshold)[:MAX_RANGES]]
        summary["flagged"] = f"{sum(b - a for a, b in ranges)} of {n} frames (residual above {threshold:g} mm)"
    else:
        threshold, ranges = None, []
        summary["residual"] = "unknown: pass --layout or --report"
    return Review(S.astype(np.float32), labels, float(take.rate), virtual, res, ranges, threshold,
                  beside=layout is None, summary=summary, title=title)
