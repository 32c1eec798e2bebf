"""What the session needs of a trained model: the layout's point rig, the predictor, the rig file.

:class:`SessionModel` adapts any predictor of weights from markers (a
trained :class:`~mocaptools.solve.model.Model`, or a bare function) to the
conversion in :mod:`~mocaptools.session`; :func:`load_session_model`
reads a model file and the rig it was trained on.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SolveError
from ..capture.stabilise import PoseBasis

#: Share of the skin markers (and the least number) that stand in for missing stabilisation markers.
QUIET_FRACTION, QUIET_MIN = 1 / 3, 4
#: Marker motion (m, RMS over the shapes) at which a marker counts half in the pose refit.
RIGID_SCALE_M = 1e-3
Predict = Callable[[np.ndarray], np.ndarray]
#: ``fast(P, W0, polish, tol=None)`` → ``(W, info)``: weights of markers ``P`` started from the guess ``W0``, the
#: smoothed solve exact or not, to the ADMM tolerance ``tol`` (None: the solver's own).
FastPredict = Callable[..., tuple[np.ndarray, Any]]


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
        For solvers that take them (the rig-aware ones): ``fast(P, W0, polish,
        tol=None)``, the prediction started from a guess, with ``polish=False``
        the smoothed solve left at its ADMM answer (to ``tol``, for solvers
        whose ``solve`` takes one): the pose refits' cheap solves.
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

        metric = is_rig_aware(model.solver)

        def predict(P: np.ndarray) -> np.ndarray:
            # the model's own input preparation, without Model.inputs' per-call checks of the marker frame: the
            # session checked the spacing once, and stabilised markers are in the rig's frame by construction
            return model.predict_inputs(model.transform(P))

        name = f"{model.solver_name} ({model.layout.name or 'layout'}, {model.rig_name or 'rig'})"
        session_model = cls.from_rig(rig, model.layout, predict, name=name, rig_path=rig_path, solver=model.solver_name,
                                     rig_aware=metric, smooths=getattr(model.solver, "smooth", 0) != 0)
        session_model.fast = _fast_predict(model)
        if metric and hasattr(model.solver, "A_"):
            session_model.relocate = functools.partial(_relocated, session_model, model, rig)
        return session_model

    def relocated(self, offsets: np.ndarray) -> "SessionModel":
        """This model solving with each skin marker where the neutral stretch found it (rig-aware solvers only)."""
        return self if self.relocate is None else self.relocate(offsets)


def _fast_predict(model: Any) -> "FastPredict | None":
    """``fast(P, W0, polish, tol=None)`` of a model whose solver's ``solve`` takes them (rig-aware solvers), else None."""
    import inspect

    solver = model.solver
    solve = getattr(solver, "solve", None)
    params = set(inspect.signature(solve).parameters) if solve is not None else set()
    if not {"W0", "polish"} <= params:
        return None
    takes_tol = "tol" in params

    def fast(P: np.ndarray, W0: np.ndarray | None = None, polish: bool = False,
             tol: float | None = None) -> tuple[np.ndarray, Any]:
        X = model.transform(P)  # the model's own input preparation
        # ``tol``: the smoothed solve's tolerance, for solvers that take one (else their own)
        info = solver.solve(X, W0=W0, polish=polish, **({"tol": tol} if takes_tol and tol is not None else {}))
        return np.clip(np.asarray(info.weights, dtype=np.float64).reshape(X.shape[0], -1), 0.0, 1.0), info

    # a final exact solve changes the answer only when the solver smooths over time or estimates per take (noise, prior)
    fast.final = getattr(solver, "smooth", 0) != 0 or getattr(solver, "noise", 0) is None  # type: ignore[attr-defined]
    return fast
#: Offsets (m) below which a marker is left where the layout put it.
RELOCATE_MIN_M = 1e-5


def _relocated(base: SessionModel, model: Any, rig, offsets: np.ndarray) -> SessionModel:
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

    move = base.skin & (np.linalg.norm(offsets, axis=1) > RELOCATE_MIN_M)
    if not move.any():
        return base
    markers = list(base.layout.markers)
    tri, bary, _ = snap(rig, base.input_neutral[move] + offsets[move])
    for k, t, b in zip(np.flatnonzero(move), tri, bary):
        markers[k] = dataclasses.replace(markers[k], triangle=int(t), bary=tuple(b))
    moved = dataclasses.replace(base.layout, markers=markers)
    _, Di = moved.point_rig(rig)
    solver = copy.copy(model.solver)
    solver.A_ = Di.reshape(Di.shape[0], -1).T.copy()
    moved_model = dataclasses.replace(model, solver=solver)

    def predict(P: np.ndarray) -> np.ndarray:
        return moved_model.predict_inputs(moved_model.transform(P))

    deltas = base.deltas.copy()
    deltas[:, move] = Di[:, move]
    return dataclasses.replace(base, predict=predict, deltas=deltas, input_deltas=Di, relocate=None,
                               fast=_fast_predict(moved_model), meta=base.meta | {"relocated": int(move.sum())})
#: Largest distance (m) between the model's neutral markers and the layout on the given rig.
RIG_MATCH_M = 1e-6


def model_rig_path(model) -> str | None:
    """The rig file a model records (:attr:`~mocaptools.solve.model.Model.rig_path`), if any."""
    value = getattr(model, "rig_path", None)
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
    why = "glTF output and the marker fit need it" if need_rig else "the marker fit and gap prediction need it"
    path, mesh = model.rig_source(model_path, rig_path, mesh, why=why)
    rig = read_rig(path, **({"mesh": mesh} if mesh else {}))
    return SessionModel.from_model(model, rig, rig_path=path), rig
