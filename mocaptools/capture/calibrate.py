"""Calibration for a foreign layout: where a session's markers sit on the rig.

Real sessions use marker sets that are not ours. From one neutral frame of
the take, the markers are brought into the rig's frame by a similarity
transform (rotation, translation and one scale: the actor is not the rig's
size), then each is put at its closest point on the rig's skin (a triangle
and barycentric coordinates, as every layout marker). Markers farther than
``off_skin_mm`` from the skin (a head band, a hat) become stabilisation
markers, rigidly attached: their offset from the closest skin point is kept
in ``layout.provenance["offsets_m"]`` and in the marker note, and
:func:`marker_rig` puts them back where they are. The result is an ordinary
:class:`~mocaptools.layout.core.Layout`: train a model on it for that session.

The similarity comes from landmark correspondences when they are given
(Umeyama on the pairs, then refined), else from an automatic alignment:
the markers' principal axes are matched to the rig face's in each of the 24
axis assignments that keep handedness, each start is refined by trimmed
ICP with scale against dense samples of the skin (a k-d tree), the best
fit is kept and polished against the exact surface (trimesh closest points).

The neutral frame (when not given) is the frame, among those that see the
most markers, whose pairwise marker distances are closest to the take's
median distances: rigid head motion leaves distances unchanged, and a face
is at rest most of the time, so the median shape is the neutral one.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from itertools import permutations, product
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LayoutError, ReadError
from ..io import read_json
from ..layout.core import EXPRESSION, STABILISATION, Layout, Marker
from ..linalg import thin_svd
from ..markers import MarkerTake

#: Key of the rigid offsets (metres, rig frame) of off-skin markers in a layout's provenance.
OFFSETS_KEY = "offsets_m"
#: Frames looked at to choose the neutral frame (evenly spaced over the take).
NEUTRAL_CANDIDATES = 2000
#: Skin markers that move less than this (metres, any single shape) may serve as stabilisation markers.
QUASI_RIGID_M = 3e-3
#: A calibration whose trimmed fit RMS is above this (mm) is refused.
MAX_FIT_RMS_MM = 5.0
#: Actor-to-rig scales the automatic alignment considers.
SCALE_RANGE = (0.67, 1.5)
#: Fixed scales of the rigid ICP stage (faces vary some 10 % around a rig's size).
START_SCALES = (0.92, 1.0, 1.08)
#: Extra start rotations about each axis (degrees), around each principal-axis assignment.
START_TILTS_DEG = (30.0,)


@dataclass(frozen=True)
class Similarity:
    """``y = scale * R @ x + t``: capture → rig coordinates."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        P = np.asarray(points, dtype=np.float64)
        return self.scale * P @ self.rotation.T + self.translation

    def to_dict(self) -> dict[str, Any]:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation_m": self.translation.tolist()}


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, *,
            scale: bool = True) -> Similarity:
    """Weighted least-squares similarity (Umeyama 1991) taking ``source`` (n, 3) onto ``target`` (n, 3)."""
    X = np.asarray(source, dtype=np.float64)
    Y = np.asarray(target, dtype=np.float64)
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    if X.shape != Y.shape or X.ndim != 2 or X.shape[1] != 3 or w.shape != (len(X),):
        raise LayoutError(f"similarity fit: source {X.shape}, target {Y.shape} and weights {w.shape} do not match")
    if (w > 0).sum() < 3:
        raise LayoutError("similarity fit: needs at least 3 point pairs")
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    H = (Xc * w[:, None]).T @ Yc
    U, sv, Vt = np.linalg.svd(H)
    if sv[1] < 1e-9 * max(sv[0], 1e-300):
        raise LayoutError("similarity fit: the points are collinear (give at least 3 points not on one line)")
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    S = np.diag([1.0, 1.0, d])
    R = Vt.T @ S @ U.T
    var = float((w * (Xc**2).sum(1)).sum())
    s = float((sv * np.diag(S)).sum() / var) if scale and var > 0 else 1.0
    return Similarity(s, R, my - s * R @ mx)


# -- the neutral frame --------------------------------------------------------------
def neutral_frame(take: MarkerTake) -> int:
    """The most neutral frame of a take (see the module docstring for the rule)."""
    seen = ~take.missing
    count = seen.sum(1)
    if count.max(initial=0) < 3:
        raise LayoutError(f"{take.meta.get('source', 'take')}: no frame sees 3 markers or more")
    best = np.flatnonzero(count == count.max())
    if best.size > NEUTRAL_CANDIDATES:
        best = best[np.linspace(0, best.size - 1, NEUTRAL_CANDIDATES).round().astype(np.int64)]
    P = take.positions[best]
    sq = np.einsum("nkx,nkx->nk", P, P)
    D2 = sq[:, :, None] + sq[:, None] - 2.0 * np.einsum("nkx,njx->nkj", P, P)
    D = np.sqrt(np.maximum(D2, 0.0))  # NaN where a marker is missing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pairs never seen together: NaN, ignored
        med = np.nanmedian(D, axis=0)
        score = np.nanmean(np.abs(D - med), axis=(1, 2))
    score = np.where(np.isfinite(score), score, np.inf)
    return int(best[int(np.argmin(score))])


# -- correspondences ---------------------------------------------------------------
def read_correspondences(path: str | Path, rig) -> dict[str, int]:
    """A JSON object ``{marker label: landmark}`` → ``{marker label: rig vertex id}``.

    A value is a landmark index into the rig's 68 landmarks (``36``, or
    ``"landmark:36"``, or ``{"landmark": 36}``) or a vertex id
    (``"vertex:1234"`` or ``{"vertex": 1234}``).
    """
    path = Path(path)
    data = read_json(path, "correspondence file")
    if not isinstance(data, dict) or not data:
        raise ReadError(f"{path}: correspondences must be a JSON object {{marker label: landmark index or vertex}}")
    return {str(k): _vertex_of(v, rig, f"{path}: marker {k!r}") for k, v in data.items()}


def _vertex_of(value: Any, rig, where: str) -> int:
    kind, index = "landmark", value
    if isinstance(value, str) and ":" in value:
        kind, _, index = value.partition(":")
    elif isinstance(value, Mapping) and len(value) == 1:
        kind, index = next(iter(value.items()))
    try:
        if isinstance(index, bool):
            raise ValueError
        index = int(index)
    except (TypeError, ValueError):
        raise ReadError(f"{where}: {value!r} is not a landmark index, 'landmark:N' or 'vertex:N'") from None
    if kind == "vertex":
        if not 0 <= index < rig.n_vertices:
            raise ReadError(f"{where}: vertex {index} is outside the rig's {rig.n_vertices} vertices")
        return index
    if kind != "landmark":
        raise ReadError(f"{where}: unknown correspondence kind {kind!r} (use landmark or vertex)")
    ids = rig.landmarks.get("multipie68")
    if ids is None:
        raise ReadError(f"{where}: the rig has no 68 landmarks; give vertex ids ('vertex:N')")
    if not 0 <= index < len(ids):
        raise ReadError(f"{where}: landmark {index} is outside 0..{len(ids) - 1}")
    return int(ids[index])


# -- alignment ------------------------------------------------------------------------
def _face_normals(rig, triangles: np.ndarray) -> np.ndarray:
    V = rig.neutral[rig.triangles[triangles]]
    n = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _surface_samples(rig, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The skin's vertices and unit normals (area-weighted): coarse point-to-plane ICP targets.

    A vertex stands for the tangent plane through it, so the coarse fit sees
    distances to the surface, not to the nearest vertex, at k-d tree speed.
    """
    from ..layout.geometry import vertex_normals

    ids = np.unique(rig.triangles[triangles])
    return rig.neutral[ids], vertex_normals(rig)[ids]


def _trim_weights(d: np.ndarray, keep: float) -> np.ndarray:
    """1 for the ``keep`` fraction of closest points (and any within 1.5 × their median), else 0."""
    cut = max(np.quantile(d, keep), 1.5 * np.median(d))
    return (d <= cut).astype(np.float64)


def _clamped(sim: Similarity, scale_range: tuple[float, float]) -> Similarity:
    s = float(np.clip(sim.scale, *scale_range))
    return sim if s == sim.scale else Similarity(s, sim.rotation, sim.translation)


def _rotvec(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


def _icp(points: np.ndarray, init: Similarity, closest, *, iterations: int, keep: float, tol: float = 1e-10,
         scale_range: tuple[float, float] = SCALE_RANGE, damping: float = 1e-3) -> tuple[Similarity, float]:
    """Trimmed point-to-plane ICP with scale; returns the similarity and the trimmed RMS distance (m).

    Each step is one damped Gauss-Newton update of rotation, translation and
    log-scale about the markers' centroid (point-to-plane converges in a few
    steps where point-to-point crawls along a smooth face). The scale stays in
    ``scale_range``: a far start would otherwise shrink the markers onto a
    patch of skin, fitting by shrinking.
    """
    sim = _clamped(init, scale_range)
    rms = np.inf
    for it in range(iterations + 1):
        Z = sim.apply(points)
        C, N = closest(Z)
        r = np.einsum("kx,kx->k", Z - C, N)
        w = _trim_weights(np.abs(r), keep)
        new = float(np.sqrt((w * r**2).sum() / w.sum()))
        if it == iterations or (it > 0 and rms - new < tol * max(rms, 1e-12)):
            rms = min(rms, new)
            break
        rms = new
        zbar = (w @ Z) / w.sum()
        Q = Z - zbar
        J = np.hstack([np.cross(Q, N), N, np.einsum("kx,kx->k", N, Q)[:, None]])  # (K, 7): omega, dt, sigma
        A = (J * w[:, None]).T @ J
        A += damping * np.trace(A) / 7 * np.eye(7)
        b = -(J * w[:, None]).T @ r
        step = np.linalg.solve(A, b)
        scale = sim.scale * (1.0 + step[6])
        if not scale_range[0] <= scale <= scale_range[1]:
            # the scale at its bound: solve rotation and translation for that scale, not the free one
            sigma = float(np.clip(scale, *scale_range)) / sim.scale - 1.0
            step = np.append(np.linalg.solve(A[:6, :6], b[:6] - A[:6, 6] * sigma), sigma)
        Rw, f = _rotvec(step[:3]), 1.0 + step[6]
        sim = Similarity(sim.scale * f, Rw @ sim.rotation, f * Rw @ (sim.translation - zbar) + zbar + step[3:6])
    return sim, rms


def _proper_axis_maps() -> list[np.ndarray]:
    """The 24 rotations that send coordinate axes onto coordinate axes (signed permutations, det +1)."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


def _axes(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = P.mean(0)
    _, _, Vt = thin_svd(P - c)
    if np.linalg.det(Vt) < 0:
        Vt[2] *= -1
    return c, Vt


def align(points: np.ndarray, rig, *, correspondences: Mapping[int, int] | None = None,
          region: str | None = "face", keep: float = 0.8) -> tuple[Similarity, float]:
    """Similarity taking capture ``points`` (M, 3) onto the rig's skin, and its trimmed RMS (m).

    ``correspondences`` maps row indices of ``points`` to rig vertex ids (at
    least 3); without them the alignment is automatic.
    """
    import trimesh
    from scipy.spatial import cKDTree

    from ..layout.geometry import _mesh, region_triangles

    P = np.asarray(points, dtype=np.float64)
    tris = region_triangles(rig, region)
    tris = np.arange(rig.n_triangles) if tris is None else tris
    normals = _face_normals(rig, tris)
    samples, sample_normals = _surface_samples(rig, tris)
    tree = cKDTree(samples)

    def coarse(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = tree.query(Z)[1]
        return samples[i], sample_normals[i]

    mesh = _mesh(rig, tris)

    def exact(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        C, _, t = trimesh.proximity.closest_point(mesh, Z)
        return np.asarray(C), normals[np.asarray(t, dtype=np.int64)]

    if correspondences:
        rows = np.array(list(correspondences), dtype=np.int64)
        start = umeyama(P[rows], rig.neutral[np.array([correspondences[r] for r in rows.tolist()])])
        best = _icp(P, start, coarse, iterations=100, keep=keep)[0]
        return _icp(P, best, exact, iterations=30, keep=keep)
    cp, ap = _axes(P)
    cr, ar = _axes(samples)
    tilts = [np.eye(3)] + [_axis_rotation(axis, sign * a) for a in START_TILTS_DEG for axis in range(3) for sign in (1, -1)]
    starts = []
    for M in _proper_axis_maps():
        for T in tilts:
            R = T @ ar.T @ M @ ap
            starts.append(Similarity(1.0, R, cr - R @ cp))
    # rigid first, at a few fixed scales (actor and rig are both in metres, within some 10 % of each other):
    # with the scale free from the start, a fit a few degrees off shrinks or swells the markers onto a patch
    # of skin instead of turning
    fits = [_icp(P, s, coarse, iterations=12, keep=keep, scale_range=(1.0, 1.0)) for s in starts]
    order = np.argsort([f[1] for f in fits])[:8]
    fits = [_icp(P, _rescaled(fits[i][0], P, k), coarse, iterations=60, keep=keep, scale_range=(k, k))
            for i in order for k in START_SCALES]
    order = np.argsort([f[1] for f in fits])[:3]
    fits = [_icp(P, fits[i][0], coarse, iterations=100, keep=keep) for i in order]
    best = min(fits, key=lambda f: f[1])[0]
    return _icp(P, best, exact, iterations=30, keep=keep)


def _rescaled(sim: Similarity, points: np.ndarray, scale: float) -> Similarity:
    """``sim`` with another scale, about the points' centroid (which stays where ``sim`` puts it)."""
    c = points.mean(0)
    return Similarity(scale, sim.rotation, sim.apply(c[None])[0] - scale * sim.rotation @ c)


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


# -- the calibrated layout -----------------------------------------------------------
@dataclass(eq=False)
class Calibration:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    layout : Layout
        The session's markers on the rig (stabilisation markers with offsets).
    similarity : Similarity
        Capture → rig coordinates at the neutral frame.
    frame : int
        The neutral frame used.
    distance_mm : dict
        Label → distance of the aligned marker to the skin (mm).
    fit_rms_mm : float
        Trimmed RMS distance of the alignment (mm).
    skipped : list of str
        Markers not seen in the neutral frame (left out of the layout).
    """

    layout: Layout
    similarity: Similarity
    frame: int
    distance_mm: dict[str, float]
    fit_rms_mm: float
    skipped: list[str] = field(default_factory=list)

    def summary(self) -> str:
        n_stab = int(self.layout.stabilisation.sum())
        off = len(self.layout.provenance.get(OFFSETS_KEY, {}))
        line = (f"calibrated {len(self.layout)} markers from frame {self.frame}: scale {self.similarity.scale:.4f}, "
                f"fit RMS {self.fit_rms_mm:.2f} mm, {n_stab} stabilisation markers ({off} off the skin)")
        if self.skipped:
            line += f"; not seen in that frame, left out: {', '.join(self.skipped)}"
        return line


def calibrate(take: MarkerTake, rig, *, frame: int | None = None, correspondences: Mapping[str, int] | None = None,
              off_skin_mm: float = 8.0, name: str | None = None, region: str | None = "face",
              min_stabilisation: int = 3) -> Calibration:
    """Fit a rig to a session's markers and place each marker on its skin.

    Parameters
    ----------
    take : MarkerTake
        Metres (any capture frame).
    rig : Rig
    frame : int, optional
        The neutral frame (default: :func:`neutral_frame`, the most typical
        face of the take; give the frame where the actor holds a neutral
        face when there is one: markers are placed where that frame sees them).
    correspondences : dict, optional
        Marker label → rig vertex id (:func:`read_correspondences`), at least 3.
    off_skin_mm : float, default=8.0
        Markers farther from the skin become rigid stabilisation markers.
    region : str or None, default="face"
        Rig region the alignment fits to (the whole mesh if the rig lacks it);
        markers are then placed on the whole skin.
    min_stabilisation : int, default=3
        With fewer off-skin markers, the skin markers that move least under
        the rig's shapes (at most :data:`QUASI_RIGID_M`) are made stabilisation
        markers too, until there are this many.
    """
    if not np.isfinite(off_skin_mm) or off_skin_mm <= 0:
        raise LayoutError(f"calibrate: off_skin_mm must be a positive number, got {off_skin_mm}")
    return _calibrate_at(take, rig, neutral_frame(take) if frame is None else frame, correspondences=correspondences,
                         off_skin_mm=off_skin_mm, name=name, region=region, min_stabilisation=min_stabilisation)


def _calibrate_at(take: MarkerTake, rig, frame: int, *, correspondences: Mapping[str, int] | None,
                  off_skin_mm: float, name: str | None, region: str | None, min_stabilisation: int) -> Calibration:
    """:func:`calibrate` at a given frame."""
    from ..layout.geometry import snap

    source = str(take.meta.get("source", "take"))
    if not 0 <= frame < take.n_frames:
        raise LayoutError(f"{source}: neutral frame {frame} is outside the take's {take.n_frames} frames")
    seen = ~take.missing[frame]
    if seen.sum() < 3:
        raise LayoutError(f"{source}: frame {frame} sees {int(seen.sum())} markers, calibration needs at least 3")
    labels = [l for l, s in zip(take.labels, seen) if s]
    skipped = [l for l, s in zip(take.labels, seen) if not s]
    P = take.positions[frame, seen]
    pairs = None
    if correspondences:
        unknown = [k for k in correspondences if k not in take.labels]
        if unknown:
            raise LayoutError(f"{source}: correspondences name markers the take does not have: {unknown[:5]}")
        pairs = {labels.index(k): int(v) for k, v in correspondences.items() if k in labels}
        if len(pairs) < 3:
            raise LayoutError(f"{source}: only {len(pairs)} corresponding markers are seen in frame {frame}, 3 needed")
    _check_spread(P, rig, region, source)
    sim, rms = align(P, rig, correspondences=pairs, region=region)
    if not SCALE_RANGE[0] * 1.001 < sim.scale < SCALE_RANGE[1] / 1.001:
        raise LayoutError(
            f"{source}: the markers fit the rig only at the scale limit {sim.scale:.3g} (units wrong, or not a "
            "face capture?); give landmark correspondences"
        )
    if rms * 1e3 > MAX_FIT_RMS_MM:
        raise LayoutError(
            f"{source}: the markers do not fit the rig's skin (trimmed RMS {rms * 1e3:.1f} mm after alignment); "
            "give landmark correspondences"
        )
    Z = sim.apply(P)
    tri, bary, closest = snap(rig, Z)
    dist = np.linalg.norm(Z - closest, axis=1)
    off = dist > off_skin_mm * 1e-3
    motion = _point_motion(rig, tri, bary)
    role = np.where(off, STABILISATION, EXPRESSION).astype(object)
    if off.sum() < min_stabilisation:
        order = [i for i in np.argsort(motion) if not off[i] and motion[i] <= QUASI_RIGID_M]
        for i in order[: min_stabilisation - int(off.sum())]:
            role[i] = STABILISATION
    offsets: dict[str, list[float]] = {}
    markers = []
    for i, label in enumerate(labels):
        vertex = int(rig.triangles[tri[i]][int(np.argmax(bary[i]))])
        if off[i]:
            offsets[label] = (Z[i] - closest[i]).tolist()
            note = f"calibrated: off the skin ({dist[i] * 1e3:.1f} mm), rigid stabilisation marker"
        elif role[i] == STABILISATION:
            note = f"calibrated: on quasi-rigid skin (moves {motion[i] * 1e3:.1f} mm at most), stabilisation marker"
        else:
            note = f"calibrated: {dist[i] * 1e3:.2f} mm from the skin"
        markers.append(Marker(label, int(tri[i]), tuple(bary[i]), vertex, None, str(role[i]), note))
    provenance = {
        "method": "calibrate", "source": source, "rig": rig.name, "frame": int(frame),
        "alignment": "correspondences" if pairs else "auto", "similarity": sim.to_dict(),
        "fit_rms_mm": rms * 1e3, "off_skin_mm": float(off_skin_mm), OFFSETS_KEY: offsets,
    }
    if skipped:
        provenance["skipped"] = skipped
    layout = Layout(markers, name or f"{Path(source).stem}-calibrated", provenance)
    return Calibration(layout, sim, int(frame), {l: float(d * 1e3) for l, d in zip(labels, dist)}, rms * 1e3, skipped)


def _check_spread(P: np.ndarray, rig, region: str | None, source: str) -> None:
    """Stop early when the markers' spread is nowhere near the face's (millimetres read as metres...)."""
    from ..layout.geometry import region_triangles

    tris = region_triangles(rig, region)
    V = rig.neutral[np.unique(rig.triangles if tris is None else rig.triangles[tris])]
    ratio = float(np.sqrt(((P - P.mean(0)) ** 2).sum(1).mean() / ((V - V.mean(0)) ** 2).sum(1).mean()))
    if not 0.2 <= ratio <= 5.0:
        raise LayoutError(
            f"{source}: the markers spread {ratio:.3g} times as wide as the rig's face (units wrong, or not a "
            "face capture?)"
        )


def calibration_frames(path: str | Path, *, frame: int | None = None, max_frames: int = 4 * NEUTRAL_CANDIDATES,
                       chunk_frames: int = 8192) -> tuple[MarkerTake, np.ndarray]:
    """The frames of a C3D file calibration looks at, read in chunks (bounded memory on long sessions).

    With ``frame``, that frame only; otherwise every k-th frame, at most
    ``max_frames`` of them. Returns the take of those frames and their
    indices in the file.
    """
    from ..io.c3d import iter_markers

    parts: list[np.ndarray] = []
    index: list[np.ndarray] = []
    first = None
    step = 1
    for chunk in iter_markers(path, chunk_frames=chunk_frames):
        if first is None:
            first = chunk
            total = int(chunk.meta.get("n_frames_total", chunk.n_frames))
            if frame is not None and not 0 <= frame < total:
                raise LayoutError(f"{path}: neutral frame {frame} is outside the take's {total} frames")
            step = max(1, -(-total // max_frames))
        s = int(chunk.meta["frame_offset"])
        g = np.arange(s, s + chunk.n_frames)
        keep = g == frame if frame is not None else g % step == 0
        if keep.any():
            parts.append(chunk.positions[keep])
            index.append(g[keep])
    if first is None:
        raise LayoutError(f"{path}: the take holds no frames")
    meta = {k: v for k, v in first.meta.items() if k not in ("frame_offset", "n_frames_total")}
    return MarkerTake(np.concatenate(parts), first.labels, first.rate, meta), np.concatenate(index)


def _point_motion(rig, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Largest displacement (m) of each surface point under any single shape."""
    _, D = rig.at_points(tri, bary)
    return np.linalg.norm(D, axis=-1).max(0) if D.shape[0] else np.zeros(len(tri))


def marker_rig(layout: Layout, rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neutral positions (K, 3), deltas (L, K, 3) and the on-skin mask (K,) of a layout's markers.

    Markers with a rigid offset (``provenance["offsets_m"]``, from
    :func:`calibrate`) sit at their surface point plus the offset and do not
    follow the skin's shapes.
    """
    x0, D = layout.point_rig(rig)
    offsets = layout.provenance.get(OFFSETS_KEY) or {}
    skin = np.ones(len(layout), dtype=bool)
    for k, label in enumerate(layout.labels):
        if label in offsets:
            off = np.asarray(offsets[label], dtype=np.float64)
            if off.shape != (3,) or not np.isfinite(off).all():
                raise LayoutError(f"layout {layout.name!r}: offset of marker {label!r} must be 3 numbers")
            x0[k] += off
            D[:, k] = 0.0
            skin[k] = False
    return x0, D, skin
