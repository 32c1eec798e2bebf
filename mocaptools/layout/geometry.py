"""Face geometry from the 68 landmarks: a face frame, the mirror plane, landmark rules, snapping.

Every rig-independent placement (empirical layouts, stabilisation sites,
exclusion zones) is written in the *face frame*: origin at the nose bridge
(landmark 27), axes towards the subject's left, up and forward, and lengths in
units of the distance between the outer eye corners (landmarks 36–45, about
90 mm on an adult). A point is a weighted mix of landmarks plus an offset in
that frame, then snapped to the closest point of the skin, so one definition
transfers to every rig and actor.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import LayoutError

LANDMARKS = "multipie68"

#: How far a marker strays when glued again, per rig region (1 = the default gluing error;
#: a marker in several regions takes the smallest): eye and mouth corners are easy to find again.
DEFAULT_REGION_SCALE = {"eyes": 0.5, "eyelid_margin": 0.5, "inner_lips": 0.6, "mouth": 0.6, "nose": 0.8,
                        "brows": 1.0, "cheeks": 1.5, "jaw": 1.5}

#: Multi-PIE 68: index of each landmark's mirror partner (the subject's right ↔ left).
MIRROR68 = np.array(
    list(range(16, -1, -1))
    + list(range(26, 16, -1))
    + [27, 28, 29, 30, 35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
    + [64, 63, 62, 61, 60, 67, 66, 65],
    dtype=np.int64,
)

_JAW = ["jaw contour at the ear", "cheek contour upper", "cheek contour lower", "jaw contour upper",
        "jaw angle", "jaw line", "jaw line front", "chin side"]
_BROW = ["brow outer end", "brow outer", "brow top", "brow inner", "brow inner end"]
_EYE = ["eye outer corner", "upper lid outer", "upper lid inner", "eye inner corner", "lower lid inner", "lower lid outer"]


def _landmark_names() -> list[str]:
    n = [f"right {_JAW[i]}" for i in range(8)] + ["chin bottom"] + [f"left {_JAW[7 - i]}" for i in range(8)]
    n += [f"right {b}" for b in _BROW] + [f"left {b}" for b in reversed(_BROW)]
    n += ["nose bridge", "nose ridge", "above nose tip", "nose tip"]
    n += ["right nostril", "right nose base", "subnasale", "left nose base", "left nostril"]
    n += [f"right {e}" for e in _EYE]
    left_eye = ["eye inner corner", "upper lid inner", "upper lid outer", "eye outer corner", "lower lid outer", "lower lid inner"]
    n += [f"left {e}" for e in left_eye]
    n += ["right mouth corner", "right upper lip outer", "right upper lip peak", "upper lip top middle",
          "left upper lip peak", "left upper lip outer", "left mouth corner", "left lower lip outer",
          "left lower lip", "lower lip bottom middle", "right lower lip", "right lower lip outer"]
    n += ["right inner lip corner", "right inner upper lip", "inner upper lip middle", "left inner upper lip",
          "left inner lip corner", "left inner lower lip", "inner lower lip middle", "right inner lower lip"]
    return n


#: A technician's name of each of the 68 landmarks ("right" = the subject's right).
LANDMARK_NAMES68 = _landmark_names()


def landmark_label(i: int) -> str:
    """``"right eye outer corner (36)"``."""
    return f"{LANDMARK_NAMES68[i]} ({i})"


def ensure_landmarks(rig) -> None:
    """Give a rig without the 68 landmarks carried-over ones (and the regions it lacks), in place.

    See :mod:`mocaptools.landmarks`: the sample rig registered onto the rig's
    neutral. A rig with its own landmarks is left as it is.
    """
    ids = rig.landmarks.get(LANDMARKS)
    if ids is not None and len(ids) == 68:
        return
    failed = rig.meta.get(TRANSFER_FAILED)
    if failed is not None and failed[0] == _geometry_key(rig):
        raise LayoutError(failed[1])
    from ..errors import MocapError
    from ..landmarks import with_landmarks

    try:
        with_landmarks(rig)
    except MocapError as exc:
        message = f"rig {rig.name!r} has no 68 landmarks and they cannot be carried over: {exc}"
        rig.meta[TRANSFER_FAILED] = (_geometry_key(rig), message)
        raise LayoutError(message) from None


#: ``rig.meta`` key remembering a failed transfer: the registration is deterministic, so trying again on the same
#: mesh (every fit of a symmetric layout asks for the mirror plane) fails the same way, seconds later.
TRANSFER_FAILED = "landmarks_transfer_failed"


def _geometry_key(rig) -> tuple:
    """What the transfer reads of a rig (a failure is remembered for this geometry only)."""
    return rig.neutral.shape, rig.triangles.shape, hash(rig.neutral.tobytes()), hash(rig.triangles.tobytes())


def landmark_ids(rig) -> np.ndarray:
    """The rig's 68 landmark vertex ids (carried over from the sample rig when it has none)."""
    ensure_landmarks(rig)
    ids = rig.landmarks.get(LANDMARKS)
    if ids is None or len(ids) != 68:
        have = sorted(rig.landmarks) or "none"
        raise LayoutError(
            f"rig {rig.name!r} has no 68 landmarks ('{LANDMARKS}'; it has: {have}): "
            "empirical layouts and landmark zones are placed from them (add a landmark sidecar file)"
        )
    return np.asarray(ids, dtype=np.int64)


@dataclass(frozen=True)
class FaceFrame:
    """Origin, axes (rows: left, up, forward) and scale (metres) of a face."""

    origin: np.ndarray
    axes: np.ndarray
    scale: float
    plane_point: np.ndarray

    @property
    def left(self) -> np.ndarray:
        return self.axes[0]

    @property
    def up(self) -> np.ndarray:
        return self.axes[1]

    @property
    def forward(self) -> np.ndarray:
        return self.axes[2]

    def local(self, points: np.ndarray) -> np.ndarray:
        """Points (…, 3) in metres → (left, up, forward) in face units."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.axes.T / self.scale

    def world(self, local: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`local`."""
        return np.asarray(local, dtype=np.float64) * self.scale @ self.axes + self.origin

    def side(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (metres) to the mirror plane, positive on the subject's left."""
        return (np.asarray(points, dtype=np.float64) - self.plane_point) @ self.left

    def reflect(self, points: np.ndarray) -> np.ndarray:
        """Mirror images of points (…, 3) through the face's symmetry plane."""
        p = np.asarray(points, dtype=np.float64)
        return p - 2.0 * self.side(p)[..., None] * self.left


def face_frame(rig) -> FaceFrame:
    """The face frame of a rig with the 68 landmarks.

    The mirror plane is the least-squares one of the 68 landmarks and their
    partners (normal: mean direction from right to left landmark, through the
    mean of the pair midpoints), so a slightly asymmetric actor still gets a
    sensible plane.
    """
    L = rig.neutral[landmark_ids(rig)]
    right = np.flatnonzero(MIRROR68 > np.arange(68))
    vec = L[MIRROR68[right]] - L[right]
    normal = vec.sum(0)
    normal /= np.linalg.norm(normal)
    point = 0.5 * (L + L[MIRROR68]).mean(0)
    up = L[27] - L[8]
    up -= (up @ normal) * normal
    up /= np.linalg.norm(up)
    forward = np.cross(normal, up)
    scale = float(np.linalg.norm(L[45] - L[36]))
    if not np.isfinite(scale) or scale <= 0:
        raise LayoutError(f"rig {rig.name!r}: outer eye-corner landmarks 36 and 45 coincide")
    return FaceFrame(L[27].copy(), np.stack([normal, up, forward]), scale, point)


def mirror_frame(rig) -> FaceFrame:
    """:func:`face_frame` (landmarks carried over when the rig has none), else the plane x = centre of its bounds."""
    if rig.n_triangles:
        with contextlib.suppress(LayoutError):  # a mesh the sample rig cannot be registered on: the bounds
            ensure_landmarks(rig)
    if LANDMARKS in rig.landmarks and len(rig.landmarks[LANDMARKS]) == 68:
        return face_frame(rig)
    lo, hi = rig.bounds()
    centre = 0.5 * (lo + hi)
    return FaceFrame(centre, np.eye(3), float(np.linalg.norm(hi - lo)) or 1.0, centre)


def mirror_vertices(rig, frame: FaceFrame | None = None) -> np.ndarray:
    """For every vertex, the vertex nearest its mirror image (P,)."""
    from scipy.spatial import cKDTree

    frame = frame or mirror_frame(rig)
    _, idx = cKDTree(rig.neutral).query(frame.reflect(rig.neutral))
    return idx.astype(np.int64)


@dataclass(frozen=True)
class SiteRule:
    """A point defined from landmarks: ``Σ w_i L_i`` plus an offset in the face frame.

    Offsets are in face units (outer eye-corner distance); ``left`` points to
    the subject's left.
    """

    at: Mapping[int, float]
    left: float = 0.0
    up: float = 0.0
    forward: float = 0.0
    weights: tuple[tuple[int, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        items = tuple((int(k), float(v)) for k, v in dict(self.at).items())
        if not items:
            raise LayoutError("a landmark rule needs at least one landmark")
        bad = [k for k, _ in items if not 0 <= k < 68]
        if bad:
            raise LayoutError(f"landmark ids {bad} are outside 0..67")
        total = sum(v for _, v in items)
        if abs(total) < 1e-9:
            raise LayoutError(f"landmark weights {dict(items)} sum to zero")
        object.__setattr__(self, "weights", tuple((k, v / total) for k, v in items))

    def mirrored(self) -> "SiteRule":
        """The same rule on the other side of the face."""
        return SiteRule({int(MIRROR68[k]): v for k, v in self.weights}, -self.left, self.up, self.forward)

    def point(self, landmarks: np.ndarray, frame: FaceFrame) -> np.ndarray:
        """The unsnapped point (3,) in metres, from landmark positions (68, 3)."""
        p = sum(w * landmarks[k] for k, w in self.weights)
        offset = np.array([self.left, self.up, self.forward]) * frame.scale
        return p + offset @ frame.axes


#: Meshes (with their rtree of triangles) already built for a rig, keyed by the triangle subset.
_MESHES: "weakref.WeakKeyDictionary[Any, dict[bytes, Any]]" = weakref.WeakKeyDictionary()


def _mesh(rig, tri_ids: np.ndarray):
    import trimesh

    per_rig = _MESHES.setdefault(rig, {})
    key = tri_ids.tobytes() if tri_ids.size != rig.n_triangles else b"all"
    if key not in per_rig:
        per_rig[key] = trimesh.Trimesh(rig.neutral, rig.triangles[tri_ids], process=False)
    return per_rig[key]


def snap(rig, points: np.ndarray, triangles: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest skin points: (triangle ids, barycentrics (K, 3), snapped positions (K, 3)).

    ``triangles`` restricts the search to some triangles of the rig (e.g. the
    face region's); by default the whole mesh. The search structure is kept
    per rig, so placing several layouts on one rig builds it once.
    """
    import trimesh

    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri_ids = np.arange(rig.n_triangles) if triangles is None else np.asarray(triangles, dtype=np.int64)
    if tri_ids.size == 0:
        raise LayoutError(f"rig {rig.name!r}: no triangles to place markers on")
    closest, _, local = trimesh.proximity.closest_point(_mesh(rig, tri_ids), points)
    local = np.asarray(local, dtype=np.int64)
    corners = rig.neutral[rig.triangles[tri_ids[local]]]
    bary = trimesh.triangles.points_to_barycentric(corners, closest)
    bary = np.round(np.clip(bary, 0.0, None), 9)  # readable in the JSON; 1e-9 of a triangle is far below a µm
    bary /= bary.sum(1, keepdims=True)
    return tri_ids[local], bary, np.einsum("kc,kcx->kx", bary, corners)


def region_triangles(rig, region: str | None) -> np.ndarray | None:
    """Ids of the triangles with all corners in ``region`` (None: the whole mesh)."""
    if region is None or region not in rig.regions:
        return None
    inside = np.zeros(rig.n_vertices, dtype=bool)
    inside[rig.regions[region]] = True
    return np.flatnonzero(inside[rig.triangles].all(1))


def vertex_normals(rig) -> np.ndarray:
    """Area-weighted unit vertex normals of the neutral (P, 3)."""
    V, T = rig.neutral, rig.triangles
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    out = np.zeros_like(V)
    for c in range(3):
        np.add.at(out, T[:, c], n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


def polyline_distance(points: np.ndarray, vertices: np.ndarray, *, closed: bool) -> np.ndarray:
    """Distance of each point (n, d) to a polyline through ``vertices`` (m, d)."""
    a = vertices
    b = np.roll(vertices, -1, axis=0) if closed else vertices[1:]
    a = a[: b.shape[0]]
    ab = b - a
    t = np.einsum("nsd,sd->ns", points[:, None] - a[None], ab) / np.maximum((ab**2).sum(1), 1e-30)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.sqrt(((points[:, None] - closest) ** 2).sum(-1)).min(1)


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of 2-D points (n, 2) against a closed polygon (m, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < xint)).sum(1) % 2 == 1


def region_scales(rig, vertices: np.ndarray, table: Mapping[str, float]) -> np.ndarray:
    """Misplacement scale per vertex: the smallest scale of its regions in ``table`` (1 in none)."""
    out = np.full(len(vertices), np.inf)
    for region, s in table.items():
        if region in rig.regions:
            out = np.where(np.isin(vertices, rig.regions[region]), np.minimum(out, s), out)
    return np.where(np.isfinite(out), out, 1.0)
