"""Landmarks for any rig: the sample rig's 68 landmarks carried over by surface registration.

Game and web avatars have no landmarks, yet empirical layouts, exclusion
zones and stabilisation sites are placed from them. A template head that has
them (the bundled sample rig, :func:`mocaptools.sample.make_sample_rig`) is
registered onto the rig's neutral and its landmarks and regions are carried
over:

1. **similarity** (rotation, translation, scale): Procrustes on the motion
   centres of the shapes both rigs share (names matched through
   :mod:`mocaptools.names`: ``jawOpen`` ↔ ``jawOpen``, ``eyeBlink_L`` ↔
   ``eyeBlinkLeft``…), so an avatar in centimetres, standing 1.6 m up or
   turned, starts in place; without shared names, the centre and spread of
   the moving vertices;
2. **rigid ICP with scale** of the template's face onto the rig's surface
   (:func:`trimesh.registration.icp`);
3. **non-rigid ICP** (:func:`trimesh.registration.nricp_amberg`, Amberg et
   al. 2007) of the template's face mesh onto the rig's surface;
4. each landmark goes to the rig vertex closest to where the registered
   template puts it, except the lower jaw contour (Multi-PIE 4-12, the chin
   and the jaw below the mouth corners): the contour is the face's outline
   seen from the front, so those go where the template defines them, at
   their frontal (x, y) on the rig's front-most surface (a ray along the
   template's view axis after the similarity). Registration slides them
   down the jaw's underside on a rig whose jaw is wider or deeper than the
   sample's (ICT: 9-30 mm off, 0-14 mm from the front); on the side of the
   face (0-3, 13-16) the surface is grazing and the frontal position fixes
   the point poorly: those go onto the rig's outline seen from the front,
   in the 68-point convention's directions from the eyes (:func:`_outline`,
   after step 5);
5. where the rig's skin is cut open, as a face mesh usually is (eyeballs
   and mouth are other meshes), the eye and inner lip landmarks go onto the
   cut, seen along the same axis: eye corners at the ends of the opening
   that frontal rays pass through (they miss, or meet the inside of the
   head), lids on its upper and lower edges at the template's proportions,
   inner lips on the line where the lips meet (:func:`_refine`). A closed
   eye or mouth (the sample rig itself) keeps the registration's points;
6. template regions go to the rig vertices within reach of the registered
   face (the narrow zones, eyelid margin, inner lips, nostrils, hairline,
   are then derived from the landmarks by
   :mod:`mocaptools.layout.constraints`); and the ``stabilisation`` region
   is the rig's own rigid skin: face vertices that no shape moves (or its
   least-moving tenth).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MocapError
from .rig import Rig

#: The landmark set carried over.
LANDMARKS = "multipie68"
#: Fewer distinct landmark vertices than this: the template did not fit (not a face, or far too coarse a mesh).
MIN_DISTINCT = 48
#: Template regions not carried over: derived from the landmarks on the rig itself, at its resolution.
DERIVED_ZONES = ("eyelid_margin", "inner_lips", "nostrils", "hairline")
#: A rig vertex farther than this from the registered template face gets none of its regions (metres, template scale).
REACH_M = 0.005
#: Lower jaw contour landmarks placed by their frontal position (chin and jaw below the mouth corners).
FRONTAL_LANDMARKS = np.arange(4, 13)
#: A frontal hit farther than this from the registered landmark is not the face (template metres): keep the registration's.
FRONTAL_REACH_M = 0.04
#: Step of the frontal ray grid that finds the openings and the outline (template metres).
RAY_STEP_M = 0.0005
#: How far around the registered eye (its landmarks' box) the eye opening is looked for (template metres).
EYE_MARGIN_M = 0.008
#: A registered eye or lip pair wider than this is no face feature: nothing is looked for (template metres).
MAX_FEATURE_M = 0.06
#: How far above and below the registered inner lips the line where the lips meet is looked for (template metres).
LIP_MARGIN_M = 0.004
#: Each eye: corner, upper lid, upper lid, corner, lower lid, lower lid (Multi-PIE order).
EYES = (np.arange(36, 42), np.arange(42, 48))
#: Inner lips: (upper, lower) pairs across the mouth, and the two corners.
INNER_LIP_PAIRS = ((61, 67), (62, 66), (63, 65))
INNER_LIP_CORNERS = (60, 64)
INNER_LIPS = np.arange(60, 68)
#: The mouth is cut open (the inner lips are on the cut) when the skin has an open edge this near them (template metres).
LIP_REACH_M = 0.010
#: The jaw contour's side (Multi-PIE 0-3 and 13-16), placed on the face's outline seen from the front (:func:`_outline`).
SIDE_LANDMARKS = np.r_[0:4, 13:17]
#: Their directions from the eyes' centre seen from the front, degrees below the horizontal (0 and 16, 1 and 15, 2
#: and 14, 3 and 13): the 68-point convention's mean shape (iBUG 300-W, as dlib and OpenFace align to), mirrored.
SIDE_ANGLES_DEG = (0.7, 15.6, 29.4, 41.5)
#: The outline: where the skin seen along the view turns more than this from it (degrees), or the surface jumps back.
OUTLINE_DEG = 80.0
#: A jump back of the front-most surface by more than this from one ray to the next is an occluding edge (template metres).
OUTLINE_JUMP_M = 0.005
#: The outline is looked for along each direction between these fractions of the registered point's distance from
#: the eyes (the registration has the distance to a few mm, not the height: ears, hair and neck lie beyond).
OUTLINE_SPAN = (0.8, 1.25)
#: Face skin that no shape moves more than this is rigid: where stabilisation markers go (metres)...
RIGID_M = 0.0005
#: ... or, on a rig whose whole face moves a little (ICT's forehead: up to 1.6 mm), its least-moving tenth.
RIGID_QUANTILE = 0.1


@dataclass
class Transfer:
    """Landmarks and regions carried onto a rig, with how well the template fitted.

    ``fit_mm`` is the mean distance from the registered template face to the
    rig's surface; ``scale`` the template-to-rig similarity scale.
    """

    landmarks: np.ndarray
    regions: dict[str, np.ndarray]
    scale: float
    fit_mm: float
    method: str
    registered: np.ndarray = field(repr=False, default_factory=lambda: np.empty((0, 3)))

    def meta(self) -> dict[str, Any]:
        return {"template": "sample rig", "alignment": self.method, "scale": round(self.scale, 6),
                "fit_mm": round(self.fit_mm, 4)}


def _motion_centres(rig: Rig, shapes: list[int]) -> np.ndarray:
    """Where each shape moves the skin most: the centre of the vertices moving over half its largest motion."""
    out = []
    for k in shapes:
        m = np.linalg.norm(rig.deltas[k].astype(np.float64), axis=1)
        w = np.where(m > 0.5 * m.max(), m, 0.0)
        out.append(w @ rig.neutral / w.sum())
    return np.array(out)


def _shared_shapes(template: Rig, rig: Rig) -> list[tuple[int, int]]:
    """(template shape, rig shape) pairs with the same normalised name and one-to-one, both moving."""
    from .names import shape_matrix

    M, _, _ = shape_matrix(template.shape_names, rig.shape_names)
    moves_t = template.deltas.reshape(template.n_shapes, -1).any(1)
    moves_r = rig.deltas.reshape(rig.n_shapes, -1).any(1) if rig.n_shapes else np.zeros(0, dtype=bool)
    pairs = []
    for i in range(template.n_shapes):
        hits = np.flatnonzero(M[i])
        if hits.size == 1 and np.count_nonzero(M[:, hits[0]]) == 1 and moves_t[i] and moves_r[hits[0]]:
            pairs.append((i, int(hits[0])))
    return pairs


def _similarity(template: Rig, rig: Rig) -> tuple[np.ndarray, str]:
    """4x4 similarity taking the template into the rig's frame, and how it was found."""
    from trimesh.registration import procrustes

    pairs = _shared_shapes(template, rig)
    if len(pairs) >= 6:
        A = _motion_centres(template, [p[0] for p in pairs])
        B = _motion_centres(rig, [p[1] for p in pairs])
        T = procrustes(A, B, reflection=False, scale=True, return_cost=False)
        return np.asarray(T, dtype=np.float64), f"motion centres of {len(pairs)} shared shapes"

    def spread(r: Rig) -> tuple[np.ndarray, float]:
        P = r.neutral[r.moving_vertices(1e-3 * _unit(r))] if r.n_shapes else r.neutral
        P = P if len(P) >= 10 else r.neutral
        c = P.mean(0)
        return c, float(np.sqrt(((P - c) ** 2).sum(1).mean()))

    (ct, st), (cr, sr) = spread(template), spread(rig)
    T = np.eye(4)
    T[:3, :3] *= sr / st
    T[:3, 3] = cr - (sr / st) * ct
    return T, "centre and spread of the moving vertices (no shared shape names)"


def _unit(rig: Rig) -> float:
    """Rough metres per rig unit from the head's size (a head is about 0.2 m across)."""
    size = float(np.linalg.norm(np.ptp(rig.neutral, axis=0)))
    return 1.0 if 0.05 < size < 5.0 else size / 0.3


def transfer_landmarks(rig: Rig, template: Rig | None = None) -> Transfer:
    """Register ``template`` (default: the sample rig) onto ``rig`` and carry its landmarks and regions over.

    Deterministic (no random start). Raises :class:`MocapError` when the rig
    has no triangles or the template has no 68 landmarks.
    """
    import trimesh
    from scipy.spatial import cKDTree
    from trimesh.registration import icp, nricp_amberg

    if template is None:
        from .sample import make_sample_rig

        template = make_sample_rig()
    if LANDMARKS not in template.landmarks or "face" not in template.regions:
        raise MocapError(f"template rig {template.name!r} has no {LANDMARKS} landmarks and 'face' region")
    if rig.n_triangles == 0:
        raise MocapError(f"rig {rig.name!r} has no triangles: landmarks are carried over onto a surface")
    T0, method = _similarity(template, rig)
    # register in the template's frame and units: every threshold below is in template metres
    local = trimesh.transform_points(rig.neutral, np.linalg.inv(T0))
    target = trimesh.Trimesh(local, rig.triangles, process=False)
    face_ids = template.regions["face"]
    face = template.subset_vertices(face_ids)
    T1, moved, _ = icp(face.neutral, target, initial=np.eye(4), threshold=1e-7, max_iterations=50, scale=True)
    scale = float(abs(np.linalg.det(T0[:3, :3]) * np.linalg.det(np.asarray(T1)[:3, :3])) ** (1 / 3))
    source = trimesh.Trimesh(moved, face.triangles, process=False)
    registered = np.asarray(nricp_amberg(source, target, distance_threshold=6 * REACH_M))
    _, dist, _ = trimesh.proximity.closest_point(target, registered)
    where = -np.ones(template.n_vertices, dtype=np.int64)
    where[face_ids] = np.arange(face_ids.size)
    lm = where[template.landmarks[LANDMARKS]]
    if (lm < 0).any():
        raise MocapError(f"template rig {template.name!r}: some landmarks are outside its 'face' region")
    points = registered[lm]
    points[FRONTAL_LANDMARKS] = _frontal(target, template.landmark_positions()[FRONTAL_LANDMARKS],
                                         points[FRONTAL_LANDMARKS], FRONTAL_REACH_M)
    front = _Front.of(target)
    points = _refine(front, points, template.landmark_positions())
    points = _outline(front, points)
    landmarks = _nearest_vertices(local, rig.triangles, target, points)
    distinct = np.unique(landmarks).size
    if distinct < MIN_DISTINCT or landmarks[36] == landmarks[45]:
        raise MocapError(f"rig {rig.name!r}: the sample head does not fit this mesh (the 68 landmarks land on "
                         f"{distinct} vertices): not a face, or too coarse")
    gap, nearest = cKDTree(registered).query(local)
    reach = gap <= REACH_M * float(np.linalg.det(np.asarray(T1)[:3, :3])) ** (1 / 3)
    regions: dict[str, np.ndarray] = {}
    for name, ids in template.regions.items():
        if name in DERIVED_ZONES:
            continue
        member = np.zeros(face_ids.size, dtype=bool)
        ids_local = where[ids]
        member[ids_local[ids_local >= 0]] = True
        regions[name] = np.flatnonzero(reach & member[nearest])
    moves = (rig.motion_range() if rig.n_shapes else np.zeros(rig.n_vertices)) / scale
    limit = max(RIGID_M, float(np.quantile(moves[reach], RIGID_QUANTILE))) if reach.any() else 0.0
    regions["stabilisation"] = np.flatnonzero(reach & (moves <= limit))
    registered = trimesh.transform_points(registered, T0)
    return Transfer(landmarks, regions, scale, float(dist.mean() * 1e3), method, registered)


def _frontal(mesh, template_points: np.ndarray, fallback: np.ndarray, reach: float) -> np.ndarray:
    """The front-most surface point at each template point's (x, y), along the template's view axis (-z).

    Where the ray misses, or hits farther than ``reach`` from ``fallback``
    (another part of the mesh), ``fallback`` stays.
    """
    origins = np.array(template_points, dtype=np.float64)
    origins[:, 2] = float(mesh.vertices[:, 2].max()) + 1.0
    hits, rays, _ = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(origins), 1)))
    out = np.array(fallback, dtype=np.float64)
    for k in range(len(origins)):
        z = hits[rays == k]
        if len(z):
            front = z[z[:, 2].argmax()]
            if np.linalg.norm(front - out[k]) <= reach:
                out[k] = front
    return out


@dataclass
class _Front:
    """The rig's surface seen from the front, along the template's view axis (-z) after the similarity."""

    mesh: Any
    #: +1 when the faces are wound outwards (normals along +z on the front of the face), else -1.
    facing: float = 1.0
    #: Vertices on the mesh's open edges (edges of one triangle): where the skin is cut open.
    edge: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))

    @classmethod
    def of(cls, mesh) -> "_Front":
        from trimesh.grouping import group_rows

        front = mesh.vertices[:, 2] > np.quantile(mesh.vertices[:, 2], 0.9)
        open_edges = mesh.edges_sorted[group_rows(mesh.edges_sorted, require_count=1)]
        return cls(mesh, 1.0 if mesh.vertex_normals[front, 2].sum() >= 0 else -1.0,
                   mesh.vertices[np.unique(open_edges)])

    def cut_near(self, points: np.ndarray, reach: float) -> bool:
        """Whether the skin is cut open within ``reach`` of any of ``points``."""
        from scipy.spatial import cKDTree

        return len(self.edge) > 0 and bool(np.isfinite(cKDTree(self.edge).query(points, distance_upper_bound=reach)[0]).any())

    def depth(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Front-most depth (z) at each (x, y) of the grid ``xs`` × ``ys`` (-inf on a miss), and whether the
        ray goes through the skin there: it misses, or first meets a face from behind (the inside of the
        head, seen through an eye or mouth opening)."""
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        origins = np.c_[X.ravel(), Y.ravel(), np.full(X.size, float(self.mesh.vertices[:, 2].max()) + 1.0)]
        hits, rays, tris = self.mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(origins), 1)))
        Z = np.full(X.size, -np.inf)
        np.maximum.at(Z, rays, hits[:, 2])
        first = np.flatnonzero(hits[:, 2] >= Z[rays])
        through = np.ones(X.size, dtype=bool)
        through[rays[first]] = self.mesh.face_normals[tris[first], 2] * self.facing < 0
        return Z.reshape(X.shape), through.reshape(X.shape)


    def along(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Front-most depth at each (x, y) (-inf on a miss) and how far the skin there faces the view (cosine, outwards)."""
        origins = np.c_[xy, np.full(len(xy), float(self.mesh.vertices[:, 2].max()) + 1.0)]
        hits, rays, tris = self.mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(origins), 1)))
        Z, facing = np.full(len(xy), -np.inf), np.full(len(xy), -1.0)
        if len(rays):
            np.maximum.at(Z, rays, np.asarray(hits).reshape(-1, 3)[:, 2])
            first = np.flatnonzero(hits[:, 2] >= Z[rays])
            facing[rays[first]] = self.mesh.face_normals[tris[first], 2] * self.facing
        return Z, facing


def _outline(front: _Front, points: np.ndarray) -> np.ndarray:
    """The jaw contour's side (:data:`SIDE_LANDMARKS`) on the face's outline seen from the front.

    The 68-point convention puts the contour on the outline of a frontal
    view: a property of the view, not a fixed vertex, so a template's
    contour vertex lands on the front of a wider or deeper jaw, 10-15 mm from
    where the outline is. Each point goes in the convention's direction from
    the eyes' centre (:data:`SIDE_ANGLES_DEG`), to the first surface point
    there, outwards from near the registered point, where the skin turns
    :data:`OUTLINE_DEG` from the view or the surface jumps back (an ear, the
    neck behind). No outline in the span: the registered point stays.
    """
    out = np.array(points, dtype=np.float64)
    centre = points[36:48, :2].mean(0)
    cos = np.cos(np.radians(OUTLINE_DEG))
    for k in SIDE_LANDMARKS:
        a = np.radians(SIDE_ANGLES_DEG[min(k, 16 - k)])
        u = np.array([np.sign(points[k, 0] - centre[0]) * np.cos(a), -np.sin(a)])
        r = float(np.linalg.norm(points[k, :2] - centre))
        rr = np.arange(OUTLINE_SPAN[0] * r, OUTLINE_SPAN[1] * r, RAY_STEP_M)
        xy = centre + rr[:, None] * u
        Z, facing = front.along(xy)
        with np.errstate(invalid="ignore"):
            edge = ~np.isfinite(Z) | (facing < cos) | np.r_[Z[:-1] - Z[1:] > OUTLINE_JUMP_M, False]
        hit = np.flatnonzero(edge)
        if hit.size and hit[0] > 0:
            j = hit[0] if np.isfinite(Z[hit[0]]) and facing[hit[0]] > 0 else hit[0] - 1
            out[k] = [xy[j, 0], xy[j, 1], Z[j]]
    return out


def _axis(lo: float, hi: float) -> np.ndarray:
    return np.arange(lo, hi + 0.5 * RAY_STEP_M, RAY_STEP_M)


def _refine(front: _Front, points: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Eye and inner lip landmarks moved onto the openings the rig has there.

    Registration leaves them where the template's features were, and the
    template's eyes and lips are not the rig's (ICT's eyes are wider than the
    sample's, its lower lids and lips higher). Where the rig's skin is cut
    open (the usual face mesh: eyeballs and mouth are other meshes), the
    cut says where they are, seen from the front (the template's view axis
    after the similarity): eye corners at the ends of the eye opening, the
    lids on its upper and lower edges, the inner lips on the line where the
    lips meet. A rig whose eyes or mouth are closed skin (the sample rig
    itself) keeps the registration's points, so the template onto itself
    still gets its own landmarks.
    """
    out = np.array(points, dtype=np.float64)
    for ids in EYES:
        out[ids] = _eye(front, out[ids], template[ids])
    if front.cut_near(out[INNER_LIPS], LIP_REACH_M):
        for ids in [list(pair) for pair in INNER_LIP_PAIRS] + [[k] for k in INNER_LIP_CORNERS]:
            out[ids] = _lip_line(front, out[ids])
    return out


def _eye(front: _Front, points: np.ndarray, template: np.ndarray) -> np.ndarray:
    """An eye's six landmarks on the opening the rig has there (rays through the skin, seen from the front).

    The corners go to the opening's ends, the lids to its upper and lower
    edges at the template's proportions between the corners. No opening
    enclosed near the registered eye: the points stay.
    """
    from scipy import ndimage

    if np.ptp(points[:, :2], axis=0).max() > MAX_FEATURE_M:
        return points  # the template did not land on a face here
    margin = EYE_MARGIN_M * np.ones(2)
    lo, hi = points[:, :2].min(0) - margin, points[:, :2].max(0) + margin
    xs, ys = _axis(lo[0], hi[0]), _axis(lo[1], hi[1])
    Z, through = front.depth(xs, ys)
    labels, _ = ndimage.label(through)
    if not labels.any():
        return points
    centre = points[:, :2].mean(0)
    cells = np.argwhere(labels > 0)
    hole = labels == labels[tuple(cells[((np.c_[xs[cells[:, 0]], ys[cells[:, 1]]] - centre) ** 2).sum(1).argmin()])]
    cols = np.flatnonzero(hole.any(1))
    if cols[0] == 0 or cols[-1] == len(xs) - 1 or hole[:, 0].any() or hole[:, -1].any():
        return points  # not enclosed: not an eye opening
    out = np.array(points)
    ends = {}
    for i, step in ((cols[0], -1), (cols[-1], 1)):
        j = int(round(np.flatnonzero(hole[i]).mean()))
        ends[i] = np.array([xs[i + step], ys[j], Z[i + step, j]])
    a, b = (0, 3) if abs(points[0, 0] - xs[cols[0]]) < abs(points[3, 0] - xs[cols[0]]) else (3, 0)
    out[a], out[b] = ends[cols[0]], ends[cols[-1]]
    for k, upper in ((1, True), (2, True), (4, False), (5, False)):
        f = (template[k, 0] - template[a, 0]) / (template[b, 0] - template[a, 0])
        i = int(np.abs(xs - (out[a, 0] + f * (out[b, 0] - out[a, 0]))).argmin())
        rows = np.flatnonzero(hole[i])
        if rows.size:
            j = rows[-1] + 1 if upper else rows[0] - 1
            out[k] = [xs[i], ys[j], Z[i, j]]
    return out


def _lip_line(front: _Front, points: np.ndarray) -> np.ndarray:
    """Inner lip landmarks (an upper/lower pair at one x, or a corner) on the line where the lips meet.

    Seen from the front, the lips meet in a groove: the gap the rays pass
    through, or else the deepest point of the skin's profile down the
    column. The upper landmark goes to the upper edge, the lower one to the
    lower edge, a corner to the upper edge. A groove at the window's edge is
    no groove: the points stay.
    """
    x, mid = float(points[:, 0].mean()), float(points[:, 1].mean())
    half = 0.5 * float(np.ptp(points[:, 1])) + LIP_MARGIN_M
    if half > MAX_FEATURE_M:
        return points
    ys = _axis(mid - half, mid + half)
    z, through = front.depth(np.array([x]), ys)
    z, gap = z[0], through[0]
    rows = np.flatnonzero(gap) if gap.any() else np.array([int(z.argmin())])
    if rows[0] == 0 or rows[-1] == len(ys) - 1:
        return points
    top, bottom = (rows[-1] + 1, rows[0] - 1) if gap.any() else (rows[0], rows[0])
    picked = [top] if len(points) == 1 else [top, bottom]
    return np.array([[x, ys[j], z[j]] for j in picked])


def _nearest_vertices(vertices: np.ndarray, triangles: np.ndarray, mesh, points: np.ndarray) -> np.ndarray:
    """Vertex ids closest to points on (or near) a surface: the nearest corner of the closest triangle."""
    import trimesh

    closest, _, tri = trimesh.proximity.closest_point(mesh, points)
    corners = triangles[np.asarray(tri, dtype=np.int64)]
    d = np.linalg.norm(vertices[corners] - closest[:, None], axis=2)
    return corners[np.arange(len(points)), d.argmin(1)].astype(np.int64)


def with_landmarks(rig: Rig, transfer: Transfer | None = None) -> Rig:
    """``rig`` given carried-over landmarks and the regions it lacks (in place; returns it).

    A rig that already has the 68 landmarks is returned unchanged. Its own
    regions are kept; transferred ones only fill the gaps.
    """
    if LANDMARKS in rig.landmarks and len(rig.landmarks[LANDMARKS]) == 68:
        return rig
    transfer = transfer or transfer_landmarks(rig)
    rig.landmarks[LANDMARKS] = transfer.landmarks
    for name, ids in transfer.regions.items():
        if name not in rig.regions and ids.size:
            rig.regions[name] = ids
    rig.meta["landmarks_transferred"] = transfer.meta()
    return rig


__all__ = ["LANDMARKS", "Transfer", "transfer_landmarks", "with_landmarks"]
