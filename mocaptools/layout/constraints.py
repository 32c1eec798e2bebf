"""Physical constraints of real markers, shared by every layout method.

Markers are 2–4 mm hemispheres glued to skin: two closer than about 10 mm
merge in the cameras, none goes on the eyelid margin, inside the lips, in the
nostrils or on hair, layouts are usually left/right symmetric, and the solve
needs a few quasi-rigid head-stabilisation markers. This module turns those
rules into candidate vertices, exclusion zones (the rig's own regions, or
zones derived from the 68 landmarks for rigs such as ICT-FaceKit that have
none), stabilisation sites, and a :class:`Picker` that enforces spacing and
symmetry while a method chooses markers one by one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .. import params as _params
from ..errors import LayoutError
from .core import STABILISATION, Marker
from .geometry import (
    LANDMARKS,
    FaceFrame,
    SiteRule,
    ensure_landmarks,
    face_frame,
    inside_polygon,
    landmark_ids,
    mirror_frame,
    mirror_vertices,
    polyline_distance,
    snap,
    vertex_normals,
)

#: Default minimum distance between two markers, mm.
DEFAULT_SPACING_MM = 10.0
#: A vertex this close to the mirror plane is its own partner in a symmetric layout, mm.
MIDLINE_TOL_MM = 2.0
#: Zones an optimiser avoids by default: nobody glues a marker there.
DEFAULT_EXCLUDE = ("eyelid_margin", "inner_lips", "nostrils", "hairline")


class LayoutParameterError(LayoutError, _params.InvalidParameterError):
    """A layout hyperparameter is out of range: a :class:`LayoutError` and scikit-learn's ``InvalidParameterError``."""


check_number = partial(_params.check_number, error=LayoutParameterError)
check_choice = partial(_params.check_choice, error=LayoutParameterError)
validate = partial(_params.validate, error=LayoutParameterError)

#: ``_parameter_constraints`` every layout method shares (a name list is a list or tuple: a string is refused).
COMMON_CONSTRAINTS: dict[str, list] = {
    "n_markers": [_params.COUNT],
    "min_spacing_mm": [_params.NON_NEGATIVE, None],
    "move_threshold_mm": [_params.NON_NEGATIVE, None],
    "symmetric": ["boolean"],
    "exclude": [list, tuple],
    "stabilisation": [list, tuple],
    "region": [str, None],
}


# -- exclusion zones -------------------------------------------------------------

def _local(rig) -> tuple[FaceFrame, np.ndarray, np.ndarray]:
    frame = face_frame(rig)
    return frame, frame.local(rig.neutral), frame.local(rig.neutral[landmark_ids(rig)])


def _eyelid_margin(rig) -> np.ndarray:
    """Within 3.5 mm-ish (0.04 face units) of either eye contour, or inside the eye opening."""
    _, X, L = _local(rig)
    out = np.zeros(rig.n_vertices, dtype=bool)
    for eye in (L[36:42], L[42:48]):
        out |= polyline_distance(X, eye, closed=True) < 0.04
        near = (X[:, 2] > eye[:, 2].min() - 0.12) & (X[:, 2] < eye[:, 2].max() + 0.12)
        out |= near & inside_polygon(X[:, :2], eye[:, :2])
    return np.flatnonzero(out)


def _inner_lips(rig) -> np.ndarray:
    """Within 0.03 face units of the inner lip contour, or behind the lips inside the mouth."""
    _, X, L = _local(rig)
    inner, outer = L[60:68], L[48:60]
    out = polyline_distance(X, inner, closed=True) < 0.03
    in_mouth = inside_polygon(X[:, :2], outer[:, :2])
    nearest = np.argmin(((X[:, None, :2] - inner[None, :, :2]) ** 2).sum(-1), axis=1)
    behind = (X[:, 2] < inner[nearest, 2] - 0.02) & (X[:, 2] > outer[:, 2].min() - 0.3)
    return np.flatnonzero(out | (in_mouth & behind))


def _nostrils(rig) -> np.ndarray:
    """The underside of the nose between the wings, and the nostrils' inside."""
    frame, X, L = _local(rig)
    n = vertex_normals(rig) @ frame.axes.T
    width = np.abs(L[[31, 35], 0]).max() + 0.02
    box = (np.abs(X[:, 0] - L[33, 0]) < width) & (X[:, 1] > L[33, 1] - 0.03) & (X[:, 1] < L[30, 1])
    box &= (X[:, 2] > L[[31, 35], 2].min() - 0.06) & (X[:, 2] < L[30, 2] + 0.02)
    facing_away = (n[:, 1] < -0.2) | (n[:, 2] < -0.2)
    near_base = polyline_distance(X, L[31:36], closed=False) < 0.06
    return np.flatnonzero(box & facing_away & (near_base | (X[:, 2] < L[33, 2])))


def _hairline(rig) -> np.ndarray:
    """Scalp above the forehead (half a face unit above the brows), the head's sides and back, the ears."""
    _, X, L = _local(rig)
    top = X[:, 1] > L[17:27, 1].max() + 0.5
    ear_depth = L[[0, 16], 2].mean()
    behind_ear = (X[:, 2] < ear_depth - 0.05) & (X[:, 1] > L[[2, 14], 1].mean())
    temple_hair = (np.abs(X[:, 0]) > 0.55) & (X[:, 1] > L[[36, 45], 1].mean() + 0.25) & (X[:, 2] < L[[36, 45], 2].mean() - 0.4)
    return np.flatnonzero(top | behind_ear | temple_hair)


#: Zones derived from the 68 landmarks, for rigs without such regions.
LANDMARK_ZONES: dict[str, Callable[[Any], np.ndarray]] = {
    "eyelid_margin": _eyelid_margin,
    "inner_lips": _inner_lips,
    "nostrils": _nostrils,
    "hairline": _hairline,
}


def zone_vertices(rig, name: str) -> np.ndarray:
    """Vertex ids of an exclusion zone: the rig's region ``name``, else the landmark-derived zone."""
    if name in rig.regions:
        return np.asarray(rig.regions[name], dtype=np.int64)
    if name in LANDMARK_ZONES:
        ensure_landmarks(rig)
        if LANDMARKS not in rig.landmarks:
            raise LayoutError(
                f"rig {rig.name!r} has no region {name!r} and no 68 landmarks to derive it from"
            )
        return LANDMARK_ZONES[name](rig)
    raise LayoutError(
        f"unknown exclusion zone {name!r} for rig {rig.name!r} (rig regions: {sorted(rig.regions) or 'none'}; "
        f"landmark zones: {', '.join(LANDMARK_ZONES)})"
    )


def candidate_vertices(rigs: Sequence[Any], *, region: str | None = "face", exclude: Sequence[str] = (),
                       move_threshold_mm: float | None = 1.0) -> np.ndarray:
    """Vertices a marker may go on: in ``region``, moved by some shape, outside every excluded zone.

    With several rigs (same topology) a vertex counts as moving if any rig
    moves it by more than the threshold, and a zone of any rig excludes it.
    """
    rig = rigs[0]
    keep = np.zeros(rig.n_vertices, dtype=bool)
    if region is not None and region not in rig.regions:
        ensure_landmarks(rig)  # a landmark-free rig gets its regions with the carried-over landmarks
    if region is None:
        keep[:] = True
    elif region in rig.regions:
        keep[rig.regions[region]] = True
    else:
        raise LayoutError(f"rig {rig.name!r} has no region {region!r} (it has: {sorted(rig.regions) or 'none'})")
    if move_threshold_mm is not None:
        moving = np.zeros(rig.n_vertices, dtype=bool)
        limit = np.float32((move_threshold_mm * 1e-3) ** 2)
        for r in rigs:
            if r.n_shapes:
                moving |= np.einsum("lpc,lpc->lp", r.deltas, r.deltas).max(0) > limit
        keep &= moving
    for name in exclude:
        for r in rigs:
            keep[zone_vertices(r, name)] = False
    return np.flatnonzero(keep)


# -- stabilisation --------------------------------------------------------------

#: Quasi-rigid head-stabilisation sites (forehead below the hairline, temples, nose bridge).
STABILISATION_SITES: dict[str, tuple[SiteRule, str | None, str]] = {
    "forehead": (SiteRule({21: 0.5, 22: 0.5}, up=0.30), None,
                 "forehead centre, 0.3 face units above the inner brows, below the hairline"),
    "temple_R": (SiteRule({17: 0.6, 0: 0.4}, up=0.08), "temple_L",
                 "right temple, between the brow tail (17) and the jaw contour at the ear (0)"),
    "temple_L": (SiteRule({26: 0.6, 16: 0.4}, up=0.08), "temple_R",
                 "left temple, between the brow tail (26) and the jaw contour at the ear (16)"),
    "nose_bridge": (SiteRule({27: 0.6, 28: 0.4}), None, "nose bridge on the nasal bone, below landmark 27"),
}
#: How far (face units) a stabilisation site may move to the least-moving skin of the ``stabilisation`` region:
#: 0.15 of the outer eye-corner distance, about 13 mm on an adult, half a temple's width.
STABILISATION_REACH = 0.15
#: Skin motions closer than this (metres) are the same: the site keeps its own place.
RIGID_TIE_M = 5e-5
#: The three sites of Face Robot-style stabilisation.
STABILISATION3 = ("forehead", "temple_R", "temple_L")


def stabilisation_markers(rig, sites: Sequence[str], *, prefix: str = "STAB_") -> list[Marker]:
    """Head-stabilisation markers at named sites.

    Placed from the 68 landmarks; a rig region ``"stabilisation"`` (quasi-rigid
    skin) restricts the snapping to it, each site on the region's least-moving
    skin near it (:func:`_least_moving`). A rig without landmarks gets both
    carried over (:mod:`mocaptools.landmarks`: the region is then the face
    skin no shape moves), unless it has its own region: the sites are then
    spread over it by farthest-point sampling.
    """
    sites = list(sites)
    unknown = [s for s in sites if s not in STABILISATION_SITES]
    if unknown:
        raise LayoutError(f"unknown stabilisation sites {unknown} (known: {', '.join(STABILISATION_SITES)})")
    if not sites:
        return []
    from .core import vertex_triangles
    from .geometry import region_triangles

    if "stabilisation" not in rig.regions:
        ensure_landmarks(rig)
    if LANDMARKS not in rig.landmarks:
        if "stabilisation" not in rig.regions:
            raise LayoutError(
                f"rig {rig.name!r}: stabilisation markers need the 68 landmarks or a 'stabilisation' region"
            )
        ids = _farthest_points(rig.neutral, rig.regions["stabilisation"], len(sites))
        tri_of, corner_of = vertex_triangles(rig)
        out = []
        for site, v in zip(sites, ids):
            bary = [0.0, 0.0, 0.0]
            bary[corner_of[v]] = 1.0
            out.append(Marker(prefix + site, int(tri_of[v]), tuple(bary), int(v), None, STABILISATION,
                              "stabilisation: spread over the rig's 'stabilisation' region"))
        return _pair_up(out, prefix)
    frame = face_frame(rig)
    L = rig.neutral[landmark_ids(rig)]
    points = np.array([STABILISATION_SITES[s][0].point(L, frame) for s in sites])
    if "stabilisation" in rig.regions:
        points = _least_moving(rig, points, rig.regions["stabilisation"], STABILISATION_REACH * frame.scale)
    tri, bary, _ = snap(rig, points, region_triangles(rig, "stabilisation"))
    out = []
    for site, t, b in zip(sites, tri, bary):
        _, mirror, note = STABILISATION_SITES[site]
        vertex = int(rig.triangles[t][int(np.argmax(b))])
        partner = prefix + mirror if mirror in sites else None
        out.append(Marker(prefix + site, int(t), tuple(b), vertex, partner, STABILISATION, note))
    return out


def _least_moving(rig, points: np.ndarray, region: np.ndarray, reach: float) -> np.ndarray:
    """Each site moved to the vertex of ``region`` within ``reach`` of it that the rig's shapes move least.

    Whatever the expressions move a stabilisation marker by goes straight
    into the head pose solved from it, so on a rig whose quasi-rigid skin
    still moves (ICT's forehead and temples: 0.6-1.8 mm) the least-moving
    skin near the site serves it best; within :data:`STABILISATION_REACH`
    the site keeps its meaning (forehead, temple). Where the nearest vertex
    already moves least (rigid skin), the point stays.
    """
    from scipy.spatial import cKDTree

    region = np.asarray(region, dtype=np.int64)
    if region.size == 0 or not rig.n_shapes:
        return points
    moves = rig.motion_range()[region]
    tree = cKDTree(rig.neutral[region])
    out = np.array(points, dtype=np.float64)
    for k, (near, within) in enumerate(zip(tree.query(points)[1], tree.query_ball_point(points, reach))):
        within = np.asarray(within if within else [near], dtype=np.int64)
        best = within[np.argmin(moves[within])]
        if moves[best] < moves[near] - RIGID_TIE_M:
            out[k] = rig.neutral[region[best]]
    return out


def _pair_up(markers: list[Marker], prefix: str) -> list[Marker]:
    names = {m.name for m in markers}
    for m in markers:
        mirror = STABILISATION_SITES[m.name[len(prefix):]][1]
        if mirror and prefix + mirror in names:
            m.mirror = prefix + mirror
    return markers


def _farthest_points(points: np.ndarray, ids: np.ndarray, k: int) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size < k:
        raise LayoutError(f"the 'stabilisation' region has {ids.size} vertices, {k} stabilisation markers wanted")
    P = points[ids]
    chosen = [int(np.argmin(((P - P.mean(0)) ** 2).sum(1)))]
    d = ((P - P[chosen[0]]) ** 2).sum(1)
    while len(chosen) < k:
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, ((P - P[chosen[-1]]) ** 2).sum(1))
    return ids[chosen]


# -- choosing markers under the constraints -----------------------------------------

@dataclass
class Picker:
    """Markers chosen one by one among candidates, keeping them apart (and symmetric).

    Parameters
    ----------
    rig : Rig
        Geometry used for distances and mirror partners (the first rig).
    candidates : int array of shape (n,)
        Vertex ids a marker may take.
    min_spacing_mm : float or None
    symmetric : bool
        Every pick off the midline brings its mirror partner; vertices within
        :data:`MIDLINE_TOL_MM` of the mirror plane are their own partner, and
        vertices whose pair would be closer than the spacing are dropped.
    fixed : array of shape (m, 3)
        Positions already taken (stabilisation markers): candidates near them
        are blocked.
    context : str
        Where the candidates come from, for error messages.
    """

    rig: Any
    candidates: np.ndarray
    min_spacing_mm: float | None = DEFAULT_SPACING_MM
    symmetric: bool = False
    fixed: np.ndarray | None = None
    context: str = ""

    def __post_init__(self) -> None:
        self.candidates = np.asarray(self.candidates, dtype=np.int64)
        n = self.candidates.size
        self.positions = self.rig.neutral[self.candidates]
        self.spacing = float(self.min_spacing_mm or 0.0) * 1e-3
        self.available = np.ones(n, dtype=bool)
        self.chosen: list[int] = []
        self._tree = cKDTree(self.positions) if n else None
        self.partner = np.arange(n)
        self.midline = np.ones(n, dtype=bool)
        if self.symmetric and n:
            frame = mirror_frame(self.rig)
            index = -np.ones(self.rig.n_vertices, dtype=np.int64)
            index[self.candidates] = np.arange(n)
            partner = index[mirror_vertices(self.rig, frame)[self.candidates]]
            self.midline = np.abs(frame.side(self.positions)) <= MIDLINE_TOL_MM * 1e-3
            partner[self.midline] = np.flatnonzero(self.midline)
            ok = partner >= 0
            gap = np.linalg.norm(self.positions - self.positions[np.maximum(partner, 0)], axis=1)
            ok &= self.midline | ((gap >= self.spacing) & (gap > 0))
            self.partner = np.where(ok, partner, np.arange(n))
            self.available &= ok
        if self.fixed is not None and len(self.fixed):
            self.block(np.asarray(self.fixed, dtype=np.float64).reshape(-1, 3))

    @property
    def n_candidates(self) -> int:
        return int(self.candidates.size)

    def block(self, points: np.ndarray) -> None:
        """Make candidates closer than the spacing to ``points`` unavailable."""
        if self._tree is None or self.spacing <= 0:
            return
        for hits in self._tree.query_ball_point(points, self.spacing * (1 - 1e-9)):
            self.available[hits] = False

    def feasible(self, remaining: int) -> np.ndarray:
        """Candidates that can be taken now with ``remaining`` slots left (pairs need two)."""
        ok = self.available.copy()
        if self.symmetric:
            ok &= self.available[self.partner]
            if remaining < 2:
                ok &= self.midline
        return ok

    def take(self, i: int) -> list[int]:
        """Take candidate ``i`` (and its partner): returns the candidate indices added."""
        units = [int(i)]
        if self.symmetric and self.partner[i] != i:
            units.append(int(self.partner[i]))
        for u in units:
            if not self.available[u]:
                raise LayoutError(f"candidate vertex {self.candidates[u]} is not available")
        self.chosen.extend(units)
        self.available[units] = False
        self.block(self.positions[units])
        return units

    def fail(self, wanted: int, placed: int) -> LayoutError:
        """The error for running out of room, saying which constraint bites."""
        rules = []
        if self.spacing > 0:
            rules.append(f"at least {self.spacing * 1e3:g} mm apart")
        if self.symmetric:
            rules.append("in mirror pairs" + (" (the last odd one on the midline)" if wanted % 2 else ""))
        how = " and ".join(rules) or "as distinct vertices"
        return LayoutError(
            f"constraints cannot be met: only {placed} of {wanted} markers fit {how} among the "
            f"{self.n_candidates} candidate vertices{self.context}; lower the number of markers or relax the constraints"
        )


def describe_candidates(region: str | None, exclude: Sequence[str], move_threshold_mm: float | None) -> str:
    """`` of region 'face' moving > 1 mm, excluding ...`` for error messages."""
    parts = [f" of region {region!r}" if region else " of the whole mesh"]
    if move_threshold_mm is not None:
        parts.append(f" moving more than {move_threshold_mm:g} mm")
    if exclude:
        parts.append(f" outside {', '.join(exclude)}")
    return "".join(parts)


def marker_names(picks: Sequence[Sequence[int]], positions: np.ndarray, frame: FaceFrame | None, *,
                 prefix: str, symmetric: bool) -> list[tuple[str, str | None]]:
    """(name, mirror name) of each picked candidate, pick by pick.

    ``picks`` lists each pick's candidate indices (a vertex, or a vertex and its
    partner). Symmetric pairs become ``M07_R``/``M07_L`` (side from the mirror
    plane), midline picks ``M08``; otherwise ``M01``, ``M02``...
    """
    out: list[tuple[str, str | None]] = []
    for k, units in enumerate(picks, start=1):
        base = f"{prefix}{k:02d}"
        if symmetric and len(units) == 2:
            sides = frame.side(positions[list(units)]) if frame is not None else np.array([-1.0, 1.0])
            tags = ("_R", "_L") if sides[0] < sides[1] else ("_L", "_R")
            out.append((base + tags[0], base + tags[1]))
            out.append((base + tags[1], base + tags[0]))
        else:
            out.extend((base if len(units) == 1 else f"{base}{chr(97 + j)}", None) for j in range(len(units)))
    return out


__all__ = [
    "DEFAULT_EXCLUDE", "DEFAULT_SPACING_MM", "LANDMARK_ZONES", "MIDLINE_TOL_MM", "STABILISATION3",
    "STABILISATION_SITES", "COMMON_CONSTRAINTS", "LayoutParameterError", "Picker", "candidate_vertices",
    "check_choice", "check_number", "validate", "describe_candidates", "marker_names", "stabilisation_markers", "zone_vertices",
]
