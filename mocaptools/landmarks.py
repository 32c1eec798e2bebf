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
   the point poorly, so the registration's stays;
5. template regions go to the rig vertices within reach of the registered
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
