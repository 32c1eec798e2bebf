"""Farthest-point sampling over the candidate vertices of a face rig.

The first marker goes on the candidate that moves most; each next one on
the candidate farthest from all markers so far. Distances run along the
skin (shortest paths over the mesh edges between candidates, ``metric=
"geodesic"``) or straight (``"euclidean"``). With ``motion_power`` > 0 a
candidate's distance is multiplied by its relative motion to that power, so
markers gather where the face moves and thin out on still skin.

The picks run through the suite's one selection loop
(:func:`mocaptools.layout.base.select`, with an unconstrained
:class:`~mocaptools.layout.constraints.Picker`): the plugin only says how to
score the candidates. Only public mocaptools API is used:
:func:`mocaptools.layout.constraints.candidate_vertices` and :func:`~mocaptools.layout.constraints.validate` (scikit-learn's ``_parameter_constraints``, with
the constraints of :mod:`mocaptools.params`), :func:`mocaptools.layout.vertex_markers` and
:class:`mocaptools.errors.LayoutError`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mocaptools.errors import LayoutError
from mocaptools.layout import vertex_markers
from mocaptools.layout.base import select
from mocaptools.layout.constraints import DEFAULT_EXCLUDE, Picker, candidate_vertices, validate
from mocaptools.params import COUNT, NON_NEGATIVE, StrOptions
from mocaptools.sklearn_api import BaseEstimator

METRICS = ("geodesic", "euclidean")


class FPSLayout(BaseEstimator):
    """Farthest-point-sampling marker layout.

    Parameters
    ----------
    n_markers : int, default=30
    metric : {"geodesic", "euclidean"}, default="geodesic"
        Distance along the skin (mesh edges between candidates) or straight.
    motion_power : float, default=0.5
        Distances are scaled by ``(motion / max motion) ** motion_power``,
        motion being each candidate's largest delta (0: pure geometry).
    min_spacing_mm : float or None, default=10.0
        Refuse (LayoutError) a layout whose closest markers are nearer.
    exclude : sequence of str, default=DEFAULT_EXCLUDE
    region : str or None, default="face"
    move_threshold_mm : float or None, default=1.0

    Attributes
    ----------
    layout_ : Layout
    candidates_ : int array of shape (n_candidates,)
    marker_vertices_ : int array of shape (n_markers,)
    spacing_mm_ : float array of shape (n_markers - 1,)
        Distance (mm, in the chosen metric, unscaled) of each new marker to the previous ones.
    """

    _parameter_constraints: dict = {
        "n_markers": [COUNT], "metric": [StrOptions(set(METRICS))], "motion_power": [NON_NEGATIVE],
        "min_spacing_mm": [NON_NEGATIVE, None], "exclude": [list, tuple], "region": [str, None],
        "move_threshold_mm": [NON_NEGATIVE, None],
    }

    def __init__(self, n_markers: int = 30, *, metric: str = "geodesic", motion_power: float = 0.5,
                 min_spacing_mm: float | None = 10.0, exclude: Sequence[str] = DEFAULT_EXCLUDE,
                 region: str | None = "face", move_threshold_mm: float | None = 1.0) -> None:
        self.n_markers = n_markers
        self.metric = metric
        self.motion_power = motion_power
        self.min_spacing_mm = min_spacing_mm
        self.exclude = exclude
        self.region = region
        self.move_threshold_mm = move_threshold_mm

    def _validate(self) -> None:
        validate(self)

    def fit(self, rigs: Any, roms: Any = None, *, progress: Callable[[str, int, int], None] | None = None) -> "FPSLayout":
        """Sample the markers on one rig (several rigs of one topology: geometry of the first, motion of all).

        ``roms`` are accepted for the common layout contract and not needed.
        """
        self._validate()
        rigs = list(rigs) if isinstance(rigs, (list, tuple)) else [rigs]
        if not rigs:
            raise LayoutError("FPSLayout: no rig given")
        rig = rigs[0]
        cand = candidate_vertices(rigs, region=self.region, exclude=list(self.exclude),
                                  move_threshold_mm=self.move_threshold_mm)
        if cand.size < self.n_markers:
            raise LayoutError(f"FPSLayout: {self.n_markers} markers requested but rig {rig.name!r} has only "
                              f"{cand.size} candidate vertices")
        motion = np.zeros(cand.size)
        for r in rigs:
            motion = np.maximum(motion, np.linalg.norm(r.deltas[:, cand].astype(np.float64), axis=2).max(0))
        scale = (motion / motion.max()) ** float(self.motion_power) if motion.max() > 0 else np.ones(cand.size)
        crit = _Farthest(self._distances(rig, cand), motion, scale)
        picks, _ = select(Picker(rig, cand, None), self.n_markers, crit, method="fps", progress=progress)
        chosen = [units[0] for units in picks]
        spacing = crit.spacing_mm
        P = rig.neutral[cand[chosen]]
        closest = np.inf
        if len(chosen) > 1:
            diff = P[:, None] - P[None]
            dist = np.sqrt((diff**2).sum(-1)) + np.diag(np.full(len(chosen), np.inf))
            closest = float(dist.min()) * 1e3
        if self.min_spacing_mm is not None and closest < self.min_spacing_mm:
            raise LayoutError(f"FPSLayout: {self.n_markers} markers do not fit {self.min_spacing_mm:g} mm apart on rig "
                              f"{rig.name!r} (closest pair {closest:.1f} mm): lower n_markers or min_spacing_mm")
        self.candidates_ = cand
        self.marker_vertices_ = cand[chosen]
        self.spacing_mm_ = np.array(spacing)
        params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.get_params().items()}
        self.layout_ = vertex_markers(rig, self.marker_vertices_, prefix="F", name=f"fps{self.n_markers}",
                                      method="fps", n_markers=self.n_markers, params=params,
                                      rigs=[r.name for r in rigs], plugin="mocaptools-fps")
        return self

    def _distances(self, rig, cand: np.ndarray) -> Callable[[int], np.ndarray]:
        """``distance(i)``: metres from candidate ``i`` to every candidate."""
        P = rig.neutral[cand]
        if self.metric == "euclidean":
            return lambda i: np.sqrt(((P - P[i]) ** 2).sum(1))
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        index = -np.ones(rig.n_vertices, dtype=np.int64)
        index[cand] = np.arange(cand.size)
        T = rig.triangles
        e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
        e = index[e]
        e = np.unique(np.sort(e[(e >= 0).all(1)], axis=1), axis=0)  # each edge once (csr would sum duplicates)
        w = np.sqrt(((P[e[:, 0]] - P[e[:, 1]]) ** 2).sum(1))
        graph = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(cand.size, cand.size)).tocsr()
        euclid = lambda i: np.sqrt(((P - P[i]) ** 2).sum(1))  # noqa: E731 - islands of the graph

        def distance(i: int) -> np.ndarray:
            g = dijkstra(graph, directed=False, indices=i)
            return np.where(np.isfinite(g), g, euclid(i))

        return distance


class _Farthest:
    """Farthest-point criterion for :func:`~mocaptools.layout.base.select`: the first pick moves most, then the farthest."""

    def __init__(self, distance: Callable[[int], np.ndarray], motion: np.ndarray, scale: np.ndarray) -> None:
        self.distance, self.motion, self.scale = distance, motion, scale
        self.d: np.ndarray | None = None
        self.spacing_mm: list[float] = []

    def score(self, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
        if self.d is None:
            return self.motion[idx]
        return np.where(np.isfinite(self.d[idx]), self.d[idx], 0.0) * self.scale[idx]

    def update(self, units: list[int]) -> None:
        i = units[0]
        if self.d is None:
            self.d = self.distance(i)
        else:
            self.spacing_mm.append(float(self.d[i]) * 1e3)
            self.d = np.minimum(self.d, self.distance(i))

