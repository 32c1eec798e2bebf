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

Chunks overlap by ``overlap_frames`` on each side, so gap fills and the
filter see context across chunk boundaries (poses are per frame); only each
chunk's own frames are kept. Weights accumulate as float32 (an hour at
120 Hz with 53 shapes is 92 MB).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from ..curves import Curves
from ..errors import ConfigError, ReadError, SolveError
from ..markers import MarkerTake
from .gaps import METHODS, RIGID, SPLINE, UNFILLED, fill_gaps
from .labels import LabelMatch, match_labels
from .pose import RigidMotion, matrix_to_euler, weighted_kabsch
from .stabilise import stabilise

#: Per-frame flags (bits of ``Session.flags``).
NO_POSE, FILLED_FROM_RIG, HIGH_RESIDUAL, NO_DATA = 1, 2, 4, 8
FLAG_NAMES = {NO_POSE: "no head pose (interpolated)", FILLED_FROM_RIG: "markers predicted from the rig",
              HIGH_RESIDUAL: "marker-fit residual above the threshold", NO_DATA: "no marker seen (weights interpolated)"}
#: Spline context (frames) :func:`fill_gaps` looks at on each side of a gap.
SPLINE_CONTEXT = 10
#: Tikhonov pull (relative to the mean diagonal) of the rig fit that predicts missing markers.
RIG_FIT_ALPHA = 1e-4
#: Frames that must share a pattern of seen markers for one shared normal matrix in the rig fill.
SHARED_PATTERN_FRAMES = 8
#: Ridge term of the expression space behind the pose refinement (relative to the mean diagonal of AᵀA).
POSE_ALPHA = 1e-5
#: Gauss-Newton steps of the pose refinement (one is usually enough: the problem is nearly linear).
POSE_STEPS = 1
#: Share of the skin markers (and the least number) that stand in for missing stabilisation markers.
QUIET_FRACTION, QUIET_MIN = 1 / 3, 4
#: Robust reweightings of the fit on those stand-ins (the expression-aware refinement follows).
QUIET_TUKEY_STEPS = 3
#: Marker motion (m, RMS over the shapes) at which a marker counts half in the pose refit.
RIGID_SCALE_M = 1e-3
#: Pose/expression alternations after the first solve (:func:`_pose_from_fit`).
POSE_REFITS = 2
#: Largest pose correction (degrees, millimetres) the refinement may make to the stabilisation fit.
POSE_MAX_DEG, POSE_MAX_MM = 5.0, 10.0
#: Huber steps of the robust solve, threshold (robust scales) and smallest scale (metres).
ROBUST_STEPS, ROBUST_K, ROBUST_FLOOR_M = 3, 1.345, 0.5e-3
#: Observed points farther than this (metres) from where the solved rig puts a marker are never assigned to it.
ASSIGN_GATE_M = 5e-3
#: Frames the automatic neutral search solves at most, the stretch it looks for (s), and how far from rest it may be.
NEUTRAL_SCAN, NEUTRAL_SECONDS, NEUTRAL_MAX_WEIGHT = 2000, 0.5, 0.25
#: A window's assignment is used only if it keeps at least this share of the samples the labels gave.
MIN_AGREEMENT = 0.5
UNIT_FACTORS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


Predict = Callable[[np.ndarray], np.ndarray]
#: ``fast(P, W0, polish, like)`` → ``(W, info)``: weights of markers ``P`` started from the guess ``W0``, the smoothed
#: solve exact or not, the per-take estimates (noise, prior, smoothing) those of the earlier solve ``like``.
FastPredict = Callable[[np.ndarray, "np.ndarray | None", bool, Any], tuple[np.ndarray, Any]]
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
    fast : callable or None
        For solvers that take them (the rig-aware ones): ``fast(P, W0, polish, like)``,
        the prediction started from a guess, with ``polish=False`` the
        smoothed solve left at its ADMM answer, with ``like`` (the ``info`` an
        earlier call returned) its per-take estimates reused: the pose refits' cheap solves.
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
    relocate: Callable[[np.ndarray], "SessionModel"] | None = None
    fast: "FastPredict | None" = None

    @functools.cached_property
    def similarity(self):
        """Capture → rig similarity found by ``calibrate`` (stored in the layout), or None."""
        from .calibrate import Similarity

        data = getattr(self.layout, "provenance", {}).get("similarity")
        return Similarity.from_dict(data) if data else None

    @property
    def stable(self) -> np.ndarray:
        return np.asarray(self.layout.stabilisation, dtype=bool)

    @functools.cached_property
    def rigidity(self) -> np.ndarray:
        """Weight (K,) of each marker in a pose fit: 1 / (RIGID_SCALE² + its mean square motion over the shapes)."""
        return 1.0 / (RIGID_SCALE_M**2 + (self.deltas * self.deltas).sum(-1).mean(0))

    @functools.cached_property
    def quiet(self) -> np.ndarray:
        """Stand-ins for stabilisation markers (K,): the third of the skin markers the shapes move least (at least 4).

        A layout made for expressions alone (K-means, greedy) has no marker on
        the rigid part of the head; a robust fit on all of them locks onto
        whatever moves together (the jaw's markers when the mouth opens).
        """
        motion = np.sqrt((self.deltas * self.deltas).sum(-1).max(0))
        cand = np.flatnonzero(self.skin)
        n = min(cand.size, max(QUIET_MIN, int(np.ceil(cand.size * QUIET_FRACTION))))
        mask = np.zeros(len(motion), dtype=bool)
        mask[cand[np.argsort(motion[cand], kind="stable")[:n]]] = True
        return mask

    @functools.cached_property
    def pose_basis(self) -> "PoseBasis":
        """The markers' expression space, for the head-pose refinement."""
        return PoseBasis.of(self.neutral, self.deltas)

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


    @classmethod
    def from_model(cls, model, rig, *, rig_path: str | None = None) -> "SessionModel":
        """The session model of a trained :class:`~mocaptools.solve.model.Model` and the rig it was trained on.

        The rig gives the layout's point rig (gap prediction and the
        marker-fit residual): it must have the model's shapes and put the
        layout's markers where the model's neutral has them.
        """
        model.check_rig(rig)
        model.layout.check(rig)
        neutral = model.layout.positions(rig)
        off = float(np.abs(neutral - model.neutral).max()) if neutral.shape == model.neutral.shape else np.inf
        if off > RIG_MATCH_M:
            raise SolveError(
                f"rig {rig.name!r} is not the rig model was trained on ({model.rig_name!r}): its layout markers sit up to "
                f"{off * 1e3:.2f} mm from the model's; pass the training rig"
            )

        from ..solve.model import is_rig_aware
        from ..solve.pairs import flatten_markers

        metric = is_rig_aware(model.solver)

        def predict(P: np.ndarray) -> np.ndarray:
            # Model.predict without its per-call checks of the marker frame: the session
            # checked the spacing once, and stabilised markers are in the rig's frame by construction
            X = flatten_markers(P)
            W = np.asarray(model.solver.predict(X if metric else model.normaliser.transform(X)), dtype=np.float64)
            return np.clip(W.reshape(X.shape[0], -1), 0.0, 1.0)

        name = f"{model.solver_name} ({model.layout.name or 'layout'}, {model.rig_name or 'rig'})"
        session_model = cls.from_rig(rig, model.layout, predict, name=name, rig_path=rig_path, solver=model.solver_name,
                                     rig_aware=metric)
        session_model.fast = _fast_predict(model.solver)
        if metric and hasattr(model.solver, "A_"):
            session_model.relocate = functools.partial(_relocated, session_model, model.solver, rig)
        return session_model

    def relocated(self, offsets: np.ndarray) -> "SessionModel":
        """This model solving with each skin marker where the neutral stretch found it (rig-aware solvers only)."""
        return self if self.relocate is None else self.relocate(offsets)


def _fast_predict(solver: Any) -> "FastPredict | None":
    """``fast(P, W0, polish, like)`` of a solver whose ``solve`` takes them (rig-aware solvers), else None."""
    import inspect

    solve = getattr(solver, "solve", None)
    if solve is None or not {"W0", "polish", "like"} <= set(inspect.signature(solve).parameters):
        return None
    from ..solve.pairs import flatten_markers

    def fast(P: np.ndarray, W0: np.ndarray | None = None, polish: bool = False, like: Any = None) -> tuple[np.ndarray, Any]:
        X = flatten_markers(P)
        info = solver.solve(X, W0=W0, polish=polish, like=like)
        return np.clip(np.asarray(info.weights, dtype=np.float64).reshape(X.shape[0], -1), 0.0, 1.0), info

    # a final exact solve changes the answer only when the solver smooths over time or estimates per take (noise, prior)
    fast.final = getattr(solver, "smooth", 0) != 0 or getattr(solver, "noise", 0) is None  # type: ignore[attr-defined]
    return fast


#: Offsets (m) below which a marker is left where the layout put it.
RELOCATE_MIN_M = 1e-5


def _relocated(base: SessionModel, solver: Any, rig, offsets: np.ndarray) -> SessionModel:
    """``base`` with its skin markers moved onto the skin where the neutral stretch sees them.

    A marker glued 1 mm off its layout point moves as the skin there moves:
    removing its neutral offset alone leaves the wrong deltas, which multiplies
    the error of a 0.1 mm-jitter take by three. Each marker with an offset is
    snapped to the closest point of the rig's skin, and
    the rig-aware solver solves with the rig's deltas there (its neutral,
    prior and settings unchanged: the inputs have the offsets removed).
    """
    import copy

    from ..layout.geometry import snap
    from ..solve.pairs import flatten_markers

    move = base.skin & (np.linalg.norm(offsets, axis=1) > RELOCATE_MIN_M)
    if not move.any():
        return base
    markers = list(base.layout.markers)
    tri, bary, _ = snap(rig, base.input_neutral[move] + offsets[move])
    for k, t, b in zip(np.flatnonzero(move), tri, bary):
        markers[k] = dataclasses.replace(markers[k], triangle=int(t), bary=tuple(b))
    moved = dataclasses.replace(base.layout, markers=markers)
    _, Di = moved.point_rig(rig)
    solver = copy.copy(solver)
    solver.A_ = Di.reshape(Di.shape[0], -1).T.copy()

    def predict(P: np.ndarray) -> np.ndarray:
        X = flatten_markers(P)
        return np.clip(np.asarray(solver.predict(X), dtype=np.float64).reshape(X.shape[0], -1), 0.0, 1.0)

    deltas = base.deltas.copy()
    deltas[:, move] = Di[:, move]
    return dataclasses.replace(base, predict=predict, deltas=deltas, input_deltas=Di, relocate=None,
                               fast=_fast_predict(solver), meta=base.meta | {"relocated": int(move.sum())})


#: Largest distance (m) between the model's neutral markers and the layout on the given rig.
RIG_MATCH_M = 1e-6


def model_rig_path(model) -> str | None:
    """The rig file a model records (``model.rig_path``, or ``rig_file`` in its provenance), if any."""
    value = getattr(model, "rig_path", None)
    if not value and isinstance(getattr(model, "provenance", None), dict):
        value = model.provenance.get("rig_file") or model.provenance.get("rig_path")
    return str(value) if value else None


def load_session_model(model_path: str | Path, rig_path: str | Path | None = None, *,
                       need_rig: bool = True, mesh: str | None = None) -> tuple[SessionModel, Any]:
    """Read a model file and its rig (``rig_path``, else the rig file the model records).

    ``mesh`` names the face mesh of a multi-mesh rig file; by default the one
    the model records when its own rig file is read.

    Returns the session model and the rig. The rig is always needed (its
    deltas at the markers predict what the capture misses and measure the
    fit); ``need_rig`` only words the error for outputs that embed it.
    """
    from ..io import read_rig
    from ..solve.model import load_model

    model = load_model(model_path)
    path = str(rig_path) if rig_path is not None else model_rig_path(model)
    if path is None:
        why = "glTF output and the marker fit need it" if need_rig else "the marker fit and gap prediction need it"
        raise ReadError(f"{model_path}: the model records no rig file and none was given ({why}): pass --rig RIG")
    if rig_path is None and not Path(path).exists():
        beside = Path(model_path).parent / path
        if Path(path).is_absolute() or not beside.exists():
            raise ReadError(f"{model_path}: the model's rig file {path} does not exist: pass --rig RIG")
        path = str(beside)
    if mesh is None and rig_path is None:
        mesh = (getattr(model, "provenance", None) or {}).get("rig_mesh")
    rig = read_rig(path, **({"mesh": mesh} if mesh else {}))
    return SessionModel.from_model(model, rig, rig_path=path), rig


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
    chunk_frames: int = 8192
    overlap_frames: int | None = None
    units: str | None = None
    min_stable: int = 3
    refine_pose: bool = True
    assign: bool = True
    gate_mm: float = ASSIGN_GATE_M * 1e3
    head: tuple[str, ...] = ()
    ignore: tuple[str, ...] = ()
    blas_threads: int | None = 1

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

    Frames that see the same markers share one normal matrix (a head band is
    predicted in every frame, gaps are rare): one bounded solve per common
    pattern, per-frame matrices for the rest. Returns the completed inputs
    and a mask of frames where nothing was seen.
    """
    from ..solve.qp import box_qp

    frames = np.flatnonzero(need.any(1))
    bad = np.zeros(inputs.shape[0], dtype=bool)
    if frames.size == 0:
        return inputs, bad
    D = model.input_deltas.reshape(model.input_deltas.shape[0], -1)  # (L, 3K)
    x0 = model.input_neutral.ravel()
    L = D.shape[0]
    alpha = RIG_FIT_ALPHA * np.trace(D @ D.T) / L
    Y = np.nan_to_num(inputs[frames].reshape(frames.size, -1) - x0) * np.repeat(seen[frames], 3, axis=1)
    W = np.empty((frames.size, L))
    patterns, which, counts = np.unique(seen[frames], axis=0, return_inverse=True, return_counts=True)
    which = which.ravel()
    rare = np.zeros(frames.size, dtype=bool)
    for p, pattern in enumerate(patterns):
        rows = np.flatnonzero(which == p)
        if counts[p] < SHARED_PATTERN_FRAMES:
            rare[rows] = True
            continue
        Dp = D * np.repeat(pattern, 3)
        W[rows] = box_qp(Dp @ D.T + alpha * np.eye(L), Y[rows] @ D.T, model.lo, model.hi)
    if rare.any():
        S = np.repeat(seen[frames[rare]], 3, axis=1).astype(np.float64)
        H = np.einsum("lj,fj,mj->flm", D, S, D) + alpha * np.eye(L)
        W[rare] = box_qp(H, Y[rare] @ D.T, model.lo, model.hi)
    pred = (W @ D + x0).reshape(frames.size, -1, 3)
    sub = inputs[frames]
    nf = need[frames]
    sub[nf] = pred[nf]
    inputs[frames] = sub
    bad[frames[~seen[frames].any(1)]] = True
    return inputs, bad


def neutral_offsets(X: np.ndarray, model: SessionModel, stable: np.ndarray | None, opts: "SessionOptions",
                    rate: float) -> np.ndarray:
    """Per-marker offsets (K, 3), head frame, of where frames ``X`` (held neutral) see the markers from the layout.

    Markers are never glued exactly where the layout puts them: subtracting
    these offsets from every frame makes the model see the markers where it
    was trained to (a neutral-frame calibration). Markers not seen get 0.
    """
    R, t, _, valid, _ = _head_poses(X, model.neutral, stable, opts.min_stable, rate, _stand_ins(model, stable))
    S = np.matmul(X - t[:, None], R)
    if opts.refine_pose:
        rows = np.flatnonzero(valid & np.isfinite(S).all((1, 2)))
        if rows.size:
            E, d, _ = refine_poses(S[rows], model.pose_basis)
            S[rows] = np.matmul(S[rows] - d[:, None], E)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers never seen: NaN, then 0
        off = np.nanmedian(S - model.neutral, axis=0)
    off = np.where(np.isfinite(off), off, 0.0)
    return _without_rigid_part(off, model)


def _without_rigid_part(off: np.ndarray, model: SessionModel) -> np.ndarray:
    """Offsets less their best rigid fit over the skin markers.

    The head pose of the neutral frames comes from a few markers, so their
    misplacement tilts it and every offset carries that tilt. A rigid part is
    a change of head frame, which the later poses absorb (their reference is
    neutral + offsets); what is left is each marker's own offset, which is
    what :meth:`SessionModel.relocated` needs.
    """
    use = model.skin & (np.abs(off).sum(1) > 0)
    if use.sum() < 3:
        return off
    ref = model.neutral[use]
    R, t, ok = weighted_kabsch(ref, (ref + off[use])[None], np.ones((1, int(use.sum()))))
    if not ok[0]:
        return off
    placed = np.matmul(model.neutral + off - t[0], R[0])  # x ← Rᵀ(x − t), row-vector form
    return placed - model.neutral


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
    from ..solve.model import check_spacing

    check_spacing(X, model.neutral, source, declared)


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
        self.assign = np.full((self.n, self.K), -1, dtype=np.int32)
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
        self.assign = np.concatenate([self.assign, np.full((extra, self.K), -1, dtype=np.int32)])
        self.n = n


def _stand_ins(model: SessionModel, stable: np.ndarray | None) -> bool:
    """True when the head is fitted on the quiet stand-ins (fewer than 3 stabilisation markers among them)."""
    return stable is not None and not (stable & ~model.quiet).any() and int((stable & model.stable).sum()) < 3


def _head_poses(X: np.ndarray, ref: np.ndarray, stable: np.ndarray | None, min_stable: int,
                rate: float, quiet: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame head poses: R, t (NaN without a fit), stabilisation residual (mm), valid, fallback.

    The robust fit runs on the stabilisation markers' columns only (the
    other markers would only be carried along); frames that see fewer than
    ``min_stable`` of them are fitted on every visible marker. ``quiet``:
    the markers are the rig's quietest stand-ins (:attr:`SessionModel.quiet`),
    which barely move, so the fit starts from a plain one (O(K) per frame,
    not the O(K²) distance check) and reweights :data:`QUIET_TUKEY_STEPS` times.
    """
    n = X.shape[0]
    if stable is None:
        st = stabilise(X, ref, None, rate=rate, min_markers=min_stable)
        R, t = st.motion.rotations, st.motion.translations
        return R, t, st.residual_mm, st.valid, st.fallback & st.valid
    cols = np.flatnonzero(stable)
    if cols.size == 3:
        # three markers leave a robust reweighting nothing to reject: one plain fit (the pose refinement follows)
        Xs = X[:, cols]
        seen = np.isfinite(Xs).all(-1)
        R, t, valid = weighted_kabsch(ref[cols], np.where(seen[..., None], Xs, 0.0), seen.astype(np.float64))
        R[~valid], t[~valid] = np.nan, np.nan
        res = np.full(n, np.nan)
    else:
        fit = {"init": "plain", "tukey_steps": QUIET_TUKEY_STEPS} if quiet else {}
        st = stabilise(X[:, cols], ref[cols], None, rate=rate, min_markers=3, **fit)
        R, t = st.motion.rotations.copy(), st.motion.translations.copy()
        res, valid = st.residual_mm.copy(), st.valid.copy()
    few = np.isfinite(X[:, cols, 0]).sum(1) < min_stable
    fallback = np.zeros(n, dtype=bool)
    if few.any():
        fb = stabilise(X[few], ref, None, rate=rate, min_markers=3)
        R[few], t[few], res[few], valid[few] = fb.motion.rotations, fb.motion.translations, fb.residual_mm, fb.valid
        fallback[few] = fb.valid
    return R, t, res, valid, fallback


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
        return cls(np.asarray(neutral, dtype=np.float64), Q.astype(np.float32), by_axis.astype(np.float32), sums)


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


def refine_poses(S: np.ndarray, basis: PoseBasis, *, steps: int = POSE_STEPS, max_deg: float = POSE_MAX_DEG,
                 max_mm: float = POSE_MAX_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expression-aware correction of head poses from complete head-frame markers ``S`` (n, K, 3).

    Returns ``E`` (n, 3, 3), ``d`` (n, 3) and ``ok`` (n,): the corrected
    markers are ``(s − d) @ E`` and the corrected pose ``R' = R E``,
    ``t' = t + R d``. A frame whose correction exceeds ``max_deg`` or
    ``max_mm`` (an outlier the robust first fit handled better) keeps its pose.
    """
    from scipy.spatial.transform import Rotation

    n = S.shape[0]
    E = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    d = np.zeros((n, 3))
    cur = S
    for _ in range(steps):
        step = _pose_step(cur, basis)
        if not np.isfinite(step).all():
            step = np.where(np.isfinite(step).all(1, keepdims=True), step, 0.0)
        Ei = Rotation.from_rotvec(step[:, :3]).as_matrix()
        d = d + np.einsum("nji,nj->ni", E, step[:, 3:])  # accumulated translation, first head frame
        E = E @ Ei
        cur = np.matmul(S - d[:, None], E)
        if np.abs(step).max() < 1e-9:
            break
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(E).as_rotvec(), axis=1))
    ok = (ang <= max_deg) & (np.linalg.norm(d, axis=1) <= max_mm * 1e-3)
    E[~ok] = np.eye(3)
    d[~ok] = 0.0
    return E, d, ok


def _process(X: np.ndarray, lo: int, hi: int, model: SessionModel, offsets: np.ndarray, stable_mask: np.ndarray | None,
             matched: np.ndarray, opts: SessionOptions, rate: float) -> dict[str, Any]:
    """One window (n, K, 3) in layout order → results for its core frames ``lo:hi``.

    ``offsets`` (K, 3): where the markers sit from the layout (head frame,
    :func:`neutral_offsets`), removed before anything reads the markers.
    """
    R, t, _, valid, fallback = _head_poses(X, model.neutral + offsets, stable_mask, opts.min_stable, rate,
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
            S[rows] = np.matmul(S[rows] - d[:, None], E)
            inputs[rows] = np.matmul(inputs[rows] - d[:, None], E)
            t[rows] = t[rows] + np.einsum("nij,nj->ni", R[rows], d)
            R[rows] = R[rows] @ E
    W = np.zeros((X.shape[0], len(model.shape_names)))
    if ok.any():
        robust_seen = seen & skin[None]
        refits = opts.refine_pose and skin.all() and model.meta.get("rig_aware")  # no cap: alternate pose and expression
        quick = bool(refits) and model.fast is not None
        W[ok], cur, info = _robust_predict(model, inputs[ok], robust_seen[ok], quick=quick)
        if refits:
            W = _pose_refits(model, ok & valid, ok, W, cur, info, inputs, S, R, t, robust_seen, quick)
    if not np.isfinite(W).all():
        raise SolveError("the model predicted non-finite weights")
    W = np.clip(W, model.lo, model.hi)
    if opts.filter_hz and ok.sum() > 1:
        W = np.clip(_lowpass(W, rate, opts.filter_hz, opts.filter_order), model.lo, model.hi)
    c = slice(lo, hi)
    Wc = W[c]
    D = model.deltas.reshape(model.deltas.shape[0], -1)
    fit = (Wc @ D).reshape(Wc.shape[0], -1, 3) + model.neutral
    d2 = np.where(seen[c], ((fit - np.nan_to_num(S[c])) ** 2).sum(-1), 0.0)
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
    head_fit = (W @ D).reshape(W.shape[0], -1, 3) + model.neutral + offsets
    pred = np.einsum("nij,nkj->nki", R, head_fit) + t[:, None]  # where each marker should be seen (NaN: no pose)
    return {
        "pred": pred, "W": Wc, "R": R[c], "t": t[c], "stab": stab, "res": res,
        "flags": flags, "observed": int((m == 0).sum()), "spline": int((m == SPLINE).sum()),
        "rigid": int((m == RIGID).sum()), "unfilled": int((m == UNFILLED).sum()),
        "from_rig": int(rig_filled.sum()), "fallback": int(fallback[c].sum()),
    }


def _pose_from_fit(inputs: np.ndarray, W: np.ndarray, model: SessionModel) -> tuple[np.ndarray, np.ndarray]:
    """Head-pose correction ``(E, d)`` (row-vector form, ``x ← (x − d) E``) that moves the skin markers onto the solved face.

    The stabilisation fit (and its expression-projected refinement) sees the
    expression through unbounded, unregularised weights; the solved face
    (bounded, with the solver's prior) explains it better, so the rigid fit of
    the markers to it is a better pose: one step of alternating pose and
    expression, as in ICP.
    """
    skin = model.skin
    D = model.deltas[:, skin]
    fit = (W @ D.reshape(D.shape[0], -1)).reshape(len(W), -1, 3) + model.neutral[skin]
    r = np.linalg.norm(inputs[:, skin] - fit, axis=-1)
    c = ROBUST_K * np.maximum(1.4826 * np.median(r, axis=1, keepdims=True), ROBUST_FLOOR_M)
    weights = np.minimum(1.0, c / np.maximum(r, 1e-12)) * model.rigidity[skin]  # Huber: a stray marker counts less
    Rk, tk, ok = weighted_kabsch(inputs[:, skin], fit, weights)
    E = np.swapaxes(Rk, 1, 2)
    d = -np.einsum("ni,nij->nj", tk, Rk)
    E[~ok], d[~ok] = np.eye(3), 0.0
    return E, d


#: Pose refits re-solve only the frames whose correction moves a marker by more than this (metres): a tenth of the
#: least jitter of a marker capture (0.1 mm); on ICT takes the second refit moves markers by ~6 µm and changes
#: the vertex error by 0.0001 mm.
REFIT_TOL_M = 1e-5


def _pose_refits(model: SessionModel, use: np.ndarray, ok: np.ndarray, W: np.ndarray, cur: np.ndarray, info: Any,
                 inputs: np.ndarray, S: np.ndarray, R: np.ndarray, t: np.ndarray, seen: np.ndarray,
                 quick: bool) -> np.ndarray:
    """:data:`POSE_REFITS` alternations of pose (:func:`_pose_from_fit`) and expression, in place on ``inputs, S, R, t``.

    Each refit moves every frame's pose; only frames that moved a marker by
    more than :data:`REFIT_TOL_M` are solved again (started from their
    weights), the others are where the last solve put them. With ``quick``
    the refits' solves start from the last weights, reuse the first solve's
    per-take estimates (noise, adapted prior, smoothing) and stop a smoothing
    solver at its ADMM answer (``model.fast``); one exact solve of the last
    winsorised markers gives the weights.
    """
    winsor = np.full_like(inputs, np.nan)
    winsor[ok] = cur
    for _ in range(POSE_REFITS):
        rows = np.flatnonzero(use)
        if not rows.size:
            break
        E, d = _pose_from_fit(inputs[rows], W[rows], model)
        new = np.matmul(inputs[rows] - d[:, None], E)
        moved = np.abs(new - inputs[rows]).max((1, 2)) > REFIT_TOL_M
        S[rows] = np.matmul(S[rows] - d[:, None], E)
        winsor[rows] = np.matmul(winsor[rows] - d[:, None], E)
        inputs[rows] = new
        t[rows] = t[rows] + np.einsum("nij,nj->ni", R[rows], d)
        R[rows] = R[rows] @ E
        mv = rows[moved]
        if not mv.size:
            break
        W[mv], winsor[mv], _ = _robust_predict(model, inputs[mv], seen[mv], quick=quick, W0=W[mv], like=info)
    if quick and getattr(model.fast, "final", True):
        W[ok] = model.fast(winsor[ok], W[ok], True, None)[0]  # the take's prior again, from the refitted poses
    return W


def _robust_predict(model: SessionModel, inputs: np.ndarray, seen: np.ndarray, steps: int = ROBUST_STEPS, *,
                    quick: bool = False, W0: np.ndarray | None = None,
                    like: Any = None) -> tuple[np.ndarray, np.ndarray, Any]:
    """Weights of complete ``inputs`` (n, K, 3), markers that stray from the solved rig pulled in (Huber IRLS).

    The model is a black box, so each step winsorises the observed markers
    instead of weighting them: a marker farther than ``HUBER_K`` robust
    scales from the rig at the current weights is moved onto that distance
    (Huber's pseudo-observations), and the weights are predicted again. A
    displaced or mislabelled marker then pulls like a marker at the
    threshold, not like one 10 mm away. Returns the weights, the
    winsorised inputs they were predicted from and the first solve's
    ``info`` (``quick`` only, else None). ``quick``: solved with
    ``model.fast`` (not polished), started from ``W0``, then from the last
    step's weights, the per-take estimates those of ``like`` (else of the first solve).
    """
    fast = model.fast if quick else None
    info = like

    def predict(P: np.ndarray, guess: np.ndarray | None) -> np.ndarray:
        nonlocal info
        if fast is None:
            return np.asarray(model.predict(P), dtype=np.float64)
        out, got = fast(P, guess, False, info)
        info = got if info is None else info
        return out

    W = predict(inputs, W0)
    if steps <= 0 or not seen.any() or not model.meta.get("rig_aware", True):
        return W, inputs, info  # a learned map's solved face is too rough to tell a stray marker (SOGP: 0.33 -> 0.72 mm with it)
    D = model.input_deltas.reshape(model.input_deltas.shape[0], -1)
    cur = inputs
    for _ in range(steps):
        fit = (np.clip(W, model.lo, model.hi) @ D).reshape(inputs.shape) + model.input_neutral
        r = np.linalg.norm(inputs - fit, axis=-1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # frames that see no skin marker: no scale, no change
            med = np.nanmedian(np.where(seen, r, np.nan), axis=1, keepdims=True)
        c = ROBUST_K * np.maximum(1.4826 * np.nan_to_num(med, nan=0.0), ROBUST_FLOOR_M)
        f = np.where(seen & (r > c), c / np.maximum(r, 1e-12), 1.0)
        if (f == 1.0).all():
            break
        cur = fit + f[..., None] * (inputs - fit)
        rows = np.flatnonzero((f < 1.0).any(1))
        W[rows] = predict(cur[rows], W[rows])
    return W, cur, info


def _needs_assignment(X: np.ndarray, C: np.ndarray, pred: np.ndarray, base: np.ndarray, gate_m: float) -> np.ndarray:
    """Frames whose labels the assignment could change: a labelled point beyond the gate of its marker's
    prediction (a swap, a displaced sample), or a point of another column within the gate of a marker the
    labels leave missing (an unlabelled fragment). The others keep their labels without an assignment."""
    posed = np.isfinite(pred[..., 0]).all(1)
    seen = np.isfinite(X[..., 0])
    with np.errstate(invalid="ignore"):
        far = (seen & ~(np.linalg.norm(X - pred, axis=-1) < gate_m)).any(1)
    other = np.setdiff1d(np.arange(C.shape[1]), base[base >= 0])
    near = np.zeros(X.shape[0], dtype=bool)
    if other.size:
        Co = C[:, other]
        rows = np.flatnonzero(np.isfinite(Co[..., 0]).any(1) & (~seen).any(1) & posed)
        for s in range(0, rows.size, 4096):
            r = rows[s : s + 4096]
            d = np.linalg.norm(Co[r][:, :, None] - pred[r][:, None], axis=-1)  # (n, M', K)
            with np.errstate(invalid="ignore"):
                near[r] = ((d < gate_m) & ~seen[r][:, None]).any((1, 2))
    return posed & (far | near)


def assign_markers(C: np.ndarray, pred: np.ndarray, gate_m: float) -> np.ndarray:
    """Per frame, the capture column (or −1) of each predicted marker: ``linear_sum_assignment`` with a gate.

    ``C`` (n, M, 3) are every capture column's points, ``pred`` (n, K, 3)
    where the solved rig puts each marker; an assignment costs the squared
    distance, and leaving a marker unassigned costs ``gate_m²``, so no point
    farther than the gate is ever taken (a ghost, a displaced sample).
    Frames without a prediction return −1 throughout.
    """
    from scipy.optimize import linear_sum_assignment

    n, K, _ = pred.shape
    out = np.full((n, K), -1, dtype=np.int64)
    g2 = gate_m * gate_m
    finite_c = np.isfinite(C[..., 0])
    finite_p = np.isfinite(pred[..., 0])
    for f in range(n):
        cols = np.flatnonzero(finite_c[f])
        ks = np.flatnonzero(finite_p[f])
        if cols.size == 0 or ks.size == 0:
            continue
        d2 = ((pred[f, ks][:, None] - C[f, cols][None]) ** 2).sum(-1)
        cost = np.hstack([d2, np.where(np.eye(ks.size, dtype=bool), g2, np.inf)])
        cost = np.where(np.isfinite(cost), cost, 1e6 * g2 + d2.max(initial=0.0))
        r, c = linear_sum_assignment(cost)
        take = (c < cols.size) & (cost[r, np.minimum(c, cost.shape[1] - 1)] < g2)
        out[f, ks[r[take]]] = cols[c[take]]
    return out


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
    from .calibrate import _matching

    ignored = _matching(first.labels, opts.ignore)
    stable_all = model.stable
    if opts.head:
        stable_all = _matching(model.layout.labels, opts.head)
        if stable_all.sum() < 3:
            raise ConfigError(f"{name}: --head {' '.join(opts.head)} matches {int(stable_all.sum())} layout markers, "
                              "at least 3 are needed")
    stable = stable_all & match.matched & ~np.isin(match.columns, np.flatnonzero(ignored))
    if stable.sum() < 3 and not opts.head:  # no head markers: the markers the rig's shapes move least stand in
        stable = model.quiet & match.matched & ~np.isin(match.columns, np.flatnonzero(ignored))
    stable_mask = stable if stable.sum() >= 3 else None
    overlap = opts.overlap(rate)
    acc = _Accumulator(n_total, len(model.shape_names), len(model.layout))
    state: dict[str, Any] = {"offsets": None}

    sim = model.similarity

    def to_rig(P: np.ndarray) -> np.ndarray:
        if ignored.any():
            P = np.where(ignored[None, :, None], np.nan, P)
        X = match.apply(P)
        if factor != 1.0:
            X *= factor
        if sim is not None:  # the calibration's capture → rig similarity: head poses and outputs in the rig's frame
            X = sim.apply(X.reshape(-1, 3)).reshape(X.shape)
        return X


    def layout_chunks() -> Iterator[np.ndarray]:
        # the layout's markers, then every capture column (for the per-frame assignment)
        for part in _prepend(first, chunks):
            P = np.where(ignored[None, :, None], np.nan, part.positions) * factor
            C = sim.apply(P.reshape(-1, 3)).reshape(P.shape) if sim is not None else P
            yield np.concatenate([to_rig(part.positions), C], axis=1)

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
        Xn = to_rig(_frames_of(source, a, b, opts.chunk_frames, name))
        _check_spacing(Xn, model, name, str(first.meta.get("units", "mm")) if opts.units is None else opts.units)
        state["offsets"] = neutral_offsets(Xn, model, stable_mask, opts, rate)
        state["neutral"] = {"frames": [a, b], "from": neutral_how}

    threads = threadpool_limits(limits=opts.blas_threads, user_api="blas") if opts.blas_threads else contextlib.nullcontext()
    with threads:
        n = _run(layout_chunks(), overlap, state, opts, model, name, first, stable_mask, match, rate, acc, n_total,
                 progress)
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
        for chunk in iter_markers(source, chunk_frames=opts.chunk_frames):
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


def _frames_of(source: MarkerTake | str | Path, a: int, b: int, chunk_frames: int, name: str) -> np.ndarray:
    """Frames ``a:b`` of a take or a C3D file (capture columns, metres)."""
    if isinstance(source, MarkerTake):
        return source.positions[a:b]
    from ..io.c3d import iter_markers

    parts = []
    for chunk in iter_markers(source, chunk_frames=chunk_frames):
        s = int(chunk.meta["frame_offset"])
        if s + chunk.n_frames > a and s < b:
            parts.append(chunk.positions[max(a - s, 0) : b - s])
        if s + chunk.n_frames >= b:
            break
    if not parts:
        raise ReadError(f"{name}: neutral frames {a}:{b} are outside the take")
    return np.concatenate(parts)


def _run(chunks: Iterator[np.ndarray], overlap: int, state: dict[str, Any], opts: SessionOptions, model: SessionModel,
         name: str, first: MarkerTake, stable_mask: np.ndarray | None, match: LabelMatch, rate: float,
         acc: "_Accumulator", n_total: int, progress: Progress | None) -> int:
    """Solve every window into ``acc``; returns the number of frames done."""
    done = 0
    K = len(model.layout)
    base = np.where(match.matched, match.columns, -1)
    for XC, lo, hi in _windows(chunks, overlap):
        X, C = XC[:, :K], XC[:, K:]
        if not state.get("checked"):
            _check_spacing(X, model, name, str(first.meta.get("units", "mm")) if opts.units is None else opts.units)
            state["checked"] = True
        if state["offsets"] is None:
            state["offsets"] = (neutral_offsets(X[: opts.neutral_frames], model, stable_mask, opts, rate)
                                if opts.neutral_frames else np.zeros_like(model.neutral))
        if not state.get("relocated"):  # markers glued off their layout point: solve with the deltas where they are
            model = model.relocated(state["offsets"])
            state["relocated"] = True
        out = _process(X, lo, hi, model, state["offsets"], stable_mask, match.matched, opts, rate)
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
                # wrong, the model is (the residual check below says so); keep the labels as they are
                state["disagree"] = state.get("disagree", 0) + 1
                new = A
            if (new != A).any():
                A = new
                X2 = np.where((A >= 0)[..., None], np.take_along_axis(C, np.maximum(A, 0)[..., None], axis=1), np.nan)
                out = _process(X2, lo, hi, model, state["offsets"], stable_mask, match.matched, opts, rate)
        s, e = done, done + (hi - lo)
        acc.grow(e)
        acc.assign[s:e] = A[lo:hi]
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
    return done


def _prepend(first: MarkerTake, rest: Iterator[MarkerTake]) -> Iterator[MarkerTake]:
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

    mean = Rotation.from_matrix(R).mean().as_matrix()
    rel = np.einsum("ji,njk->nik", mean, R)
    ang = np.radians(matrix_to_euler(rel, "YXZ"))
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
