"""A capture session in, animation curves out: the technician's daily conversion.

For every chunk of frames (a long session streams through in bounded memory):

1. **labels** — the capture's columns are matched to the model's layout
   (:func:`~mocaptools.capture.labels.match_labels`: mapping file, exact,
   subject prefix, case and separators); layout markers the capture lacks
   are missing throughout;
2. **units and frame** — the reader gives metres; ``units=`` overrides what
   the file declares, and marker spacings far from the layout's stop the
   conversion; a layout from ``calibrate`` carries the capture → rig
   similarity, applied to every frame (head poses and outputs are in the
   rig's y-up frame);
3. **head stabilisation**, in two steps. First a rigid fit of the layout's
   stabilisation markers to their positions as placed on the rig (robust,
   :func:`~mocaptools.capture.stabilise`, with four or more of them; with
   three nothing can be rejected and one plain fit is made; frames that see
   fewer fall back to every marker). Stabilisation markers on skin still
   move with the face (on ICT actors the forehead and temples move up to
   1.6 mm), and three of them turn that into head-pose errors of up to
   2.5°. So, second, :func:`refine_poses` corrects every pose with all the
   markers, the rig's expression space projected out: the correction
   leaves only what no expression explains, the head's own motion;
4. **neutral calibration** (``neutral``, ``neutral_frames``): markers are
   never glued exactly where the layout says; the offsets seen over a
   neutral stretch (the one ``calibrate`` found, the one whose solved
   expression is smallest on another take of a calibrated session, or the
   one given) are removed from every frame;
5. **gap filling** in head coordinates (:func:`~mocaptools.capture.fill_gaps`):
   smoothing spline for short gaps, rigid fill from neighbours for long ones;
   samples still missing (and markers the capture lacks, and markers off
   the skin that the model reads as skin points) are predicted by a bounded
   least-squares fit of the layout's point rig to the markers that were seen,
   and their frames are flagged;
6. **solve** — the model maps the markers to weights, clipped to its bounds,
   markers that stray from the solved rig winsorised (Huber IRLS,
   :func:`_robust_predict`), optionally low-passed (zero-phase
   Butterworth, ``filter_hz``);
6b. **labels** — every frame whose labels could be wrong (a labelled point
   beyond the gate of its marker's prediction, an unlabelled point near a
   missing marker) has its points, every capture column, assigned to the
   solved rig's predictions (:func:`assign_markers`) and is solved again;
   swaps and re-labels go in the report;
7. **quality** — per frame, the RMS distance (mm) between the point rig at
   the solved weights and the stabilised markers that were seen (all skin
   markers: the marker-fit residual; the stabilisation markers alone: the
   stabilisation residual). A median marker-fit residual above
   ``refuse_mm`` (10 mm) refuses the take unless ``force``.

The steps live beside this module: the model adapter and rig loading in
:mod:`~mocaptools.session.model`, the per-chunk steps in
:mod:`~mocaptools.session.steps`, the pose refinement in
:mod:`~mocaptools.capture.stabilise`, the per-frame assignment in
:mod:`~mocaptools.capture.labels`, the result and its report in
:mod:`~mocaptools.session.report`; this module streams the chunks
through them (and re-exports their public names).

Chunks overlap by ``overlap_frames`` on each side, so gap fills and the
filter see context across chunk boundaries (poses are per frame); only each
chunk's own frames are kept. Weights accumulate as float32 (an hour at
120 Hz with 53 shapes is 92 MB).

Once the first chunk has set what they share (the neutral offsets, the
relocated model), the chunks are independent: forked worker processes
(``SessionOptions.workers``, one per core by default) solve them while this
process reads the next ones and keeps the results in order. The result is
the same, byte for byte, for any number of workers.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..curves import Curves
from ..linalg import blas_threads, point_sq_norms
from ..errors import ConfigError, ReadError, SolveError
from ..markers import METRES_PER_UNIT, UNIT_NAMES, MarkerTake
from ..capture.gaps import METHODS, RIGID, SPLINE, UNFILLED, fill_gaps
from ..capture.labels import LabelMatch, _needs_assignment, assign_markers, match_labels, matching
from ..pose import RigidMotion, rotation_to_euler
from .model import FastPredict, Predict, SessionModel, load_session_model, model_rig_path
from .report import Session, _assignment_line, _assignment_report, _quantiles, _rounded, _runs
from .steps import (_head_poses, _interpolate_poses, _interpolate_weights, _lowpass, _pose_refits, _quat_product,
                    _rig_fill, _robust_predict, _stand_ins, neutral_offsets, smoothing_correction)
from ..capture.stabilise import PoseBasis, refine_poses

__all__ = ["ASSIGN_GATE_M", "FILLED_FROM_RIG", "FLAG_NAMES", "FastPredict", "HIGH_RESIDUAL", "NO_DATA", "NO_POSE",
           "PoseBasis", "Predict", "Session", "SessionModel", "SessionOptions", "assign_markers", "convert",
           "load_session_model", "model_rig_path", "neutral_offsets", "refine_poses", "solve_take"]

#: Per-frame flags (bits of ``Session.flags``).
NO_POSE, FILLED_FROM_RIG, HIGH_RESIDUAL, NO_DATA = 1, 2, 4, 8
FLAG_NAMES = {NO_POSE: "no head pose (interpolated)", FILLED_FROM_RIG: "markers predicted from the rig",
              HIGH_RESIDUAL: "marker-fit residual above the threshold", NO_DATA: "no marker seen (weights interpolated)"}
#: Spline context (frames) :func:`fill_gaps` looks at on each side of a gap.
SPLINE_CONTEXT = 10
#: Observed points farther than this (metres) from where the solved rig puts a marker are never assigned to it.
ASSIGN_GATE_M = 5e-3
#: Frames the automatic neutral search solves at most, the stretch it looks for (s), and how far from rest it may be.
NEUTRAL_SCAN, NEUTRAL_SECONDS, NEUTRAL_MAX_WEIGHT = 2000, 0.5, 0.25
#: Frames a conversion reads and solves at a time by default. Halving 8,192 halved the memory each worker first
#: touches (a chunk's working set), which made the 10-minute bench take 10-20 % quicker (docs/measurements.md).
CHUNK_FRAMES = 4096
#: Worker processes a conversion uses at most by default (each holds a chunk's working set: 120-160 MB for 4,096
#: frames of 60 markers).
MAX_WORKERS = 4
#: A window's assignment is used only if it keeps at least this share of the samples the labels gave.
MIN_AGREEMENT = 0.5


Progress = Callable[[int, int], None]


def solve_take(source: MarkerTake | str | Path, model, *, rig, options: "SessionOptions | None" = None,
               mapping: dict[str, str] | None = None, progress: "Progress | None" = None) -> "Session":
    """:func:`convert` with a trained :class:`~mocaptools.solve.model.Model` and its rig."""
    return convert(source, SessionModel.from_model(model, rig), options=options, mapping=mapping, progress=progress)


@dataclass
class SessionOptions:
    """Settings of a conversion (defaults suit a 60–240 Hz facial capture).

    Parameters
    ----------
    neutral_frames : int, default=0
        Remove the marker offsets seen over the first N frames (the actor
        holds a neutral face there; at most one chunk is used). 0: see ``neutral``.
    neutral : None, int, (start, stop) or "off"
        Frames where the face is neutral: the marker offsets seen there are
        removed from every frame. None, with a layout from ``calibrate``: the
        stretch it found when the take is the one it calibrated, else the
        stretch whose solved expression is smallest (:func:`_auto_stretch`),
        if it is near rest; with any other layout, off.
    force : bool, default=False
        Write curves even when the model does not explain the take.
    refuse_mm : float, default=10.0
        A median marker-fit residual above this refuses the take (unless ``force``).
    max_spline_frames, max_rigid_frames : int
        Gap lengths for spline and rigid fills (:func:`fill_gaps`).
    filter_hz, filter_order : float, int
        Zero-phase Butterworth low-pass of the weights (None: no filter).
    flag_mm : float, default=2.0
        Frames whose marker-fit residual exceeds this are flagged.
    chunk_frames, overlap_frames : int
        Frames solved at a time, and context on each side (None: enough
        for the gap filler and the filter, see :meth:`overlap`).
    units : {"mm", "cm", "m"}, optional
        What the file's numbers really are, whatever it declares.
    min_stable : int, default=3
        Frames seeing fewer stabilisation markers are stabilised on all.
    refine_pose : bool, default=True
        Correct the head poses with every marker (:func:`refine_poses`).
    smooth_pose : bool, default=True
        Smooth the head poses over time (:func:`~mocaptools.session.steps.smooth_poses`,
        smoothness by cross-validation on the take's own poses).
    assign : bool, default=True
        Re-label every frame: observed points (every capture column, the
        unmatched ones too) go to the markers where the solved rig predicts
        them (:func:`assign_markers`), within ``gate_mm``; the frame is then solved again.
    gate_mm : float, default=5.0
    head : glob patterns
        Layout markers to stabilise the head on, instead of the layout's stabilisation markers.
    ignore : glob patterns
        Capture columns to leave out (``Unlabeled*``, a broken marker).
    blas_threads : int or None, default=1
        BLAS threads while solving: the per-chunk algebra is small matrices,
        where threads only contend (twice as fast on a busy two-core machine).
        None: the library's default.
    workers : int or None, default=None
        Processes solving chunks at once (the chunks are independent, so the
        result is the same for any number). None: one per core, at most
        :data:`MAX_WORKERS`; 1: everything in this process.
    """

    neutral_frames: int = 0
    neutral: Any = None
    force: bool = False
    refuse_mm: float = 10.0
    max_spline_frames: int = 10
    max_rigid_frames: int | None = None
    filter_hz: float | None = None
    filter_order: int = 4
    flag_mm: float = 2.0
    chunk_frames: int = CHUNK_FRAMES
    overlap_frames: int | None = None
    units: str | None = None
    min_stable: int = 3
    refine_pose: bool = True
    smooth_pose: bool = True
    assign: bool = True
    gate_mm: float = ASSIGN_GATE_M * 1e3
    head: tuple[str, ...] = ()
    ignore: tuple[str, ...] = ()
    blas_threads: int | None = 1
    workers: int | None = None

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
        self.check_units()

    def check_units(self) -> None:
        if self.units is not None and self.units not in UNIT_NAMES:
            raise ConfigError(f"units must be one of {', '.join(UNIT_NAMES)}, got {self.units!r}")

    def overlap(self, rate: float) -> int:
        """Frames of context on each side of a chunk."""
        if self.overlap_frames is not None:
            return int(max(0, self.overlap_frames))
        need = 4 * (self.max_spline_frames + SPLINE_CONTEXT)
        if self.filter_hz:
            need = max(need, math.ceil(4 * rate / self.filter_hz))
        return int(min(max(need, 64), self.chunk_frames))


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
            if prev_tail is None or cur.shape[0] >= overlap:
                prev_tail = cur[-overlap:]
            else:
                prev_tail = np.concatenate([prev_tail, cur])[-overlap:]
        cur = nxt


# -- the steps ------------------------------------------------------------------------


def _in_units(take: MarkerTake, units: str | None) -> MarkerTake:
    """An in-memory take read as ``units`` instead of what it declares (a C3D file is converted by its reader)."""
    if units is None:
        return take
    have = METRES_PER_UNIT.get(str(take.meta.get("units", "mm")).lower(), 1e-3)
    factor = METRES_PER_UNIT[units] / have
    if factor == 1.0:
        return take
    return MarkerTake(take.positions * factor, take.labels, take.rate, dict(take.meta) | {"units_override": units})


def _check_spacing(X: np.ndarray, model: SessionModel, source: str, declared: str) -> None:
    """Stop when marker spacings are far from the layout's (wrong units)."""
    from ..solve.model import check_spacing

    check_spacing(X, model.neutral, source, declared)


@dataclass
class _Accumulator:
    """The per-frame results, filled chunk by chunk in order (:meth:`grow` makes room).

    The arrays are made at the first :meth:`grow`, once the pool has forked
    its workers: made before, their pages would be the workers' too, and
    every page this process then fills would be kept twice (copied on
    write): 70 MB of a 1-hour take.
    """

    declared: int  # the frames the take declares
    L: int
    K: int
    columns: int = 0  # capture columns: the assignment's values (the smallest int that holds them: an hour of 60
    # markers on up to 127 columns in 26 MB)

    def __post_init__(self) -> None:
        self.assign_dtype = next(t for t in (np.int8, np.int16, np.int32) if self.columns < np.iinfo(t).max)
        self.n = 0
        self.counts = {name: 0 for name in METHODS.values()} | {"from_rig": 0}
        self.observed = 0
        self.fallback = 0

    def grow(self, n: int) -> None:
        """Room for ``n`` frames: the declared ones at the first call, more for files that hold more frames
        than they declare (streamed reader)."""
        if n <= self.n:
            return
        extra = (max(n, self.declared) if self.n == 0 else n) - self.n
        new = {"W": np.zeros((extra, self.L), dtype=np.float32), "R": np.full((extra, 3, 3), np.nan),
               "t": np.full((extra, 3), np.nan), "stab": np.full(extra, np.nan, dtype=np.float32),
               "res": np.full(extra, np.nan, dtype=np.float32), "flags": np.zeros(extra, dtype=np.uint8),
               "assign": np.full((extra, self.K), -1, dtype=self.assign_dtype)}
        for key, block in new.items():
            setattr(self, key, block if self.n == 0 else np.concatenate([getattr(self, key), block]))
        self.n += extra


def _process(X: np.ndarray, lo: int, hi: int, model: SessionModel, offsets: np.ndarray, stable_mask: np.ndarray | None,
             matched: np.ndarray, opts: SessionOptions, rate: float) -> dict[str, Any]:
    """One window (n, K, 3) in layout order → results for its core frames ``lo:hi``.

    ``offsets`` (K, 3): where the markers sit from the layout (head frame,
    :func:`neutral_offsets`), removed before anything reads the markers.
    """
    R, t, valid, fallback = _head_poses(X, model.neutral + offsets, stable_mask, opts.min_stable,
                                        _stand_ins(model, stable_mask))
    S = np.matmul(X - t[:, None], R) - offsets  # x_head = R.T (x - t), row-vector form; NaN where missing or no pose
    filled = fill_gaps(S, max_spline_frames=opts.max_spline_frames, max_rigid_frames=opts.max_rigid_frames)
    F = filled.positions
    seen = np.isfinite(S[..., 0])
    skin = model.skin
    need = ~np.isfinite(F[..., 0]) | ~skin[None]
    inputs = F.copy()
    inputs[:, ~skin] = np.nan
    inputs, no_data = _rig_fill(inputs, need, seen & skin[None], model)
    ok = ~no_data
    if not need.any() and not filled.method.any():
        S = inputs  # every marker seen on the skin, nothing filled: the same values, moved once below, not twice
    if opts.refine_pose:
        # every marker, the expression projected out: a better head pose than the stabilisation markers alone
        phys = inputs
        if not skin.all():
            phys = inputs.copy()
            phys[:, ~skin] = np.where(np.isfinite(F[:, ~skin]), F[:, ~skin], model.neutral[~skin])
        use = ok & valid
        rows = slice(None) if use.all() else np.flatnonzero(use)
        if use.any():
            E, d, _ = refine_poses(phys[rows], model.pose_basis)
            if S is not inputs:
                S[rows] = np.matmul(S[rows] - d[:, None], E)
            inputs[rows] = np.matmul(inputs[rows] - d[:, None], E)
            t[rows] = t[rows] + np.einsum("nij,nj->ni", R[rows], d)
            R[rows] = R[rows] @ E
    if opts.smooth_pose:  # the head moves smoothly, a few markers' per-frame fit does not
        E, d = smoothing_correction(R, t, valid, model.neutral.mean(0))
        if S is inputs:
            S = inputs = np.matmul(inputs - d[:, None], E)
        else:
            S, inputs = np.matmul(S - d[:, None], E), np.matmul(inputs - d[:, None], E)
        t, R = t + np.einsum("nij,nj->ni", R, d), R @ E
    W = np.zeros((X.shape[0], len(model.shape_names)))
    if ok.any():
        robust_seen = seen & skin[None]
        refits = opts.refine_pose and skin.all() and model.meta.get("rig_aware")  # no cap: alternate pose and expression
        quick = bool(refits) and model.fast is not None
        W[ok], cur = _robust_predict(model, inputs[ok], robust_seen[ok], quick=quick)
        if refits:
            W = _pose_refits(model, ok & valid, ok, W, cur, inputs, S, R, t, robust_seen, quick, opts.smooth_pose)
    if not np.isfinite(W).all():
        raise SolveError("the model predicted non-finite weights")
    W = np.clip(W, model.lo, model.hi)
    if opts.filter_hz and ok.sum() > 1:
        W = np.clip(_lowpass(W, rate, opts.filter_hz, opts.filter_order), model.lo, model.hi)
    c = slice(lo, hi)
    Wc = W[c]
    D = model.deltas.reshape(model.deltas.shape[0], -1)
    face = (W @ D).reshape(W.shape[0], -1, 3)  # the solved face's marker motion: the residual here, the prediction below
    fit = face[c] + model.neutral
    d2 = np.where(seen[c], point_sq_norms(fit - S[c]), 0.0)  # NaN where unseen, replaced by 0
    with np.errstate(invalid="ignore", divide="ignore"):
        use = seen[c] & skin[None]
        res = np.sqrt((d2 * use).sum(1) / use.sum(1)) * 1e3
        st = seen[c] & model.stable[None]
        stab = np.sqrt((d2 * st).sum(1) / st.sum(1)) * 1e3
    stab[~valid[c]] = np.nan
    flags = np.zeros(hi - lo, dtype=np.uint8)
    flags[~valid[c]] |= NO_POSE
    rig_filled = need[c] & (skin & matched)[None]  # markers the capture lacks altogether are in the label report
    flags[rig_filled.any(1)] |= FILLED_FROM_RIG
    flags[res > opts.flag_mm] |= HIGH_RESIDUAL
    flags[no_data[c]] |= NO_DATA
    m = filled.method[c]
    R[~valid] = np.nan
    t[~valid] = np.nan
    head_fit = face + (model.neutral + offsets)
    pred = np.matmul(head_fit, R.transpose(0, 2, 1)) + t[:, None]  # where each marker should be seen (NaN: no pose)
    return {
        "pred": pred, "W": Wc, "R": R[c], "t": t[c], "stab": stab, "res": res,
        "flags": flags, "observed": int((m == 0).sum()), "spline": int((m == SPLINE).sum()),
        "rigid": int((m == RIGID).sum()), "unfilled": int((m == UNFILLED).sum()),
        "from_rig": int(rig_filled.sum()), "fallback": int(fallback[c].sum()),
    }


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
    opts.check_units()
    if isinstance(source, MarkerTake):
        source = _in_units(source, opts.units)
        first_take = source
        chunks: Iterator[MarkerTake] = _chunks_of(source, opts.chunk_frames)
        name = str(source.meta.get("source", "take"))
    else:
        from ..io.c3d import iter_markers

        name = str(source)
        chunks = iter_markers(source, chunk_frames=opts.chunk_frames, units=opts.units)  # metres, converted once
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
    ignored = matching(first.labels, opts.ignore)
    stable_all = model.stable
    if opts.head:
        stable_all = matching(model.layout.labels, opts.head)
        if stable_all.sum() < 3:
            raise ConfigError(f"{name}: --head {' '.join(opts.head)} matches {int(stable_all.sum())} layout markers, "
                              "at least 3 are needed")
    stable = stable_all & match.matched & ~np.isin(match.columns, np.flatnonzero(ignored))
    if stable.sum() < 3 and not opts.head:  # no head markers: the markers the rig's shapes move least stand in
        stable = model.quiet & match.matched & ~np.isin(match.columns, np.flatnonzero(ignored))
    stable_mask = stable if stable.sum() >= 3 else None
    overlap = opts.overlap(rate)
    acc = _Accumulator(n_total, len(model.shape_names), len(model.layout), len(first.labels))
    state: dict[str, Any] = {"offsets": None}

    sim = model.similarity

    def in_rig(P: np.ndarray) -> np.ndarray:
        """Capture columns (metres) with the ignored ones missing, in the rig's frame (the calibration's similarity)."""
        if ignored.any():
            P = np.where(ignored[None, :, None], np.nan, P)
        if sim is not None:  # the calibration's capture → rig similarity: head poses and outputs in the rig's frame
            P = sim.apply(P.reshape(-1, 3)).reshape(P.shape)
        return P

    def to_rig(P: np.ndarray) -> np.ndarray:
        return match.apply(in_rig(P))

    stretch, neutral_how = _neutral_stretch(opts, model, name, n_total)
    if stretch is None and neutral_how == "auto":
        stored = _stored_offsets(model)
        stretch = _auto_stretch(source, opts, model, to_rig, stable_mask, match, rate, n_total, name, stored)
        if stretch is not None:
            neutral_how = "smallest solved expression"
        elif stored is not None:
            state["offsets"] = stored
            neutral_how = "calibration offsets"
        else:
            neutral_how = "off (no stretch near rest)"
    state["neutral_how"] = neutral_how
    if stretch is not None:
        a, b = stretch
        Xn = to_rig(_frames_of(source, a, b, opts.chunk_frames, name, opts.units))
        _check_spacing(Xn, model, name, str(first.meta.get("units", "mm")) if opts.units is None else opts.units)
        state["offsets"] = neutral_offsets(Xn, model, stable_mask, opts, rate)
        state["neutral"] = {"frames": [a, b], "from": neutral_how}

    threads = blas_threads(opts.blas_threads) if opts.blas_threads else contextlib.nullcontext()
    with threads:
        n = _run((part.positions for part in _prepend(first, chunks)), in_rig, overlap, state, opts, model, name, first,
                 stable_mask, match, rate, acc, n_total, progress)
    if acc.counts["observed"] == 0:
        raise ReadError(f"{name}: every sample of the {match.n_matched} matched markers is missing")
    return _finish(acc, n, rate, model, match, opts, name, stable, first_take, state["offsets"], state.get("neutral"),
                   state.get("neutral_how"))


def _neutral_stretch(opts: SessionOptions, model: SessionModel, name: str,
                     n_total: int) -> tuple[tuple[int, int] | None, str]:
    """The neutral frames ``(start, stop)`` of this take, or None, and where they come from."""
    if opts.neutral_frames:
        return None, "first frames"
    if isinstance(opts.neutral, str):
        if opts.neutral != "off":
            raise ConfigError(f"neutral must be a frame, (start, stop), 'off' or None, got {opts.neutral!r}")
        return None, "off"
    if opts.neutral is not None:
        a, b = (int(opts.neutral), int(opts.neutral) + 1) if np.isscalar(opts.neutral) else map(int, opts.neutral)
        if not 0 <= a < b <= n_total:
            raise ConfigError(f"{name}: neutral frames {a}:{b} are outside the take's {n_total} frames")
        return (a, b), "given"
    prov = getattr(model.layout, "provenance", {}) or {}
    stretch = prov.get("neutral")
    same = (prov.get("method") == "calibrate" and stretch
            and Path(str(prov.get("source", ""))).name == Path(name).name
            and int(prov.get("take_frames", n_total)) == n_total)
    if same:
        return (int(stretch[0]), min(int(stretch[1]), n_total)), "calibration"
    # another take of a calibrated session: look for its own neutral stretch; a layout as designed (a simulated
    # take, markers where the layout says) has nothing to calibrate out
    return None, "auto" if prov.get("method") == "calibrate" else "off"


def _stored_offsets(model: SessionModel) -> np.ndarray | None:
    """The skin markers' offsets ``calibrate`` saw at its neutral stretch (K, 3), layout order, or None."""
    from .calibrate import NEUTRAL_OFFSETS_KEY

    stored = (getattr(model.layout, "provenance", {}) or {}).get(NEUTRAL_OFFSETS_KEY)
    if not stored:
        return None
    out = np.zeros_like(model.neutral)
    for k, label in enumerate(model.layout.labels):
        if label in stored:
            out[k] = np.asarray(stored[label], dtype=np.float64)
    return out if np.isfinite(out).all() else None


def _auto_stretch(source: MarkerTake | str | Path, opts: SessionOptions, model: SessionModel, to_rig, stable_mask,
                  match: LabelMatch, rate: float, n_total: int, name: str,
                  offsets: np.ndarray | None = None) -> tuple[int, int] | None:
    """Solve every k-th frame (at most :data:`NEUTRAL_SCAN`), pick the stretch whose solved expression is smallest.

    ``offsets`` are removed first (those ``calibrate`` stored, for another
    take of a calibrated session).

    None when even that stretch is not near rest (its frames' largest weight
    above :data:`NEUTRAL_MAX_WEIGHT` on average): a take without a neutral
    moment keeps its markers where they are.
    """
    from dataclasses import replace

    step = max(1, -(-n_total // NEUTRAL_SCAN))
    if isinstance(source, MarkerTake):
        P = source.positions[::step]
    else:
        from ..io.c3d import iter_markers

        parts = []
        for chunk in iter_markers(source, chunk_frames=opts.chunk_frames, units=opts.units):
            g = int(chunk.meta["frame_offset"]) + np.arange(chunk.n_frames)
            parts.append(chunk.positions[g % step == 0])
        P = np.concatenate(parts) if parts else np.zeros((0, len(match.capture_labels), 3))
    w = max(1, int(round(NEUTRAL_SECONDS * rate / step)))
    if P.shape[0] < w:
        return None
    X = to_rig(P)
    quick = replace(opts, filter_hz=None, assign=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = _process(X, 0, X.shape[0], model, np.zeros_like(model.neutral) if offsets is None else offsets,
                       stable_mask, match.matched, quick, rate / step)
    W = out["W"]
    bad = (out["flags"] & (NO_DATA | NO_POSE)) > 0
    score = np.where(bad, np.inf, W.sum(1))
    top = np.where(bad, np.inf, W.max(1))
    mean = np.convolve(np.where(np.isfinite(score), score, 1e6), np.ones(w) / w, mode="valid")
    a = int(np.argmin(mean))
    if not np.mean(top[a : a + w]) <= NEUTRAL_MAX_WEIGHT:
        return None
    start = a * step
    return start, min(start + max(1, int(round(NEUTRAL_SECONDS * rate))), n_total)


def _frames_of(source: MarkerTake | str | Path, a: int, b: int, chunk_frames: int, name: str,
               units: str | None = None) -> np.ndarray:
    """Frames ``a:b`` of a take or a C3D file (capture columns, metres; ``units`` overrides the file's)."""
    if isinstance(source, MarkerTake):
        return source.positions[a:b]
    from ..io.c3d import iter_markers

    parts = []
    for chunk in iter_markers(source, chunk_frames=chunk_frames, units=units):
        s = int(chunk.meta["frame_offset"])
        if s + chunk.n_frames > a and s < b:
            parts.append(chunk.positions[max(a - s, 0) : b - s])
        if s + chunk.n_frames >= b:
            break
    if not parts:
        raise ReadError(f"{name}: neutral frames {a}:{b} are outside the take")
    return np.concatenate(parts)


def _run(chunks: Iterator[np.ndarray], in_rig: Callable[[np.ndarray], np.ndarray], overlap: int, state: dict[str, Any],
         opts: SessionOptions, model: SessionModel, name: str, first: MarkerTake, stable_mask: np.ndarray | None,
         match: LabelMatch, rate: float, acc: "_Accumulator", n_total: int, progress: Progress | None) -> int:
    """Solve every window of capture columns (``chunks``, metres, ``in_rig`` moves them into the rig's frame)
    into ``acc``; returns the number of frames done.

    The first window sets what every window shares (the spacing check, the
    neutral offsets, the relocated model); then every window is solved by
    ``opts.workers`` processes (:func:`_pool`), with at most one waiting for
    a worker, and the results are kept in order as they come.
    """
    windows = _windows(chunks, overlap)
    head = next(windows, None)
    if head is None:
        return 0
    X = match.apply(in_rig(head[0]))
    _check_spacing(X, model, name, str(first.meta.get("units", "mm")) if opts.units is None else opts.units)
    if state["offsets"] is None:
        state["offsets"] = (neutral_offsets(X[: opts.neutral_frames], model, stable_mask, opts, rate)
                            if opts.neutral_frames else np.zeros_like(model.neutral))
    model = model.relocated(state["offsets"])  # markers glued off their layout point: the deltas where they are

    shared = (in_rig, model, state["offsets"], stable_mask, match, opts, rate)
    done = 0

    def keep(result: tuple[dict[str, Any], np.ndarray, int]) -> None:
        nonlocal done
        out, A, n = result
        s, e = done, done + n
        acc.grow(e)
        acc.assign[s:e] = A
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

    pool, workers = _pool(opts.workers, n_total, opts.chunk_frames)
    if pool is not None and model.meta.get("smooths"):
        from ..solve.banded import prepare

        prepare()  # the workers fork with the smoothed solve's compiled kernels: one copy shared, not one each
    if pool is None:
        for window in _prepend(head, windows):
            keep(_solve_window(*window, *shared))
        return done
    global _SHARED
    pending: deque = deque()
    try:
        with _FORK:  # the first submit forks every worker (start method "fork"): they inherit _SHARED, nothing is pickled
            _SHARED = shared
            try:
                pending.append(pool.submit(_solve_shared, head))
            finally:
                _SHARED = None
        for window in windows:
            pending.append(pool.submit(_solve_shared, window))
            while len(pending) > workers or (pending and pending[0].done()):
                keep(pending.popleft().result())
        while pending:
            keep(pending.popleft().result())
    except BaseException as exc:
        # an error or Ctrl-C: no new chunk starts, and the workers finish the ones they hold (one each). Killing
        # them instead can cut a result half written into the pool's pipe, where the pool's reader then waits for
        # ever, and this process with it when it exits.
        pool.shutdown(wait=True, cancel_futures=True)
        if isinstance(exc, BrokenProcessPool):
            raise SolveError(f"{name}: a worker process died while solving (out of memory? --workers 1 solves in "
                             "one process)") from None
        raise
    pool.shutdown()
    return done


#: What every window's solve shares, set while the workers are forked (they inherit it), and the lock that keeps
#: two conversions in threads of one process from forking with each other's.
_SHARED: tuple | None = None
_FORK = threading.Lock()


def _solve_shared(window: tuple[np.ndarray, int, int]) -> tuple[dict[str, Any], np.ndarray, int]:
    return _solve_window(*window, *_SHARED)


def _pool(workers: int | None, frames: int, chunk: int) -> tuple[Any, int]:
    """A pool of ``workers`` forked processes (None: one per core, at most :data:`MAX_WORKERS`) and their
    number, or (None, 1) to solve here: one worker or one window, not Linux, already inside a daemon process
    (a pool's worker), or no semaphores for a pool."""
    import multiprocessing
    import os

    if workers is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = min(cores, MAX_WORKERS)
    workers = min(int(workers), -(-frames // chunk))
    # fork only on Linux: macOS's system libraries are not fork-safe, Windows has no fork
    if workers < 2 or not sys.platform.startswith("linux") or multiprocessing.current_process().daemon:
        return None, 1
    try:
        return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_quiet_worker), workers
    except (OSError, ImportError):  # no sem_open, or no /dev/shm to make semaphores in (some containers)
        return None, 1


def _quiet_worker() -> None:
    """A worker leaves Ctrl-C to the parent, which lets it finish its chunk and start no other, and to SIGTERM
    it ends at once (not through the CLI's handler it inherited)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _solve_window(P: np.ndarray, lo: int, hi: int, in_rig: Callable[[np.ndarray], np.ndarray], model: SessionModel,
                  offsets: np.ndarray, stable_mask: np.ndarray | None, match: LabelMatch, opts: SessionOptions,
                  rate: float) -> tuple[dict[str, Any], np.ndarray, int]:
    """One window of capture columns → its results, the assignment of its core frames and their number."""
    C = in_rig(P)  # every capture column, for the per-frame assignment
    X = match.apply(C)  # the layout's markers
    base = np.where(match.matched, match.columns, -1)
    out = _process(X, lo, hi, model, offsets, stable_mask, match.matched, opts, rate)
    A = np.where(np.isfinite(X[..., 0]), base[None], -1)
    if opts.assign:
        pred = out["pred"]
        need = _needs_assignment(X, C, pred, base, opts.gate_mm * 1e-3)
        new = A.copy()
        if need.any():
            new[need] = assign_markers(C[need], pred[need], opts.gate_mm * 1e-3)
        named = A >= 0
        agree = float((new == A)[named].mean()) if named.any() else 1.0
        if agree < MIN_AGREEMENT:
            # the assignment would throw away most of the labelled samples: the labels are not what is
            # wrong, the model is (the residual check says so); keep the labels as they are
            new = A
        if (new != A).any():
            A = new
            X2 = np.where((A >= 0)[..., None], np.take_along_axis(C, np.maximum(A, 0)[..., None], axis=1), np.nan)
            out = _process(X2, lo, hi, model, offsets, stable_mask, match.matched, opts, rate)
    out.pop("pred")  # where the markers should be: the assignment's, not kept
    return out, A[lo:hi], hi - lo


def _prepend(first, rest: Iterator) -> Iterator:
    yield first
    yield from rest


def _finish(acc: _Accumulator, n: int, rate: float, model: SessionModel, match: LabelMatch, opts: SessionOptions,
            name: str, stable: np.ndarray, first: MarkerTake, offsets: np.ndarray | None,
            neutral_info: dict[str, Any] | None = None, state_how: str | None = None) -> Session:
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

    rot = Rotation.from_matrix(R)  # once: the conversion is most of this function's time on a long take
    rel = Rotation.from_quat(_quat_product(rot.mean().inv().as_quat(), rot.as_quat()))
    ang = np.radians(rotation_to_euler(rel, "YXZ"))  # about the take's mean head orientation
    channels = {"HeadYaw": ang[:, 0], "HeadPitch": ang[:, 1], "HeadRoll": ang[:, 2]}
    meta = {"source": name, "generator": "mocaptools solve", "model": model.name, "layout": getattr(model.layout, "name", "")}
    first_frame = int(first.meta.get("first_frame", 1) or 1)
    if first_frame > 1:  # the capture system's frame number of the take's first frame: where its timecode starts
        meta["start_seconds"] = (first_frame - 1) / rate
    curves = Curves(W, list(model.shape_names), rate, None, channels, meta)
    res, stab = acc.res[:n], acc.stab[:n]
    flagged = flags > 0
    flag_report = {"frames": int(flagged.sum()), "threshold_mm": opts.flag_mm,
                   "by": {FLAG_NAMES[b]: int(((flags & b) > 0).sum()) for b in FLAG_NAMES}, "ranges": _runs(flagged)}
    stab_report = {"markers": int(stable.sum()) if stable.sum() >= 3 else int(match.n_matched),
                   "on": "stabilisation markers" if stable.sum() >= 3 else "all markers (fewer than 3 stabilisation markers matched)",
                   "labels": [l for l, s in zip(model.layout.labels, stable) if s],
                   "frames": n, "unfitted": int((~valid).sum()), "fallback": int(acc.fallback),
                   "refined": bool(opts.refine_pose),
                   "residual_mm": _quantiles(stab)}
    off_mm = np.linalg.norm(offsets, axis=1) * 1e3 if offsets is not None else np.zeros(0)
    used = bool(opts.neutral_frames or neutral_info)
    neutral = {"frames": neutral_info["frames"] if neutral_info else opts.neutral_frames,
               "from": neutral_info["from"] if neutral_info else ("first frames" if opts.neutral_frames else
                                                                   state_how or "off"),
               "offset_mm": _quantiles(off_mm) if used else {}}
    med = float(np.nanmedian(res)) if np.isfinite(res).any() else np.inf
    if med > opts.refuse_mm and not opts.force:
        raise SolveError(f"{name}: the model does not explain this take: median marker-fit residual {med:.1f} mm "
                         f"(over {opts.refuse_mm:g} mm); wrong model or not a face capture? (--force writes it anyway)")
    labels_report = match.to_dict() | _assignment_report(acc.assign[:n], match, first.labels, model.layout.labels)
    report = {
        "source": name, "frames": n, "rate": rate, "model": model.name, "layout": getattr(model.layout, "name", ""),
        "units": {"declared": first.meta.get("units", "mm"), "override": opts.units},
        "labels": labels_report, "labels_summary": match.summary() + _assignment_line(labels_report),
        "stabilisation": stab_report, "neutral": neutral, "gaps": dict(acc.counts),
        "filter_hz": opts.filter_hz, "residual_mm": _quantiles(res), "flagged": flag_report,
        "per_frame": {"residual_mm": _rounded(res), "stabilisation_mm": _rounded(stab), "flags": flags.tolist()},
    }
    return Session(curves, head, res, stab, flags, report)


