"""Calibration for a foreign layout: where a session's markers sit on the rig.

Real sessions use marker sets that are not ours. The head markers are found
from the motion itself (the largest group whose pairwise distances stay
constant over the take, :func:`~mocaptools.capture.stabilise.rigid_group`;
``head=`` globs to name them, ``ignore=`` to leave markers out). The
neutral stretch is the half second whose solved expression is smallest
(:func:`neutral_stretch`: calibrate at a first frame, track the markers
through the take, score every frame's expression on the rig, pick, refit);
``neutral=`` gives a frame or a stretch. At that stretch (the markers'
median, head motion removed) the markers are brought into the rig's frame
by a similarity transform (rotation, translation and one scale: the actor
is not the rig's size, the capture not y-up metres), then each is put at
its closest point on the rig's skin (a triangle and barycentric
coordinates, as every layout marker). Head markers off the skin or on skin
the rig does not move (a cap on the scalp, a head band) become rigid
stabilisation markers: their offset from the closest skin point is kept in
``layout.provenance["offsets_m"]`` and :func:`marker_rig` puts them back
where they are. Markers far off the skin that are not head markers (a
ghost) are left out. The similarity, the stretch and the skin markers'
offsets at it are stored in the provenance, and ``solve`` applies them. The
result is an ordinary :class:`~mocaptools.layout.core.Layout`: train a
model on it for that session.

The similarity comes from landmark correspondences when they are given
(Umeyama on the pairs, then refined), else from an automatic alignment:
the markers' principal axes are matched to the rig face's in each of the 24
axis assignments that keep handedness, each start is refined by trimmed
ICP with scale against dense samples of the skin (a k-d tree), the best
fit is kept and polished against the exact surface (trimesh closest points).

The first frame (:func:`neutral_frame`) is the frame, among those that see
the most regularly seen markers, whose pairwise marker distances are
closest to the take's median distances.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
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
from ..capture.labels import matching as _matching
from ..pose import Similarity, umeyama  # noqa: F401 (the calibration's API; capture → rig similarities live in pose)

#: Key of the rigid offsets (metres, rig frame) of off-skin markers in a layout's provenance.
OFFSETS_KEY = "offsets_m"
#: Key of where the skin markers sat off their skin point at the neutral stretch (metres, rig frame).
NEUTRAL_OFFSETS_KEY = "neutral_offsets_m"
#: Frames looked at to choose the neutral frame (evenly spaced over the take).
NEUTRAL_CANDIDATES = 2000
#: Skin markers that move less than this (metres, any single shape) may serve as stabilisation markers.
QUASI_RIGID_M = 3e-3
#: Head markers off the skin, or on skin that moves less than this (metres, any single shape: the scalp),
#: get a rigid offset; the others (a lid the take never moved) are face markers.
HEAD_SKIN_MOTION_M = 1e-3
#: Markers this many times ``off_skin_mm`` from the skin that are not head markers are left out (a ghost).
GHOST_FACTOR = 2.0
#: A calibration whose trimmed fit RMS is above this (mm) is refused.
MAX_FIT_RMS_MM = 5.0
#: Actor-to-rig scales the automatic alignment considers.
SCALE_RANGE = (0.67, 1.5)
#: Fixed scales of the rigid ICP stage (faces vary some 10 % around a rig's size).
START_SCALES = (0.92, 1.0, 1.08)
#: Extra start rotations about each axis (degrees), around each principal-axis assignment.
START_TILTS_DEG = (30.0,)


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
          region: str | None = "face", keep: float = 0.8, start: Similarity | None = None) -> tuple[Similarity, float]:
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

    if start is not None:  # refine a known alignment
        return _icp(P, _icp(P, start, coarse, iterations=100, keep=keep)[0], exact, iterations=30, keep=keep)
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
    left_out: list[str] = field(default_factory=list)
    neutral: tuple[int, int] | None = None

    def summary(self) -> str:
        n_stab = int(self.layout.stabilisation.sum())
        off = len(self.layout.provenance.get(OFFSETS_KEY, {}))
        line = (f"calibrated {len(self.layout)} markers from frame {self.frame}: scale {self.similarity.scale:.4f}, "
                f"fit RMS {self.fit_rms_mm:.2f} mm, {n_stab} stabilisation markers ({off} off the skin)")
        if self.neutral is not None and self.neutral[1] - self.neutral[0] > 1:
            line = line.replace(f"from frame {self.frame}", f"from the neutral frames {self.neutral[0]}:{self.neutral[1]}")
        if self.skipped:
            line += f"; not seen in that frame, left out: {', '.join(self.skipped)}"
        if self.left_out:
            line += f"; off the skin and not rigid with the head, left out: {', '.join(self.left_out)}"
        head = self.layout.provenance.get("head", {})
        if head:
            line += f"\nhead markers: {', '.join(head.get('markers', [])) or 'none'} ({head.get('why', '')})"
        return line


def calibrate(take: MarkerTake, rig, *, frame: int | None = None, neutral: Any = None,
              correspondences: Mapping[str, int] | None = None, off_skin_mm: float = 8.0, name: str | None = None,
              region: str | None = "face", min_stabilisation: int = 3, head: Sequence[str] | None = None,
              ignore: Sequence[str] | None = None, frame_index: np.ndarray | None = None) -> Calibration:
    """Fit a rig to a session's markers and place each marker on its skin.

    Parameters
    ----------
    take : MarkerTake
        Metres (any capture frame).
    rig : Rig
    frame : int, optional
        Same as ``neutral=frame`` (kept for callers of the one-frame calibration).
    neutral : None, int or (start, stop)
        Where the face is neutral, in the frame numbers of ``frame_index``
        (default: the take's own 0..n-1). None: the stretch whose solved
        expression is smallest (:func:`neutral_stretch`). Markers are placed
        where that stretch sees them (their median, head motion removed).
    correspondences : dict, optional
        Marker label → rig vertex id (:func:`read_correspondences`), at least 3.
    off_skin_mm : float, default=8.0
        Markers farther from the skin are rigid stabilisation markers (a head
        band) when no head markers are found; with head markers, face markers
        more than :data:`GHOST_FACTOR` times this from the skin are left out
        (a ghost, a stray marker).
    region : str or None, default="face"
        Rig region the alignment fits to (the whole mesh if the rig lacks it);
        markers are then placed on the whole skin.
    min_stabilisation : int, default=3
        Without head markers, the skin markers that move least under the
        rig's shapes (at most :data:`QUASI_RIGID_M`) are made stabilisation
        markers until there are this many.
    head : list of glob patterns, optional
        The head markers (``["root-*"]``); default: the largest rigid group of
        the take (:func:`~mocaptools.capture.stabilise.rigid_group`).
    ignore : list of glob patterns, optional
        Markers to leave out (``["Unlabeled*"]``).
    frame_index : int array (n_frames,), optional
        The file frame of each frame of ``take`` (when it holds every k-th frame).
    """
    from ..capture.stabilise import rigid_group

    if not np.isfinite(off_skin_mm) or off_skin_mm <= 0:
        raise LayoutError(f"calibrate: off_skin_mm must be a positive number, got {off_skin_mm}")
    source = str(take.meta.get("source", "take"))
    index = np.arange(take.n_frames) if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    keep = ~_matching(take.labels, ignore)
    if keep.sum() < 3:
        raise LayoutError(f"{source}: --ignore leaves {int(keep.sum())} markers, calibration needs at least 3")
    if not keep.all():
        take = MarkerTake(take.positions[:, keep], [l for l, k in zip(take.labels, keep) if k], take.rate, dict(take.meta))
    if head:
        members = np.flatnonzero(_matching(take.labels, head)).tolist()
        if len(members) < 3:
            raise LayoutError(f"{source}: --head {' '.join(head)} matches {len(members)} markers, at least 3 are needed")
        why = f"given by --head {' '.join(head)}"
    else:
        group = rigid_group(take.positions, take.labels)
        members, why = group.members, group.reason
    is_head = np.zeros(take.n_markers, dtype=bool)
    is_head[members] = True
    if frame is not None and neutral is None:
        neutral = int(frame)
    kw = dict(correspondences=correspondences, off_skin_mm=off_skin_mm, name=name, region=region,
              min_stabilisation=min_stabilisation, is_head=is_head, head_reason=why)
    f0 = int(neutral_frame(_regular(take, is_head))) if take.n_frames > 1 else 0
    if neutral is not None:
        a0 = int(neutral) if np.isscalar(neutral) else int(neutral[0])
        f0 = int(np.clip(np.searchsorted(index, a0), 0, take.n_frames - 1))
    first = _calibrate_at(take, rig, np.array([f0]), **kw) if take.n_frames > 1 else None
    if first is not None and not head:
        kept = set(first.layout.provenance["head"]["markers"])
        moving = is_head & ~np.isin(take.labels, list(kept))
        if moving.any() and len(kept) >= 3:
            # markers rigid in this take but on skin the rig moves (brows the take never raised) are not the
            # head: find the rigid group again without them, so the whole cap comes in
            group = rigid_group(take.positions, take.labels, exclude=moving)
            if len(group.members) >= 3:
                is_head = np.zeros(take.n_markers, dtype=bool)
                is_head[group.members] = True
                kw.update(is_head=is_head, head_reason=group.reason + "; without the markers on skin the rig moves")
                first = _calibrate_at(take, rig, np.array([f0]), **kw)
    if neutral is None:
        rows = neutral_stretch(take, rig, first, is_head) if first is not None else np.array([0])
        how = "auto"
    else:
        a, b = (int(neutral), int(neutral) + 1) if np.isscalar(neutral) else (int(neutral[0]), int(neutral[1]))
        rows = np.flatnonzero((index >= a) & (index < b))
        if b <= a or rows.size == 0:
            raise LayoutError(f"{source}: neutral frames {a}:{b} are outside the take's frames (0..{int(index[-1])})")
        how = "given"
    cal = _calibrate_at(take, rig, rows, **kw)
    cal.frame = int(index[rows[len(rows) // 2]])
    cal.neutral = (int(index[rows[0]]), int(index[rows[-1]]) + 1)
    cal.layout.provenance.update({"frame": cal.frame, "neutral": list(cal.neutral), "neutral_from": how})
    return cal


def _regular(take: MarkerTake, is_head: np.ndarray) -> MarkerTake:
    """The take without the columns seen in fewer than half of the frames (a ghost must not pick the neutral frame)."""
    vis = (~take.missing).mean(0)
    keep = (vis >= 0.5) | is_head
    if keep.sum() < 3:
        return take
    return MarkerTake(take.positions[:, keep], [l for l, k in zip(take.labels, keep) if k], take.rate, dict(take.meta))


#: Length (seconds) of the neutral stretch the automatic calibration looks for.
NEUTRAL_SECONDS = 0.5
#: Points farther than this (metres) from a tracked marker's prediction are not that marker.
TRACK_GATE_M = 8e-3
#: Frames the neutral search tracks at most (evenly spaced).
TRACK_FRAMES = 600
#: Frames where fewer than this share of the markers are tracked are not neutral candidates.
MIN_TRACKED = 0.9
#: Ridge term (relative to the mean diagonal) of the expression fit that scores frames for neutrality.
SCORE_ALPHA = 1e-2


def expression_scores(S: np.ndarray, x0: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Per frame, how much expression head-frame markers ``S`` (n, K, 3) show on a point rig (x0, D).

    The markers are fitted as ``x0 + u D`` (ridge, missing markers left out),
    whatever ``x0`` holds: ``u`` is the expression relative to the reference.
    Every shape is at rest somewhere in a take, so its rest value is its
    2nd percentile over the take; the score is the summed weights above it.
    """
    n, K, _ = S.shape
    L = D.shape[0]
    A = D.reshape(L, -1)
    seen = np.isfinite(S[..., 0])
    Y = np.nan_to_num(S - x0).reshape(n, -1)
    alpha = SCORE_ALPHA * np.trace(A @ A.T) / max(L, 1)
    U = np.full((n, L), np.nan)
    patterns, which = np.unique(seen, axis=0, return_inverse=True)
    for p, pattern in enumerate(patterns):
        rows = np.flatnonzero(which.ravel() == p)
        if pattern.sum() < 3:
            continue
        m = np.repeat(pattern, 3)
        Ap = A[:, m]
        U[rows] = np.linalg.solve(Ap @ Ap.T + alpha * np.eye(L), Ap @ Y[rows][:, m].T).T
    ok = np.isfinite(U).all(1)
    if not ok.any():
        return np.full(n, np.inf)
    rest = np.percentile(U[ok], 2, axis=0)
    score = np.abs(U - rest).sum(1)
    return np.where(ok, score, np.inf)


def _head_frame(take: MarkerTake, ref: np.ndarray, is_head: np.ndarray) -> np.ndarray:
    """Every frame brought onto the head markers' reference positions ``ref`` (robust rigid fit); NaN without a fit."""
    from ..capture.stabilise import stabilise

    cols = np.flatnonzero(is_head)
    if cols.size >= 3:
        st = stabilise(take.positions, np.where(np.isfinite(ref), ref, 0.0), is_head & np.isfinite(ref).all(1),
                       rate=take.rate)
    else:
        st = stabilise(take.positions, np.where(np.isfinite(ref), ref, 0.0), np.isfinite(ref).all(1), rate=take.rate)
    return st.positions


def track(take: MarkerTake, ref: np.ndarray, is_head: np.ndarray, start: int, *,
          gate_m: float = TRACK_GATE_M) -> np.ndarray:
    """Where each reference marker is seen in every frame, whatever the column: (n, K, 3), NaN where not found.

    From frame ``start`` (where ``ref`` (K, 3) was seen) forwards and then
    backwards, each frame's points (every column) are assigned to the
    reference markers moved by the previous frame's head pose
    (``linear_sum_assignment``, squared distances, nothing beyond
    ``gate_m``), the pose is refitted on the assigned head markers (all of
    them when fewer than 3 head markers are assigned) and the assignment
    made again. Columns that change marker mid-take, unlabelled fragments
    and ghosts are so read as the markers they show.
    """
    from ..pose import weighted_kabsch
    from ..capture.labels import assign_markers

    X = take.positions
    n, K = X.shape[0], ref.shape[0]
    out = np.full((n, K, 3), np.nan)
    head = np.asarray(is_head, dtype=bool)

    def step(f: int, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for _ in range(2):
            pred = ref @ R.T + t
            cols = assign_markers(X[f : f + 1], pred[None], gate_m)[0]
            got = cols >= 0
            use = got & head if (got & head).sum() >= 3 else got
            if use.sum() < 3:
                return R, t
            P = np.where(got[:, None], X[f, np.maximum(cols, 0)], np.nan)
            Rn, tn, ok = weighted_kabsch(ref, np.nan_to_num(P)[None], use[None].astype(np.float64))
            if ok[0]:
                R, t = Rn[0], tn[0]
            out[f] = P
        return R, t

    for frames in (range(start, n), range(start - 1, -1, -1)):
        R, t = np.eye(3), np.zeros(3)
        for f in frames:
            R, t = step(f, R, t)
    return out


def neutral_stretch(take: MarkerTake, rig, first: Calibration, is_head: np.ndarray,
                    seconds: float = NEUTRAL_SECONDS) -> np.ndarray:
    """Frames (rows of ``take``) of the stretch whose solved expression is smallest.

    ``first`` is a calibration at any frame: its markers are tracked through
    the take (:func:`track`), every frame brought onto it (head motion
    removed, its similarity applied) and scored by :func:`expression_scores`
    on its layout; the window of ``seconds`` with the smallest mean score
    wins. Frames where fewer than :data:`MIN_TRACKED` of the markers were
    found are not candidates.
    """
    labels = first.layout.labels
    x0, D, skin = marker_rig(first.layout, rig)
    ref = first.similarity.inverse().apply(x0)  # where the first calibration sees them, capture frame
    head = np.isin(labels, first.layout.provenance.get("head", {}).get("markers", []))
    step = max(1, -(-take.n_frames // TRACK_FRAMES))
    rows = np.arange(0, take.n_frames, step)
    part = MarkerTake(take.positions[rows], take.labels, take.rate / step, {})
    T = track(part, ref, head, int(np.argmin(np.abs(rows - first.frame))))
    found = np.isfinite(T[..., 0]).mean(1)
    sub = MarkerTake(T, labels, part.rate, {})
    S = first.similarity.apply(_head_frame(sub, ref, head).reshape(-1, 3)).reshape(rows.size, len(labels), 3)
    S[:, ~skin] = np.nan
    score = expression_scores(S, x0, D)
    score[found < MIN_TRACKED] = np.inf
    w_full = max(1, int(round(seconds * take.rate)))
    w = max(1, int(round(w_full / step)))
    if rows.size <= w:
        return np.arange(take.n_frames)
    finite = np.isfinite(score)
    c = np.concatenate([[0.0], np.cumsum(np.where(finite, score, 0.0))])
    k = np.concatenate([[0], np.cumsum(finite)])
    bad = np.concatenate([[0], np.cumsum(~finite)])
    mean = (c[w:] - c[:-w]) / np.maximum(k[w:] - k[:-w], 1)
    mean = np.where(bad[w:] - bad[:-w] > w // 2, np.inf, mean)
    a = int(rows[int(np.argmin(mean))])
    return np.arange(a, min(a + w_full, take.n_frames))


def _calibrate_at(take: MarkerTake, rig, rows: np.ndarray, *, correspondences: Mapping[str, int] | None,
                  off_skin_mm: float, name: str | None, region: str | None, min_stabilisation: int,
                  is_head: np.ndarray, head_reason: str) -> Calibration:
    """:func:`calibrate` on the frames ``rows`` of the take (their median shape, head motion removed)."""
    from ..layout.geometry import snap

    source = str(take.meta.get("source", "take"))
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0 or rows.min() < 0 or rows.max() >= take.n_frames:
        raise LayoutError(f"{source}: neutral frames outside the take's {take.n_frames} frames")
    X = take.positions[rows]
    if rows.size > 1:
        mid = X[len(rows) // 2]
        seen_mid = np.isfinite(mid).all(1)
        sub = MarkerTake(X, take.labels, take.rate, {})
        ref_mask = is_head & seen_mid if (is_head & seen_mid).sum() >= 3 else seen_mid
        H = _head_frame(sub, np.where(seen_mid[:, None], mid, np.nan), ref_mask)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            Pall = np.nanmedian(H, axis=0)
        seen = np.isfinite(H[..., 0]).mean(0) >= 0.5
    else:
        Pall = X[0]
        seen = np.isfinite(Pall).all(1)
    frame = int(rows[len(rows) // 2])
    if seen.sum() < 3:
        raise LayoutError(f"{source}: frame {frame} sees {int(seen.sum())} markers, calibration needs at least 3")
    labels = [l for l, s in zip(take.labels, seen) if s]
    skipped = [l for l, s in zip(take.labels, seen) if not s]
    P = Pall[seen]
    head = is_head[seen]
    pairs = None
    if correspondences:
        unknown = [k for k in correspondences if k not in take.labels]
        if unknown:
            raise LayoutError(f"{source}: correspondences name markers the take does not have: {unknown[:5]}")
        pairs = {labels.index(k): int(v) for k, v in correspondences.items() if k in labels}
        if len(pairs) < 3:
            raise LayoutError(f"{source}: only {len(pairs)} corresponding markers are seen in frame {frame}, 3 needed")
    # align on the face markers (a cap on the scalp is off the rig's face region), unless the rigid group is
    # most of the markers (a quiet take)
    face = ~head if (~head).sum() >= max(3, len(P) // 2) and not pairs else np.ones(len(P), dtype=bool)
    _check_spread(P[face], rig, region, source)
    fpairs = None
    if pairs:
        rows_face = np.flatnonzero(face)
        fpairs = {int(np.flatnonzero(rows_face == r)[0]): v for r, v in pairs.items() if face[r]}
        if len(fpairs) < 3:
            fpairs = None
    sim, rms = align(P[face], rig, correspondences=fpairs, region=region)
    if not SCALE_RANGE[0] * 1.001 < sim.scale < SCALE_RANGE[1] / 1.001:
        raise LayoutError(
            f"{source}: the markers fit the rig only at the scale limit {sim.scale:.3g} (units wrong, or not a "
            "face capture?); give landmark correspondences"
        )
    if rms * 1e3 > MAX_FIT_RMS_MM:
        raise LayoutError(
            f"{source}: the markers do not fit the rig's skin (trimmed RMS {rms * 1e3:.1f} mm after alignment); "
            "not a face capture, or give landmark correspondences"
        )
    Z = sim.apply(P)
    tri, bary, closest = snap(rig, Z)
    dist = np.linalg.norm(Z - closest, axis=1)
    off = dist > off_skin_mm * 1e-3
    motion = _point_motion(rig, tri, bary)
    found = int(head.sum()) >= 3
    rigid = head & ((motion <= HEAD_SKIN_MOTION_M) | off) if found else off
    if found and rigid.sum() >= 3 and (head & ~rigid).any():
        # rigid in this take, but on skin the rig moves (a lid, a cheekbone): a skin marker, and one to align on
        head = rigid
        head_reason += "; markers on skin that the rig moves were kept as skin markers"
        if (~head).sum() >= max(3, len(P) // 2) and not fpairs:
            sim, rms = align(P[~head], rig, region=region, start=sim)
            Z = sim.apply(P)
            tri, bary, closest = snap(rig, Z)
            dist = np.linalg.norm(Z - closest, axis=1)
            off = dist > off_skin_mm * 1e-3
            motion = _point_motion(rig, tri, bary)
            rigid = head & ((motion <= HEAD_SKIN_MOTION_M) | off)
    dropped = off & ~head & (dist > GHOST_FACTOR * off_skin_mm * 1e-3) if found else np.zeros(len(P), dtype=bool)
    role = np.where(head | rigid, STABILISATION, EXPRESSION).astype(object)
    if not found and rigid.sum() < min_stabilisation:
        order = [i for i in np.argsort(motion) if not off[i] and motion[i] <= QUASI_RIGID_M]
        for i in order[: min_stabilisation - int(rigid.sum())]:
            role[i] = STABILISATION
    offsets: dict[str, list[float]] = {}
    markers = []
    for i, label in enumerate(labels):
        if dropped[i]:
            continue
        vertex = int(rig.triangles[tri[i]][int(np.argmax(bary[i]))])
        if rigid[i]:
            offsets[label] = (Z[i] - closest[i]).tolist()
            note = (f"calibrated: head marker ({dist[i] * 1e3:.1f} mm off the skin), rigid stabilisation marker"
                    if found else f"calibrated: off the skin ({dist[i] * 1e3:.1f} mm), rigid stabilisation marker")
        elif role[i] == STABILISATION:
            what = "head marker on skin that" if found else "on quasi-rigid skin,"
            note = f"calibrated: {what} moves {motion[i] * 1e3:.1f} mm at most, stabilisation marker"
        else:
            note = f"calibrated: {dist[i] * 1e3:.2f} mm from the skin"
        markers.append(Marker(label, int(tri[i]), tuple(bary[i]), vertex, None, str(role[i]), note))
    provenance = {
        "method": "calibrate", "source": source, "rig": rig.name, "frame": frame,
        "alignment": "correspondences" if pairs else "auto", "similarity": sim.to_dict(),
        "capture_up": (sim.rotation.T @ np.array([0.0, 1.0, 0.0])).round(6).tolist(),
        "fit_rms_mm": rms * 1e3, "off_skin_mm": float(off_skin_mm), OFFSETS_KEY: offsets,
        "head": {"markers": [l for l, h in zip(labels, head) if h], "why": head_reason if found else
                 f"no head markers ({head_reason}): markers off the skin, else the least-moving ones"},
    }
    provenance[NEUTRAL_OFFSETS_KEY] = {m.name: (Z[labels.index(m.name)] - closest[labels.index(m.name)]).tolist()
                                       for m in markers if m.name not in offsets}
    left = [l for l, d in zip(labels, dropped) if d]
    if left:
        provenance["left_out"] = left
    if skipped:
        provenance["skipped"] = skipped
    layout = Layout(markers, name or f"{Path(source).stem}-calibrated", provenance)
    return Calibration(layout, sim, frame, {l: float(d * 1e3) for l, d in zip(labels, dist)}, rms * 1e3, skipped,
                       left_out=left)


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
    meta["n_frames_file"] = total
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
