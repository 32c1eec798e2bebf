"""A capture session in, animation curves out: the technician's daily conversion.

For every chunk of frames (a long session streams through in bounded memory):

1. **labels** — the capture's columns are matched to the model's layout
   (:func:`~mocaptools.capture.labels.match_labels`: mapping file, exact,
   subject prefix, case and separators); layout markers the capture lacks
   are missing throughout;
2. **units** — the reader gives metres; ``units=`` overrides what the file
   declares, and marker spacings far from the layout's stop the conversion;
3. **head stabilisation** — a robust rigid fit (:func:`~mocaptools.capture.stabilise`)
   of the layout's stabilisation markers to their positions as placed on the
   rig (the reference; optionally refined from the session's first frames,
   held neutral), which takes every frame into rig coordinates;
4. **gap filling** in head coordinates (:func:`~mocaptools.capture.fill_gaps`):
   smoothing spline for short gaps, rigid fill from neighbours for long ones;
   samples still missing (and markers the capture lacks, and markers off
   the skin that the model reads as skin points) are predicted by a bounded
   least-squares fit of the layout's point rig to the markers that were seen,
   and their frames are flagged;
5. **solve** — the model maps the markers to weights, clipped to its bounds,
   optionally low-passed (zero-phase Butterworth, ``filter_hz``);
6. **quality** — per frame, the RMS distance (mm) between the point rig at
   the solved weights and the stabilised markers that were seen.

Chunks overlap by ``overlap_frames`` on each side, so gap fills, the filter
and the stabiliser see context across chunk boundaries; only each chunk's
own frames are kept. Weights accumulate as float32 (an hour at 120 Hz with
53 shapes is 92 MB).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..curves import Curves
from ..errors import ConfigError, ReadError, SolveError
from ..markers import MarkerTake
from .gaps import METHODS, RIGID, SPLINE, UNFILLED, fill_gaps
from .labels import LabelMatch, match_labels
from .pose import RigidMotion, matrix_to_euler
from .stabilise import stabilise

#: Per-frame flags (bits of ``Session.flags``).
NO_POSE, FILLED_FROM_RIG, HIGH_RESIDUAL, NO_DATA = 1, 2, 4, 8
FLAG_NAMES = {NO_POSE: "no head pose (interpolated)", FILLED_FROM_RIG: "markers predicted from the rig",
              HIGH_RESIDUAL: "marker-fit residual above the threshold", NO_DATA: "no marker seen (weights interpolated)"}
#: Spline context (frames) :func:`fill_gaps` looks at on each side of a gap.
SPLINE_CONTEXT = 10
#: Tikhonov pull (relative to the mean diagonal) of the rig fit that predicts missing markers.
RIG_FIT_ALPHA = 1e-4
#: Marker spacings this many times the layout's (or less than its inverse) mean wrong units.
UNITS_RATIO = 3.0
UNIT_FACTORS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


Predict = Callable[[np.ndarray], np.ndarray]
Progress = Callable[[int, int], None]


@dataclass(eq=False)
class SessionModel:
    """What the conversion needs of a trained model, in the layout's marker order.

    Attributes
    ----------
    layout : Layout
    shape_names : list of str
        The rig's shapes (the model's outputs).
    predict : callable
        Complete marker positions (n, K, 3), metres, rig coordinates → weights (n, L).
    neutral, deltas : arrays (K, 3), (L, K, 3)
        The markers as they sit on the actor (off-skin markers at their rigid
        offset, with zero deltas): stabilisation reference and quality check.
    skin : bool array (K,)
        Markers on the skin (False: a head band marker with a rigid offset).
    input_neutral, input_deltas : arrays (K, 3), (L, K, 3)
        The point rig the model was trained on (off-skin markers as skin points):
        used to predict the inputs the capture cannot give.
    lo, hi : arrays (L,)
        Weight bounds.
    name : str
    rig_path : str or None
        The rig file the model was trained on (for glTF output).
    """

    layout: Any
    shape_names: list[str]
    predict: Predict
    neutral: np.ndarray
    deltas: np.ndarray
    skin: np.ndarray
    input_neutral: np.ndarray
    input_deltas: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    name: str = "model"
    rig_path: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def stable(self) -> np.ndarray:
        return np.asarray(self.layout.stabilisation, dtype=bool)

    @classmethod
    def from_rig(cls, rig, layout, predict: Predict, *, lo: Any = 0.0, hi: Any = 1.0, name: str = "model",
                 rig_path: str | None = None, **meta: Any) -> "SessionModel":
        """A session model from a rig, a layout and any predictor of weights from markers."""
        from .calibrate import marker_rig

        x0, D, skin = marker_rig(layout, rig)
        xi, Di = layout.point_rig(rig)
        L = rig.n_shapes
        return cls(layout, list(rig.shape_names), predict, x0, D, skin, xi, Di,
                   np.broadcast_to(np.asarray(lo, dtype=np.float64), (L,)).copy(),
                   np.broadcast_to(np.asarray(hi, dtype=np.float64), (L,)).copy(), name, rig_path, dict(meta))


@dataclass
class SessionOptions:
    """Settings of a conversion (defaults suit a 60–240 Hz facial capture)."""

    neutral_frames: int = 0
    max_spline_frames: int = 10
    max_rigid_frames: int | None = None
    filter_hz: float | None = None
    filter_order: int = 4
    flag_mm: float = 2.0
    chunk_frames: int = 8192
    overlap_frames: int | None = None
    units: str | None = None
    min_stable: int = 3

    def check(self, rate: float) -> None:
        if self.neutral_frames < 0:
            raise ConfigError(f"neutral_frames must be >= 0, got {self.neutral_frames}")
        if self.max_spline_frames < 0:
            raise ConfigError(f"max_spline_frames must be >= 0, got {self.max_spline_frames}")
        if self.max_rigid_frames is not None and self.max_rigid_frames < 0:
            raise ConfigError(f"max_rigid_frames must be >= 0, got {self.max_rigid_frames}")
        if self.chunk_frames < 16:
            raise ConfigError(f"chunk_frames must be at least 16, got {self.chunk_frames}")
        if not (np.isfinite(self.flag_mm) and self.flag_mm > 0):
            raise ConfigError(f"flag_mm must be a positive number, got {self.flag_mm}")
        if self.filter_hz is not None:
            if not (np.isfinite(self.filter_hz) and 0 < self.filter_hz < rate / 2):
                raise ConfigError(f"filter cut-off must be between 0 and half the capture rate ({rate / 2:g} Hz), got {self.filter_hz:g} Hz")
            if not 1 <= self.filter_order <= 8:
                raise ConfigError(f"filter order must be 1..8, got {self.filter_order}")
        if self.units is not None and self.units not in UNIT_FACTORS:
            raise ConfigError(f"units must be one of {', '.join(UNIT_FACTORS)}, got {self.units!r}")

    def overlap(self, rate: float) -> int:
        """Frames of context on each side of a chunk."""
        if self.overlap_frames is not None:
            return int(max(0, self.overlap_frames))
        need = 4 * (self.max_spline_frames + SPLINE_CONTEXT)
        if self.filter_hz:
            need = max(need, math.ceil(4 * rate / self.filter_hz))
        return int(min(max(need, 64), self.chunk_frames))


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
        Residual of the stabilisation fit (NaN where there was none).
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
            lines.append(f"head: stabilised on {st['markers']} markers, residual median {sq['median']:.3f} mm, "
                         f"95% {sq['p95']:.3f} mm; {st['unfitted']} frames without a pose")
        g = r["gaps"]
        lines.append(f"gaps: {g['spline']} samples spline-filled, {g['rigid']} rigid-filled, "
                     f"{g['from_rig']} predicted from the rig")
        if q:
            lines.append(f"fit: marker residual median {q['median']:.3f} mm, 95% {q['p95']:.3f} mm, "
                         f"max {q['max']:.3f} mm; {fl['frames']} of {r['frames']} frames flagged")
        return "\n".join(lines)


# -- input -------------------------------------------------------------------------
def _chunks_of(take: MarkerTake, size: int) -> Iterator[MarkerTake]:
    for s in range(0, max(take.n_frames, 1), size):
        part = MarkerTake(take.positions[s : s + size], take.labels, take.rate, dict(take.meta))
        part.meta["frame_offset"] = s
        part.meta["n_frames_total"] = take.n_frames
        yield part


def _windows(chunks: Iterable[np.ndarray], overlap: int) -> Iterator[tuple[np.ndarray, int, int]]:
    """(window, core_start, core_stop) for consecutive chunks with ``overlap`` frames of context each side."""
    it = iter(chunks)
    cur = next(it, None)
    prev_tail = None
    while cur is not None:
        nxt = next(it, None)
        parts = []
        lo = 0
        if prev_tail is not None and overlap:
            parts.append(prev_tail)
            lo = prev_tail.shape[0]
        parts.append(cur)
        if nxt is not None and overlap:
            parts.append(nxt[:overlap])
        window = np.concatenate(parts) if len(parts) > 1 else cur
        yield window, lo, lo + cur.shape[0]
        if overlap:
            prev_tail = cur[-overlap:] if prev_tail is None else np.concatenate([prev_tail, cur])[-overlap:]
        cur = nxt


# -- the steps ------------------------------------------------------------------------
def _rig_fill(inputs: np.ndarray, need: np.ndarray, seen: np.ndarray, model: SessionModel) -> tuple[np.ndarray, np.ndarray]:
    """Predict the ``need`` samples of ``inputs`` (n, K, 3) from a bounded fit of the input point rig to the ``seen`` ones.

    Returns the completed inputs and a mask of frames where it could not be
    done (no marker seen).
    """
    from ..solve.qp import box_qp

    frames = np.flatnonzero(need.any(1))
    bad = np.zeros(inputs.shape[0], dtype=bool)
    if frames.size == 0:
        return inputs, bad
    D = model.input_deltas.reshape(model.input_deltas.shape[0], -1)  # (L, 3K)
    x0 = model.input_neutral.ravel()
    L = D.shape[0]
    S = np.repeat(seen[frames], 3, axis=1).astype(np.float64)  # (f, 3K)
    Y = np.nan_to_num(inputs[frames].reshape(frames.size, -1) - x0) * S
    H = np.einsum("lj,fj,mj->flm", D, S, D)
    alpha = RIG_FIT_ALPHA * np.trace(D @ D.T) / L
    H += alpha * np.eye(L)
    R = Y @ D.T
    W = box_qp(H, R, model.lo, model.hi)
    pred = (W @ D + x0).reshape(frames.size, -1, 3)
    sub = inputs[frames]
    nf = need[frames]
    sub[nf] = pred[nf]
    inputs[frames] = sub
    bad[frames[~seen[frames].any(1)]] = True
    return inputs, bad


def _refine_reference(X: np.ndarray, model: SessionModel, stable: np.ndarray, n: int, rate: float) -> np.ndarray:
    """Stabilisation reference with the stable markers moved to where the first ``n`` frames see them."""
    ref = model.neutral.copy()
    first = X[:n]
    s = stabilise(first, ref, stable if stable.sum() >= 3 else None, rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(s.positions, axis=0)
    rows = stable & np.isfinite(med).all(1)
    ref[rows] = med[rows]
    return ref


def _lowpass(W: np.ndarray, rate: float, hz: float, order: int) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    sos = butter(order, hz, btype="low", fs=rate, output="sos")
    n = W.shape[0]
    padlen = min(3 * (2 * len(sos) + 1), n - 1)
    if n < 2:
        return W
    return sosfiltfilt(sos, W, axis=0, padlen=max(padlen, 0))


def _units_factor(take: MarkerTake, units: str | None) -> float:
    if units is None:
        return 1.0
    declared = str(take.meta.get("units", "mm")).lower()
    from ..io.c3d import UNIT_SCALE

    have = UNIT_SCALE.get(declared, 1e-3)
    return UNIT_FACTORS[units] / have


def _check_spacing(X: np.ndarray, model: SessionModel, source: str, declared: str) -> None:
    """Stop when marker spacings are far from the layout's (wrong units)."""
    seen = np.isfinite(X[..., 0])
    rows = np.flatnonzero(seen.sum(1) >= 3)
    if rows.size == 0:
        return
    f = rows[np.argmax(seen[rows].sum(1))]
    cols = np.flatnonzero(seen[f])
    P = X[f, cols]
    Q = model.neutral[cols]
    d_take = np.linalg.norm(P[:, None] - P[None], axis=-1)
    d_lay = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
    iu = np.triu_indices(cols.size, 1)
    ratio = float(np.median(d_take[iu]) / max(np.median(d_lay[iu]), 1e-12))
    if not 1 / UNITS_RATIO <= ratio <= UNITS_RATIO:
        raise ReadError(
            f"{source}: markers are {ratio:.3g} times as far apart as on the model's layout "
            f"(the file says its units are {declared!r}): wrong units? pass units mm, cm or m"
        )


@dataclass
class _Accumulator:
    n: int
    L: int
    K: int

    def __post_init__(self) -> None:
        self.W = np.zeros((self.n, self.L), dtype=np.float32)
        self.R = np.full((self.n, 3, 3), np.nan)
        self.t = np.full((self.n, 3), np.nan)
        self.stab = np.full(self.n, np.nan, dtype=np.float32)
        self.res = np.full(self.n, np.nan, dtype=np.float32)
        self.flags = np.zeros(self.n, dtype=np.uint8)
        self.counts = {name: 0 for name in METHODS.values()} | {"from_rig": 0}
        self.observed = 0
        self.fallback = 0

    def grow(self, n: int) -> None:
        """Files that hold more frames than they declare (streamed reader)."""
        if n <= self.n:
            return
        extra = n - self.n
        self.W = np.concatenate([self.W, np.zeros((extra, self.L), dtype=np.float32)])
        self.R = np.concatenate([self.R, np.full((extra, 3, 3), np.nan)])
        self.t = np.concatenate([self.t, np.full((extra, 3), np.nan)])
        self.stab = np.concatenate([self.stab, np.full(extra, np.nan, dtype=np.float32)])
        self.res = np.concatenate([self.res, np.full(extra, np.nan, dtype=np.float32)])
        self.flags = np.concatenate([self.flags, np.zeros(extra, dtype=np.uint8)])
        self.n = n


def _head_poses(X: np.ndarray, ref: np.ndarray, stable: np.ndarray | None, min_stable: int,
                rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame head poses: R, t (NaN without a fit), stabilisation residual (mm), valid, fallback.

    The robust fit runs on the stabilisation markers' columns only (the
    other markers would only be carried along); frames that see fewer than
    ``min_stable`` of them are fitted on every visible marker.
    """
    n = X.shape[0]
    if stable is None:
        st = stabilise(X, ref, None, rate=rate, min_markers=min_stable)
        R, t = st.motion.rotations, st.motion.translations
        return R, t, st.residual_mm, st.valid, st.fallback & st.valid
    cols = np.flatnonzero(stable)
    st = stabilise(X[:, cols], ref[cols], None, rate=rate, min_markers=3)
    R, t = st.motion.rotations.copy(), st.motion.translations.copy()
    res, valid = st.residual_mm.copy(), st.valid.copy()
    few = np.isfinite(X[:, cols, 0]).sum(1) < min_stable
    fallback = np.zeros(n, dtype=bool)
    if few.any():
        fb = stabilise(X[few], ref, None, rate=rate, min_markers=3)
        R[few], t[few], res[few], valid[few] = fb.motion.rotations, fb.motion.translations, fb.residual_mm, fb.valid
        fallback[few] = fb.valid
    return R, t, res, valid, fallback


def _process(X: np.ndarray, lo: int, hi: int, model: SessionModel, ref: np.ndarray, stable_mask: np.ndarray | None,
             matched: np.ndarray, opts: SessionOptions, rate: float) -> dict[str, Any]:
    """One window (n, K, 3) in layout order → results for its core frames ``lo:hi``."""
    R, t, stab_res, valid, fallback = _head_poses(X, ref, stable_mask, opts.min_stable, rate)
    S = np.matmul(X - t[:, None], R)  # x_head = R.T (x - t), row-vector form; NaN where missing or no pose
    filled = fill_gaps(S, max_spline_frames=opts.max_spline_frames, max_rigid_frames=opts.max_rigid_frames)
    F = filled.positions
    seen = np.isfinite(S[..., 0])
    skin = model.skin
    need = ~np.isfinite(F[..., 0]) | ~skin[None]
    inputs = F.copy()
    inputs[:, ~skin] = np.nan
    inputs, no_data = _rig_fill(inputs, need, seen & skin[None], model)
    ok = ~no_data
    W = np.zeros((X.shape[0], len(model.shape_names)))
    if ok.any():
        W[ok] = np.asarray(model.predict(inputs[ok]), dtype=np.float64)
    if not np.isfinite(W).all():
        raise SolveError("the model predicted non-finite weights")
    W = np.clip(W, model.lo, model.hi)
    if opts.filter_hz and ok.sum() > 1:
        W = np.clip(_lowpass(W, rate, opts.filter_hz, opts.filter_order), model.lo, model.hi)
    c = slice(lo, hi)
    Wc = W[c]
    D = model.deltas.reshape(model.deltas.shape[0], -1)
    fit = (Wc @ D).reshape(Wc.shape[0], -1, 3) + model.neutral
    use = seen[c] & skin[None]
    d2 = np.where(use, ((fit - np.nan_to_num(S[c])) ** 2).sum(-1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        res = np.sqrt(d2.sum(1) / use.sum(1)) * 1e3
    flags = np.zeros(hi - lo, dtype=np.uint8)
    flags[~valid[c]] |= NO_POSE
    rig_filled = need[c] & (skin & matched)[None]  # markers the capture lacks altogether are in the label report
    flags[rig_filled.any(1)] |= FILLED_FROM_RIG
    flags[res > opts.flag_mm] |= HIGH_RESIDUAL
    flags[no_data[c]] |= NO_DATA
    m = filled.method[c]
    return {
        "W": Wc, "R": R[c], "t": t[c], "stab": stab_res[c], "res": res,
        "flags": flags, "observed": int((m == 0).sum()), "spline": int((m == SPLINE).sum()),
        "rigid": int((m == RIGID).sum()), "unfilled": int((m == UNFILLED).sum()),
        "from_rig": int(rig_filled.sum()), "fallback": int(fallback[c].sum()),
    }


def _interpolate_poses(R: np.ndarray, t: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill frames without a pose: slerp / linear between the nearest fitted frames, held at the ends."""
    from scipy.spatial.transform import Rotation, Slerp

    if valid.all():
        return R, t
    idx = np.flatnonzero(valid)
    frames = np.arange(R.shape[0])
    if idx.size == 1:
        return np.broadcast_to(R[idx[0]], R.shape).copy(), np.broadcast_to(t[idx[0]], t.shape).copy()
    q = np.clip(frames, idx[0], idx[-1]).astype(np.float64)
    rots = Slerp(idx.astype(np.float64), Rotation.from_matrix(R[idx]))(q).as_matrix()
    tt = np.stack([np.interp(frames, idx, t[idx, k]) for k in range(3)], axis=1)
    return rots, tt


def _interpolate_weights(W: np.ndarray, bad: np.ndarray) -> np.ndarray:
    if not bad.any():
        return W
    good = np.flatnonzero(~bad)
    frames = np.arange(W.shape[0])
    out = W.copy()
    for l in range(W.shape[1]):
        out[bad, l] = np.interp(frames[bad], good, W[good, l])
    return out


def _quantiles(x: np.ndarray) -> dict[str, float]:
    """Median, 95th percentile and maximum of the finite values ({} when there are none)."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _runs(mask: np.ndarray, limit: int = 1000) -> list[list[int]]:
    from .gaps import runs

    return [list(r) for r in runs(mask)[:limit]]


def convert(source: MarkerTake | str | Path, model: SessionModel, *, options: SessionOptions | None = None,
            mapping: dict[str, str] | None = None, progress: Progress | None = None) -> Session:
    """Convert a capture session into weight curves and head motion.

    Parameters
    ----------
    source : MarkerTake, or the path of a C3D file (read in chunks, memory-mapped)
    model : SessionModel
    options : SessionOptions
    mapping : dict, optional
        Capture label → layout label.
    progress : callable, optional
        ``progress(frames_done, frames_total)`` after every chunk.
    """
    opts = options or SessionOptions()
    if isinstance(source, MarkerTake):
        first_take = source
        chunks: Iterator[MarkerTake] = _chunks_of(source, opts.chunk_frames)
        name = str(source.meta.get("source", "take"))
    else:
        from ..io.c3d import iter_markers

        name = str(source)
        chunks = iter_markers(source, chunk_frames=opts.chunk_frames)
        first_take = None
    first = next(chunks, None)
    if first is None or first.n_frames == 0:
        raise ReadError(f"{name}: the take holds no frames")
    first_take = first if first_take is None else first_take
    rate = first.rate
    opts.check(rate)
    n_total = int(first.meta.get("n_frames_total", first.n_frames))
    match = match_labels(first.labels, model.layout.labels, mapping=mapping,
                         original_labels=first.meta.get("labels_original"), source=name)
    factor = _units_factor(first, opts.units)
    stable = model.stable & match.matched
    stable_mask = stable if stable.sum() >= 3 else None
    overlap = opts.overlap(rate)
    acc = _Accumulator(n_total, len(model.shape_names), len(model.layout))
    state: dict[str, Any] = {"ref": None}

    def layout_chunks() -> Iterator[np.ndarray]:
        for part in _prepend(first, chunks):
            X = match.apply(part.positions)
            if factor != 1.0:
                X *= factor
            yield X

    done = 0
    for X, lo, hi in _windows(layout_chunks(), overlap):
        if state["ref"] is None:
            _check_spacing(X, model, name, str(first.meta.get("units", "mm")) if opts.units is None else opts.units)
            state["ref"] = (_refine_reference(X, model, stable, opts.neutral_frames, rate)
                            if opts.neutral_frames else model.neutral)
        out = _process(X, lo, hi, model, state["ref"], stable_mask, match.matched, opts, rate)
        s, e = done, done + (hi - lo)
        acc.grow(e)
        acc.W[s:e] = out["W"]
        acc.R[s:e], acc.t[s:e] = out["R"], out["t"]
        acc.stab[s:e], acc.res[s:e], acc.flags[s:e] = out["stab"], out["res"], out["flags"]
        for k in ("spline", "rigid", "unfilled", "from_rig"):
            acc.counts[k] += out[k]
        acc.counts["observed"] += out["observed"]
        acc.fallback += out["fallback"]
        done = e
        if progress is not None:
            progress(done, max(n_total, done))
    n = done
    if acc.counts["observed"] == 0:
        raise ReadError(f"{name}: every sample of the {match.n_matched} matched markers is missing")
    return _finish(acc, n, rate, model, match, opts, name, stable, first_take)


def _prepend(first: MarkerTake, rest: Iterator[MarkerTake]) -> Iterator[MarkerTake]:
    yield first
    yield from rest


def _finish(acc: _Accumulator, n: int, rate: float, model: SessionModel, match: LabelMatch, opts: SessionOptions,
            name: str, stable: np.ndarray, first: MarkerTake) -> Session:
    flags = acc.flags[:n]
    valid = np.isfinite(acc.R[:n]).all((1, 2))
    if not valid.any():
        raise SolveError(f"{name}: no frame could be stabilised (fewer than 3 markers seen in every frame)")
    R, t = _interpolate_poses(acc.R[:n], acc.t[:n], valid)
    head = RigidMotion(R, t, rate, {"method": "irls-tukey", "source": name})
    no_data = (flags & NO_DATA) > 0
    if no_data.all():
        raise SolveError(f"{name}: no frame has a marker the model can use")
    W = _interpolate_weights(acc.W[:n], no_data)
    from scipy.spatial.transform import Rotation

    mean = Rotation.from_matrix(R).mean().as_matrix()
    rel = np.einsum("ji,njk->nik", mean, R)
    ang = np.radians(matrix_to_euler(rel, "YXZ"))
    channels = {"HeadYaw": ang[:, 0], "HeadPitch": ang[:, 1], "HeadRoll": ang[:, 2]}
    meta = {"source": name, "generator": "mocaptools solve", "model": model.name, "layout": getattr(model.layout, "name", "")}
    curves = Curves(W, list(model.shape_names), rate, None, channels, meta)
    res, stab = acc.res[:n], acc.stab[:n]
    flagged = flags > 0
    flag_report = {"frames": int(flagged.sum()), "threshold_mm": opts.flag_mm,
                   "by": {FLAG_NAMES[b]: int(((flags & b) > 0).sum()) for b in FLAG_NAMES}, "ranges": _runs(flagged)}
    stab_report = {"markers": int(stable.sum()) if stable.sum() >= 3 else int(match.n_matched),
                   "on": "stabilisation markers" if stable.sum() >= 3 else "all markers (fewer than 3 stabilisation markers matched)",
                   "labels": [l for l, s in zip(model.layout.labels, stable) if s],
                   "frames": n, "unfitted": int((~valid).sum()), "fallback": int(acc.fallback),
                   "residual_mm": _quantiles(stab), "neutral_frames": opts.neutral_frames}
    report = {
        "source": name, "frames": n, "rate": rate, "model": model.name, "layout": getattr(model.layout, "name", ""),
        "units": {"declared": first.meta.get("units", "mm"), "override": opts.units},
        "labels": match.to_dict(), "labels_summary": match.summary(),
        "stabilisation": stab_report, "gaps": dict(acc.counts),
        "filter_hz": opts.filter_hz, "residual_mm": _quantiles(res), "flagged": flag_report,
        "per_frame": {"residual_mm": _rounded(res), "stabilisation_mm": _rounded(stab), "flags": flags.tolist()},
    }
    return Session(curves, head, res, stab, flags, report)


def _rounded(x: np.ndarray) -> list[float | None]:
    """Per-frame values for a JSON report: 4 decimals, None where NaN."""
    x = np.round(np.asarray(x, dtype=np.float64), 4)
    out: list[float | None] = x.tolist()
    for i in np.flatnonzero(~np.isfinite(x)).tolist():
        out[i] = None
    return out
