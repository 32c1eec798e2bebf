"""A session's result (:class:`Session`) and the pieces of its report: quantiles, flagged ranges, label segments."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..curves import Curves
from ..capture.labels import LabelMatch
from ..pose import RigidMotion



@dataclass(eq=False)
class Session:
    """Result of :func:`convert`.

    Attributes
    ----------
    curves : Curves
        Solved weights at the capture rate, in the rig's shapes; the head
        rotation (radians, relative to the session's mean head orientation)
        in the Live Link channels ``HeadYaw``, ``HeadPitch``, ``HeadRoll``.
    head : RigidMotion
        Head pose per frame (``x_capture = R @ x_rig + t``), frames without a
        fit interpolated.
    residual_mm : float32 array (n_frames,)
        Marker-fit residual of the solved rig (NaN where no marker was seen).
    stabilisation_mm : float32 array (n_frames,)
        RMS distance of the stabilisation markers seen to the solved rig
        (NaN without a pose): what rigid motion and expression leave unexplained.
    flags : uint8 array (n_frames,)
        Bits ``NO_POSE``, ``FILLED_FROM_RIG``, ``HIGH_RESIDUAL``, ``NO_DATA``.
    report : dict
        Everything above summarised, plus the label matching and gap counts.
    """

    curves: Curves
    head: RigidMotion
    residual_mm: np.ndarray
    stabilisation_mm: np.ndarray
    flags: np.ndarray
    report: dict[str, Any]

    def summary(self) -> str:
        """A few lines for the terminal."""
        r = self.report
        q, fl = r["residual_mm"], r["flagged"]
        lines = [r["labels_summary"]]
        st = r["stabilisation"]
        sq = st["residual_mm"]
        if sq:
            refined = f", refined on all {r['labels']['matched']}" if st.get("refined") else ""
            lines.append(f"head: stabilised on {st['markers']} markers{refined}; stabilisation residual median "
                         f"{sq['median']:.3f} mm, 95% {sq['p95']:.3f} mm; {st['unfitted']} frames without a pose")
        off = r.get("neutral", {}).get("offset_mm")
        if off:
            fr = r["neutral"]["frames"]
            where = f"frames {fr[0]}:{fr[1]} ({r['neutral']['from']})" if isinstance(fr, list) else f"the first {fr} frames"
            lines.append(f"neutral: marker offsets from {where} removed "
                         f"(median {off['median']:.2f} mm, max {off['max']:.2f} mm)")
        g = r["gaps"]
        lines.append(f"gaps: {g['spline']} samples spline-filled, {g['rigid']} rigid-filled, "
                     f"{g['from_rig']} predicted from the rig")
        if q:
            lines.append(f"fit: marker residual median {q['median']:.3f} mm, 95% {q['p95']:.3f} mm, "
                         f"max {q['max']:.3f} mm; {fl['frames']} of {r['frames']} frames flagged")
        return "\n".join(lines)


def _quantiles(x: np.ndarray) -> dict[str, float]:
    """Median, 95th percentile and maximum of the finite values ({} when there are none)."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _runs(mask: np.ndarray, limit: int = 1000) -> list[list[int]]:
    from ..capture.gaps import runs

    return [list(r) for r in runs(mask)[:limit]]
#: Label segments kept per marker in a report.
MAX_SEGMENTS = 2000


def _assignment_report(A: np.ndarray, match: LabelMatch, capture: list[str], layout: list[str]) -> dict[str, Any]:
    """Swaps and re-labels of the per-frame assignment, and each marker's segments ``[start, stop, capture label]``."""
    base = np.where(match.matched, match.columns, -1)[None]
    got = A >= 0
    segments: dict[str, list[list[Any]]] = {}
    for k, label in enumerate(layout):
        a = A[:, k]
        change = np.flatnonzero(np.diff(a) != 0) + 1
        starts = np.concatenate([[0], change])
        stops = np.concatenate([change, [a.size]])
        segs = [[int(x), int(y), capture[int(a[x])]] for x, y in zip(starts, stops) if a[x] >= 0]
        segments[label] = segs[:MAX_SEGMENTS]
    return {
        "assigned_samples": int(got.sum()),
        "relabelled_samples": int((got & (A != base) & (base >= 0)).sum()),
        "recovered_samples": int((got & (base < 0)).sum()),
        "unassigned_samples": int((~got & (base >= 0)).sum()),
        "segments": segments,
    }


def _assignment_line(r: dict[str, Any]) -> str:
    if not (r["relabelled_samples"] or r["recovered_samples"]):
        return ""
    return (f"\nlabels: {r['assigned_samples']} samples assigned to the rig's predictions; "
            f"{r['relabelled_samples']} re-labelled (swaps), {r['recovered_samples']} taken from other columns")


def _rounded(x: np.ndarray) -> list[float | None]:
    """Per-frame values for a JSON report: 4 decimals, None where NaN."""
    x = np.round(np.asarray(x, dtype=np.float64), 4)
    out: list[float | None] = x.tolist()
    for i in np.flatnonzero(~np.isfinite(x)).tolist():
        out[i] = None
    return out
