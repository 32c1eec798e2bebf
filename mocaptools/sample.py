"""The project's own small face rig: a parametric head with 24 FACS-like shapes.

The real ICT-FaceKit rigs are 11,248 vertices and live outside the package;
this one is made in memory in a few milliseconds, so the demo, the tests and
a user's first run need no download. It follows the ICT conventions (metres,
y up, the face looking towards +z, the subject's left on +x, 68 Multi-PIE
landmarks in ``landmarks["multipie68"]``, a ``"face"`` region) and is
exactly left/right symmetric: vertex ``v`` and ``mirror_map(rig)[v]`` have
x coordinates of opposite sign and equal y and z.

How it is built: a latitude/longitude grid (denser on the front of the face,
around the eyes and the mouth) on a head-shaped surface of revolution, with
the features (brow ridge, eye sockets and lids, nose, nostril wings, cheeks,
lips, chin) added as smooth bumps along +z. Only the subject's left half is
computed; the right half is its exact mirror. Each shape is a smooth
displacement field with compact support (a Wendland kernel) anchored at the
landmarks; ``*_R`` shapes are the mirror images of ``*_L`` ones.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from .errors import MocapError
from .rig import Rig

#: Bump when the geometry or the shapes change: it is recorded in ``rig.meta``.
SAMPLE_VERSION = 1

#: Shape names, in the ICT rigs' (alphabetical) order.
SHAPE_NAMES = [
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeWide_L", "eyeWide_R", "jawOpen", "mouthClose", "mouthFrown_L", "mouthFrown_R",
    "mouthFunnel", "mouthPucker", "mouthSmile_L", "mouthSmile_R", "noseSneer_L", "noseSneer_R",
]

#: Multi-PIE 68: index of each landmark's mirror partner (the subject's right ↔ left).
LANDMARK_MIRROR = np.array(
    list(range(16, -1, -1))                      # 0..16 jawline
    + list(range(26, 16, -1))                    # 17..26 brows
    + [27, 28, 29, 30, 35, 34, 33, 32, 31]       # nose ridge, nose base
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]  # eyes
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]  # outer lips
    + [64, 63, 62, 61, 60, 67, 66, 65],          # inner lips
    dtype=np.int64,
)

# Target (x, y) positions, metres, of the landmarks on the subject's left
# (x > 0) and on the midline (x = 0); the right ones are their mirrors.
_LANDMARK_XY = {
    8: (0.0, -0.079),
    9: (0.015, -0.076), 10: (0.030, -0.072), 11: (0.044, -0.064), 12: (0.056, -0.050),
    13: (0.064, -0.030), 14: (0.068, -0.010), 15: (0.071, 0.011), 16: (0.073, 0.033),
    22: (0.012, 0.059), 23: (0.024, 0.063), 24: (0.036, 0.064), 25: (0.048, 0.061), 26: (0.057, 0.053),
    27: (0.0, 0.038), 28: (0.0, 0.026), 29: (0.0, 0.015), 30: (0.0, 0.004),
    33: (0.0, -0.012), 34: (0.006, -0.011), 35: (0.013, -0.010),
    42: (0.016, 0.034), 43: (0.025, 0.040), 44: (0.036, 0.040), 45: (0.045, 0.035),
    46: (0.036, 0.030), 47: (0.025, 0.030),
    51: (0.0, -0.024), 52: (0.008, -0.024), 53: (0.017, -0.027), 54: (0.025, -0.034),
    55: (0.018, -0.040), 56: (0.009, -0.043), 57: (0.0, -0.044),
    62: (0.0, -0.031), 63: (0.010, -0.031), 64: (0.021, -0.0335), 65: (0.010, -0.036), 66: (0.0, -0.036),
}


@dataclass(frozen=True)
class _Head:
    """Proportions of the head, metres (perturbed per seed for other 'actors')."""

    y_centre: float = 0.014
    half_height: float = 0.110
    half_width: float = 0.078
    front_depth: float = 0.099
    back_depth: float = 0.098
    jaw_taper: float = 0.30
    brow: float = 0.005
    socket: float = 0.012
    eyeball: float = 0.007
    nose: float = 0.026
    nostril: float = 0.009
    cheek: float = 0.009
    lips: float = 0.006
    chin: float = 0.008


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _wendland(r: np.ndarray) -> np.ndarray:
    """C2 bump with compact support: 1 at r = 0, 0 for r >= 1."""
    r = np.clip(r, 0.0, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


def _gauss(x: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _warp(n: int, lo: float, hi: float, density) -> np.ndarray:
    """``n`` sorted values from ``lo`` to ``hi`` (both included), spaced as 1/density."""
    s = np.linspace(lo, hi, 4097)
    d = density(s)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s))])
    cdf /= cdf[-1]
    out = np.interp(np.linspace(0.0, 1.0, n), cdf, s)
    out[0], out[-1] = lo, hi
    return out


def _grid_size(hint: int) -> tuple[int, int]:
    """(rows, half-columns) giving about ``hint`` vertices."""
    half = max(12, int(round(0.55 * np.sqrt(hint))))
    rows = max(16, int(round((hint - 2) / (2 * half))))
    return rows, half


def _surface(head: _Head, phi: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of the left half (theta in [0, pi]) of the head, (rows, cols, 3), and front weight."""
    s = np.sin(phi)[:, None]
    th = theta[None, :]
    y = head.y_centre + head.half_height * s
    up = s >= 0
    a = np.abs(s)
    # Cross-section half-width and depths: rounder skull on top, a face that
    # stays forward down to the chin and a jaw narrower than the cheekbones.
    width = head.half_width * np.where(up, (1 - a**2.2) ** (1 / 2.2), (1 - a**2.4) ** (1 / 2.4))
    width = width * (1 - head.jaw_taper * _smoothstep(-0.02, -0.09, y))
    front = head.front_depth * np.where(up, (1 - a**2.3) ** (1 / 2.3), (1 - a**4.5) ** (1 / 4.5))
    back = head.back_depth * np.where(up, (1 - a**2.2) ** (1 / 2.2), (1 - a**2.0) ** (1 / 2.0))
    cos_t = np.cos(th)
    depth = back + (front - back) * 0.5 * (1 + cos_t)
    sin_t = np.sin(th)
    sin_t[:, -1] = 0.0  # theta = pi exactly on the midline
    x = width * sin_t
    z = depth * cos_t
    x, y = np.broadcast_arrays(x, y)
    fw = _smoothstep(0.2, 0.65, cos_t) * np.ones_like(y)
    z = z + fw * _features(head, np.abs(x), y)
    return np.stack([x, y, z], axis=-1), fw


def _features(h: _Head, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Facial relief along +z as a function of (|x|, y)."""
    relief = h.brow * _gauss(x, y, 0.0, 0.057, 0.040, 0.007)
    relief -= h.socket * _gauss(x, y, 0.031, 0.036, 0.013, 0.009)
    relief += h.eyeball * _gauss(x, y, 0.030, 0.035, 0.009, 0.0055)
    # Nose: a ridge growing from the bridge to the tip, then a quick drop.
    t = np.clip((0.042 - y) / 0.038, 0.0, 1.0)
    amp = np.where(y >= 0.004, h.nose * t**1.5, h.nose * np.exp(-0.5 * ((y - 0.004) / 0.0065) ** 2))
    sigma = 0.0045 + 0.005 * t
    relief += amp * np.exp(-0.5 * (x / sigma) ** 2)
    relief += h.nostril * _gauss(x, y, 0.0125, -0.006, 0.005, 0.005)
    relief += h.cheek * _gauss(x, y, 0.043, 0.004, 0.016, 0.016)
    relief += h.lips * _gauss(x, y, 0.0, -0.027, 0.017, 0.0035)
    relief += h.lips * _gauss(x, y, 0.0, -0.039, 0.015, 0.004)
    relief -= 0.3 * h.lips * _gauss(x, y, 0.0, -0.0335, 0.022, 0.0012)
    relief += h.chin * _gauss(x, y, 0.0, -0.064, 0.015, 0.009)
    return relief


@dataclass(frozen=True)
class _Grid:
    rows: int
    cols: int
    theta: np.ndarray  # (cols,)
    phi: np.ndarray  # (rows,)

    @property
    def half(self) -> int:
        return self.cols // 2


def _grid(hint: int) -> _Grid:
    rows, half = _grid_size(hint)

    def col_density(t: np.ndarray) -> np.ndarray:
        return 1.0 + 3.5 * np.exp(-((t / 0.95) ** 2))

    def row_density(p: np.ndarray) -> np.ndarray:
        y = 0.014 + 0.110 * np.sin(p)
        face = _smoothstep(-0.095, -0.08, y) * (1 - _smoothstep(0.075, 0.095, y))
        return (
            0.7 + 2.0 * face + 1.2 * np.exp(-(((y - 0.035) / 0.010) ** 2))
            + 2.0 * np.exp(-(((y + 0.033) / 0.011) ** 2))
        )

    half_theta = _warp(half + 1, 0.0, np.pi, col_density)
    theta = np.concatenate([half_theta, -half_theta[-2:0:-1]])
    phi = _warp(rows + 2, -np.pi / 2, np.pi / 2, row_density)[1:-1]
    return _Grid(rows, 2 * half, theta, phi)


def _mirror(rows: int, cols: int) -> np.ndarray:
    """Mirror vertex of each vertex of a rows × cols grid plus its two poles."""
    mj = (cols - np.arange(cols)) % cols
    body = (np.arange(rows)[:, None] * cols + mj[None, :]).ravel()
    n = rows * cols
    return np.concatenate([body, [n, n + 1]]).astype(np.int64)


def mirror_map(rig: Rig) -> np.ndarray:
    """Index of the mirror vertex (x → -x) of each vertex of a sample rig, (n_vertices,).

    Vertices on the midline are their own mirror. Raises :class:`MocapError`
    for a rig not made by :func:`make_sample_rig` (its ``meta["grid"]`` is needed).
    """
    grid = rig.meta.get("grid", (rig.meta.get("extras") or {}).get("grid"))  # in memory, or read from a .glb
    if not isinstance(grid, (list, tuple)) or len(grid) != 2 or int(grid[0]) * int(grid[1]) + 2 != rig.n_vertices:
        raise MocapError(f"mirror_map: rig {rig.name!r} was not made by make_sample_rig")
    return _mirror(int(grid[0]), int(grid[1]))


def _build_mesh(head: _Head, grid: _Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (P, 3), triangles (T, 3) and front weight (P,) of the head."""
    half = grid.half
    left, fw_left = _surface(head, grid.phi, grid.theta[: half + 1])
    pts = np.empty((grid.rows, grid.cols, 3))
    fw = np.empty((grid.rows, grid.cols))
    pts[:, : half + 1] = left
    fw[:, : half + 1] = fw_left
    mirror_cols = grid.cols - np.arange(half + 1, grid.cols)
    pts[:, half + 1 :] = left[:, mirror_cols]
    pts[:, half + 1 :, 0] *= -1.0
    fw[:, half + 1 :] = fw_left[:, mirror_cols]
    bottom = [0.0, head.y_centre - head.half_height, 0.0]
    top = [0.0, head.y_centre + head.half_height, 0.0]
    verts = np.concatenate([pts.reshape(-1, 3), [bottom, top]])
    fw = np.concatenate([fw.ravel(), [0.0, 0.0]])

    R, C = grid.rows, grid.cols
    i, j = np.meshgrid(np.arange(R - 1), np.arange(C), indexing="ij")
    a = i * C + j
    b = i * C + (j + 1) % C
    c = (i + 1) * C + (j + 1) % C
    d = (i + 1) * C + j
    quads = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    jj = np.arange(C)
    nb, nt = R * C, R * C + 1
    bottom_fan = np.stack([np.full(C, nb), (jj + 1) % C, jj], -1)
    top_fan = np.stack([np.full(C, nt), (R - 1) * C + jj, (R - 1) * C + (jj + 1) % C], -1)
    tris = np.concatenate([quads, bottom_fan, top_fan]).astype(np.int64)
    return verts, tris, fw


def _pick_landmarks(verts: np.ndarray, fw: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Vertex ids of the 68 landmarks: nearest unused front vertex to each target, mirrored."""
    xy = verts[:, :2]
    front = fw > 0.0
    mid = front & (verts[:, 0] == 0.0)
    left = front & (verts[:, 0] > 0.0)
    ids = -np.ones(68, dtype=np.int64)
    used: set[int] = set()
    for k in sorted(_LANDMARK_XY, key=lambda k: (_LANDMARK_XY[k][0] != 0.0, k)):
        tx, ty = _LANDMARK_XY[k]
        pool = np.flatnonzero(mid if tx == 0.0 else left)
        d = np.hypot(xy[pool, 0] - tx, xy[pool, 1] - ty)
        for v in pool[np.argsort(d, kind="stable")]:
            if int(v) not in used:
                ids[k] = v
                used.add(int(v))
                break
    for k in range(68):
        if ids[k] < 0:
            ids[k] = mirror[ids[LANDMARK_MIRROR[k]]]
    if len(set(ids.tolist())) != 68:
        raise MocapError("make_sample_rig: mesh too coarse for 68 distinct landmarks; raise n_vertices_hint")
    return ids


def _vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    fn = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    vn = np.zeros_like(verts)
    for c in range(3):
        np.add.at(vn, tris[:, c], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _kernel(
    p: np.ndarray, fw: np.ndarray, centre: np.ndarray, rx: float, ry: float, plateau: float = 0.0
) -> np.ndarray:
    """Compact smooth bump over the front of the face around ``centre`` (x, y).

    It is 1 within ``plateau`` (a fraction of the radii) and 0 beyond the radii.
    """
    r = np.hypot((p[:, 0] - centre[0]) / rx, (p[:, 1] - centre[1]) / ry)
    return _wendland(np.maximum(r - plateau, 0.0) / (1.0 - plateau)) * fw


def _lid_shape(
    verts: np.ndarray, fw: np.ndarray, L: np.ndarray, *, upper: float, upper_fade: float,
    lower: float, lower_fade: float, forward: float,
) -> np.ndarray:
    """Left-eye lid motion: the upper (lower) lid margin moves by ``upper`` (``lower``) lid gaps.

    Inside the opening the offset is linear between the lid curves (landmarks
    42-47); outside it fades to zero over ``upper_fade`` / ``lower_fade``
    metres. The gap is zero at the corners, so the corners do not move.
    """
    x, y = verts[:, 0], verts[:, 1]
    top = L[[42, 43, 44, 45]]
    bottom = L[[42, 47, 46, 45]]
    y_up = np.interp(x, top[:, 0], top[:, 1], left=np.nan, right=np.nan)
    y_lo = np.interp(x, bottom[:, 0], bottom[:, 1], left=np.nan, right=np.nan)
    inside_x = np.isfinite(y_up)
    y_up = np.where(inside_x, y_up, 0.0)
    y_lo = np.where(inside_x, y_lo, 0.0)
    gap = y_up - y_lo
    t = np.clip((y - y_lo) / np.maximum(gap, 1e-9), 0.0, 1.0)
    s_up = np.where(y > y_up, 1.0 - _smoothstep(0.0, upper_fade, y - y_up), t)
    s_lo = np.where(y < y_lo, 1.0 - _smoothstep(0.0, lower_fade, y_lo - y), 1.0 - t)
    s_lo = np.where(y > y_up, 0.0, s_lo)
    s_up = np.where(y < y_lo, 0.0, s_up)
    dy = (upper * s_up + lower * s_lo) * gap * inside_x * fw
    d = np.zeros_like(verts)
    d[:, 1] = dy
    d[:, 2] = forward * dy
    return d


def _shapes(verts: np.ndarray, tris: np.ndarray, fw: np.ndarray, lm: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Deltas (24, P, 3) in :data:`SHAPE_NAMES` order."""
    P = verts.shape[0]
    L = verts[lm]
    x, y = verts[:, 0], verts[:, 1]
    normals = _vertex_normals(verts, tris)
    out: dict[str, np.ndarray] = {}

    def vec(k: np.ndarray, d: tuple[float, float, float]) -> np.ndarray:
        return k[:, None] * np.asarray(d)[None, :]

    # Brows.
    inner = 0.5 * (L[22] + L[23]) + [0, 0.006, 0]
    out["browInnerUp_L"] = vec(_kernel(verts, fw, inner, 0.020, 0.028), (0.0, 0.006, 0.001))
    outer = 0.5 * (L[25] + L[26]) + [0.002, 0.004, 0]
    out["browOuterUp_L"] = vec(_kernel(verts, fw, outer, 0.026, 0.030), (0.001, 0.007, 0.0))
    knit = L[22:25].mean(0)
    out["browDown_L"] = vec(_kernel(verts, fw, knit, 0.032, 0.020), (-0.002, -0.006, 0.0015))

    # Lids: a monotone map of y between the lid curves (no triangle flips).
    out["eyeBlink_L"] = _lid_shape(verts, fw, L, upper=-0.92, upper_fade=0.018, lower=0.04, lower_fade=0.005, forward=-0.2)
    out["eyeWide_L"] = _lid_shape(verts, fw, L, upper=0.35, upper_fade=0.010, lower=-0.08, lower_fade=0.006, forward=0.1)

    # Cheeks and nose.
    sq = L[46:48].mean(0) + [0.004, -0.014, 0]
    out["cheekSquint_L"] = vec(_kernel(verts, fw, sq, 0.020, 0.019), (0.0005, 0.004, 0.0015))
    puff = 0.5 * (L[54] + L[12])
    out["cheekPuff_L"] = 0.008 * _kernel(verts, fw, puff, 0.024, 0.026)[:, None] * normals
    wing = L[35] + [0.002, 0.006, 0]
    out["noseSneer_L"] = vec(_kernel(verts, fw, wing, 0.012, 0.016), (0.001, 0.004, 0.001))

    # Mouth corners.
    out["mouthSmile_L"] = vec(_kernel(verts, fw, L[54], 0.024, 0.022), (0.005, 0.006, -0.002))
    out["mouthFrown_L"] = vec(_kernel(verts, fw, L[54] + [0, -0.004, 0], 0.020, 0.020), (0.0005, -0.006, -0.0005))

    # Lips together.
    mc = L[48:60].mean(0)
    kp = _kernel(verts, fw, mc, 0.032, 0.026, plateau=0.4)
    pucker = np.zeros((P, 3))
    pucker[:, 0] = -0.2 * (x - mc[0]) * kp
    pucker[:, 2] = 0.008 * kp
    out["mouthPucker"] = pucker
    kf = _kernel(verts, fw, mc, 0.030, 0.024, plateau=0.3)
    funnel = np.zeros((P, 3))
    funnel[:, 0] = -0.08 * (x - mc[0]) * kf
    funnel[:, 1] = 0.35 * (y - mc[1]) * kf
    funnel[:, 2] = 0.005 * kf
    out["mouthFunnel"] = funnel

    # Jaw: a rotation about an axis near the ears, on the lower face only.
    y_mouth = 0.5 * (L[62, 1] + L[66, 1])
    ax = np.abs(x) / 0.07
    y_b = y_mouth + 0.03 * ax**2
    w = 0.0022 + 0.012 * ax
    below = _smoothstep(0.0, 1.0, (y_b + w - y) / (2 * w))
    sideways = _smoothstep(0.1, 0.45, np.cos(np.arctan2(x, verts[:, 2])))
    mask = below * sideways * _smoothstep(0.0, 0.05, verts[:, 2])
    pivot = np.array([0.0, 0.025, -0.02])
    angle = 0.20
    rel = verts - pivot
    ca, sa = np.cos(angle), np.sin(angle)
    rot = np.stack([rel[:, 0], ca * rel[:, 1] - sa * rel[:, 2], sa * rel[:, 1] + ca * rel[:, 2]], -1)
    jaw = (rot - rel) * mask[:, None]
    out["jawOpen"] = jaw
    # Corrective: with jawOpen, brings the lower lip back up to the upper one.
    lip = _kernel(verts, fw, [0.0, y_mouth - 0.004], 0.032, 0.014)
    close = -jaw * lip[:, None]
    close += vec(_kernel(verts, fw, [0.0, y_mouth + 0.003], 0.025, 0.006) * (1 - below), (0.0, -0.0015, 0.0))
    out["mouthClose"] = close

    def mirrored(d: np.ndarray) -> np.ndarray:
        m = d[mirror].copy()
        m[:, 0] *= -1.0
        return m

    deltas = np.empty((len(SHAPE_NAMES), P, 3))
    for i, name in enumerate(SHAPE_NAMES):
        if name.endswith("_R"):
            deltas[i] = mirrored(out[name[:-2] + "_L"])
        elif name.endswith("_L"):
            deltas[i] = out[name]
        else:
            deltas[i] = 0.5 * (out[name] + mirrored(out[name]))
    return deltas


def _near_polyline(xy: np.ndarray, pts: np.ndarray, radius: float, closed: bool = False) -> np.ndarray:
    """Boolean mask: points of ``xy`` within ``radius`` of the polyline ``pts`` (2-D)."""
    if closed:
        pts = np.concatenate([pts, pts[:1]])
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(np.einsum("nsk,sk->ns", xy[:, None] - a[None], ab) / np.maximum((ab**2).sum(1), 1e-18), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return (np.linalg.norm(xy[:, None] - proj, axis=-1) <= radius).any(1)


def _on_polyline(verts: np.ndarray, front: np.ndarray, pts: np.ndarray, closed: bool) -> np.ndarray:
    """Ids of the front vertices closest to a densely sampled polyline (2-D)."""
    if closed:
        pts = np.concatenate([pts, pts[:1]])
    samples = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.0005)))
        samples.extend(a + (b - a) * t for t in np.linspace(0, 1, n)[1:])
    samples = np.asarray(samples)
    pool = np.flatnonzero(front)
    d = np.linalg.norm(verts[pool, None, :2] - samples[None], axis=-1)
    return np.unique(pool[d.argmin(0)])


def _symmetric(ids: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    return np.unique(np.concatenate([ids, mirror[ids]]))


def _regions(verts: np.ndarray, fw: np.ndarray, lm: np.ndarray, mirror: np.ndarray) -> dict[str, np.ndarray]:
    """Named vertex sets, all mirror-symmetric."""
    L = verts[lm][:, :2]
    front = fw > 0.0
    xy = np.stack([np.abs(verts[:, 0]), verts[:, 1]], -1)  # fold onto the left half
    x, y = xy[:, 0], xy[:, 1]
    hair_y = 0.097 - 4.0 * x**2
    chin_y = L[8, 1] - 0.006

    def where(mask: np.ndarray) -> np.ndarray:
        return np.flatnonzero(mask & front)

    eye_c = L[42:48].mean(0)
    eye_r = (L[45, 0] - L[42, 0]) / 2 + 0.004, (L[43:45, 1].mean() - L[46:48, 1].mean()) / 2 + 0.005
    jaw_contour = L[8:17]
    regions = {
        "face": where((y <= hair_y) & (y >= chin_y - 0.01)),
        "brows": where(_near_polyline(xy, L[22:27], 0.008)),
        "eyes": where(np.hypot((x - eye_c[0]) / eye_r[0], (y - eye_c[1]) / eye_r[1]) <= 1.0),
        "nose": where(
            (_near_polyline(xy, L[27:31], 0.009) | _near_polyline(xy, L[[30, 33, 34, 35]], 0.005))
            & (y >= L[33, 1] - 0.003)
        ),
        "cheeks": where(np.hypot((x - 0.043) / 0.017, (y - 0.004) / 0.017) <= 1.0),
        "mouth": where(_near_polyline(xy, L[[51, 52, 53, 54, 55, 56, 57]], 0.007)
                       | ((x <= L[54, 0]) & (y <= L[51, 1]) & (y >= L[57, 1]))),
        "jaw": where(_near_polyline(xy, jaw_contour, 0.010)),
        "nostrils": where(np.hypot(x - L[35, 0] + 0.001, y - L[35, 1] - 0.002) <= 0.005),
        "hairline": where((np.abs(y - hair_y) <= 0.003) & (x <= 0.06)),
    }
    regions["eyelid_margin"] = _on_polyline(verts, front, L[42:48], closed=True)
    regions["inner_lips"] = _on_polyline(verts, front, L[60:68], closed=True)
    return {k: _symmetric(v, mirror) for k, v in regions.items()}


def _perturbed(seed: int) -> _Head:
    """Seed 0: the reference head; other seeds: another 'actor', each proportion within ±6 %."""
    base = _Head()
    if seed == 0:
        return base
    rng = np.random.default_rng(seed)
    names = [f.name for f in fields(base) if f.name != "y_centre"]
    scale = 1.0 + np.clip(0.03 * rng.standard_normal(len(names)), -0.06, 0.06)
    return replace(base, **{f: getattr(base, f) * s for f, s in zip(names, scale)})


def make_sample_rig(*, n_vertices_hint: int = 3000, seed: int = 0) -> Rig:
    """The bundled sample face rig (deterministic: same arrays on every call).

    Parameters
    ----------
    n_vertices_hint : int, default=3000
        About how many vertices to make (the grid is rows × columns + 2 poles).
    seed : int, default=0
        0 gives the reference face; another seed gives another "actor": the
        same topology, landmark ids and shape names on slightly different
        proportions (like the ICT actor_A … actor_D).

    Returns
    -------
    Rig
        24 shapes (:data:`SHAPE_NAMES`), ``landmarks["multipie68"]``, regions
        ``face``, ``brows``, ``eyes``, ``nose``, ``cheeks``, ``mouth``, ``jaw``,
        ``eyelid_margin``, ``inner_lips``, ``nostrils``, ``hairline``.
    """
    if int(n_vertices_hint) < 800:
        raise MocapError(f"make_sample_rig: n_vertices_hint must be at least 800, got {n_vertices_hint}")
    if int(seed) < 0:
        raise MocapError(f"make_sample_rig: seed must be a non-negative integer, got {seed}")
    grid = _grid(int(n_vertices_hint))
    mirror = _mirror(grid.rows, grid.cols)
    ref_verts, _, ref_fw = _build_mesh(_Head(), grid)
    lm = _pick_landmarks(ref_verts, ref_fw, mirror)
    verts, tris, fw = _build_mesh(_perturbed(int(seed)), grid)
    deltas = _shapes(verts, tris, fw, lm, mirror)
    regions = _regions(verts, fw, lm, mirror)
    meta = {
        "generator": "mocaptools.sample.make_sample_rig",
        "version": SAMPLE_VERSION,
        "seed": int(seed),
        "n_vertices_hint": int(n_vertices_hint),
        "grid": [grid.rows, grid.cols],
    }
    return Rig(verts, tris, deltas, list(SHAPE_NAMES), {"multipie68": lm}, regions, "sample", meta)


def load_sample_rig() -> Rig:
    """The sample rig as bundled (``samples/sample_rig.glb`` holds the same data)."""
    return make_sample_rig()


# ---------------------------------------------------------------------------
# the sample avatar: the sample head as a game/web avatar would ship it

#: Bump when the avatar's file changes (recorded in its asset extras).
AVATAR_VERSION = 1
#: The teeth's extra target, driven by no curve of the sample's own shapes: it stays at 0 when solved.
AVATAR_VISEME = "viseme_aa"
#: Joint hierarchy (name, world position in metres); the meshes are skinned to the last one.
AVATAR_JOINTS = (("Hips", (0.0, -0.30, -0.02)), ("Neck", (0.0, -0.10, -0.02)), ("Head", (0.0, -0.02, -0.01)))


def avatar_shape_name(name: str) -> str:
    """ARKit camelCase, as avatars spell it: ``eyeBlink_L`` → ``eyeBlinkLeft``."""
    return name[:-2] + ("Left" if name.endswith("_L") else "Right") if name.endswith(("_L", "_R")) else name


def _png(rgb: np.ndarray) -> bytes:
    """A PNG file of an (h, w, 3) uint8 image (deterministic: fixed zlib level, no metadata)."""
    import struct
    import zlib

    h, w, _ = rgb.shape

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    rows = b"".join(b"\0" + rgb[i].astype(np.uint8).tobytes() for i in range(h))
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows, 9)) + chunk(b"IEND", b"")


def _skin_texture(size: int = 32) -> bytes:
    """A small skin-coloured texture with a faint grid (it shows the UVs)."""
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    shade = 1.0 - 0.08 * (((i // 4) + (j // 4)) % 2)
    base = np.array([224.0, 172.0, 140.0])
    return _png(np.clip(base[None, None] * shade[..., None], 0, 255).astype(np.uint8))


def _jaw_rotation(points: np.ndarray) -> np.ndarray:
    """Offsets of points turned like the sample's ``jawOpen`` (0.2 rad about the axis near the ears)."""
    pivot = np.array([0.0, 0.025, -0.02])
    rel = points - pivot
    ca, sa = np.cos(0.20), np.sin(0.20)
    rot = np.stack([rel[:, 0], ca * rel[:, 1] - sa * rel[:, 2], sa * rel[:, 1] + ca * rel[:, 2]], -1)
    return rot - rel


def _avatar_parts(rig: Rig) -> list[dict]:
    """The head, eyes and teeth meshes: positions, triangles, deltas per target name, material."""
    import trimesh

    names = [avatar_shape_name(n) for n in rig.shape_names]
    L = rig.neutral[rig.landmarks["multipie68"]]
    head = {"name": "Head", "positions": rig.neutral, "triangles": rig.triangles, "material": 0,
            "targets": dict(zip(names, rig.deltas)), "uv": True}
    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.012)
    eye_pos, eye_tri, eye_moves = [], [], {n: [] for n in names}
    for k, (lo, side) in enumerate(((36, "Right"), (42, "Left"))):
        centre = L[lo : lo + 6].mean(0) - [0.0, 0.0, 0.011]
        eye_tri.append(np.asarray(ball.faces) + k * len(ball.vertices))
        eye_pos.append(np.asarray(ball.vertices) + centre)
        for n in names:  # eyeWide pushes the eyeball 1 mm forward (the only motion of the eyes)
            d = np.zeros((len(ball.vertices), 3))
            if n == f"eyeWide{side}":
                d[:, 2] = 0.001
            eye_moves[n].append(d)
    eyes = {"name": "Eyes", "positions": np.concatenate(eye_pos), "triangles": np.concatenate(eye_tri),
            "material": 1, "targets": {n: np.concatenate(v) for n, v in eye_moves.items()}, "uv": False}
    mouth_y = 0.5 * (L[62, 1] + L[66, 1])
    box = trimesh.creation.box(extents=(0.036, 0.008, 0.008))
    upper = np.asarray(box.vertices) + [0.0, mouth_y + 0.005, L[62, 2] - 0.012]
    lower = np.asarray(box.vertices) + [0.0, mouth_y - 0.005, L[66, 2] - 0.013]
    tri = np.asarray(box.faces)
    teeth_pos = np.concatenate([upper, lower])
    jaw = np.concatenate([np.zeros_like(upper), _jaw_rotation(lower)])
    teeth_targets = {n: (jaw if n == "jawOpen" else np.zeros_like(teeth_pos)) for n in names}
    teeth_targets[AVATAR_VISEME] = 0.6 * jaw
    teeth = {"name": "Teeth", "positions": teeth_pos, "triangles": np.concatenate([tri, tri + len(upper)]),
             "material": 2, "targets": teeth_targets, "uv": False}
    return [head, eyes, teeth]


def write_sample_avatar(path) -> "Path":
    """Write the sample avatar: the sample head, eyes and teeth sharing ARKit-named targets, skinned, textured.

    What a game or web avatar looks like to mocaptools: three meshes (the
    2-eyeball mesh has as many targets as the head, the teeth one more,
    ``viseme_aa``), camelCase ARKit names (``eyeBlinkLeft``), skinned to a
    ``Hips`` → ``Neck`` → ``Head`` skeleton, a PNG skin texture, and no
    landmarks or regions. Deterministic: same bytes on every call.
    """
    from pathlib import Path

    from .io.gltf.write import _Blob, _write_document  # the glTF container writer

    path = Path(path)
    rig = make_sample_rig()
    blob = _Blob()
    doc: dict = {"asset": {"version": "2.0", "generator": "mocaptools.sample.write_sample_avatar",
                           "extras": {"avatar_version": AVATAR_VERSION}},
                 "scene": 0, "bufferViews": blob.views, "accessors": blob.accessors}
    nodes: list[dict] = []
    world = []
    for k, (name, pos) in enumerate(AVATAR_JOINTS):
        parent = np.asarray(AVATAR_JOINTS[k - 1][1]) if k else np.zeros(3)
        nodes.append({"name": name, "translation": (np.asarray(pos) - parent).tolist()})
        if k + 1 < len(AVATAR_JOINTS):
            nodes[-1]["children"] = [k + 1]
        world.append(np.asarray(pos, dtype=np.float64))
    ibm = np.stack([np.eye(4) for _ in world])
    for m, p in zip(ibm, world):
        m[:3, 3] = -p
    ibm_acc = blob.add(ibm.transpose(0, 2, 1).reshape(len(world), 16).astype(np.float32), "MAT4", bounds=False)
    doc["skins"] = [{"name": "Armature", "joints": list(range(len(AVATAR_JOINTS))), "skeleton": 0,
                     "inverseBindMatrices": ibm_acc}]
    meshes = []
    for part in _avatar_parts(rig):
        P = part["positions"].astype(np.float32)
        n = len(P)
        attributes = {"POSITION": blob.add(P, "VEC3", target=34962)}
        if part["uv"]:
            Q = P.astype(np.float64)  # numpy's float32 arctan2 rounds differently from one release to the next
            uv = np.stack([0.5 + np.arctan2(Q[:, 0], Q[:, 2]) / (2 * np.pi), 0.5 - Q[:, 1] / 0.25], 1)
            attributes["TEXCOORD_0"] = blob.add(uv.astype(np.float32), "VEC2", target=34962, bounds=False)
        joints = np.zeros((n, 4), dtype=np.uint8)
        joints[:, 0] = len(AVATAR_JOINTS) - 1
        weights = np.zeros((n, 4), dtype=np.float32)
        weights[:, 0] = 1.0
        attributes["JOINTS_0"] = _joints_accessor(blob, joints)
        attributes["WEIGHTS_0"] = blob.add(weights, "VEC4", target=34962, bounds=False)
        names = list(part["targets"])
        targets = [{"POSITION": _sparse_accessor(blob, part["targets"][t].astype(np.float32))} for t in names]
        indices = blob.add(part["triangles"].astype(np.uint32).ravel(), "SCALAR", target=34963, bounds=False)
        meshes.append({"name": part["name"], "primitives": [{"attributes": attributes, "indices": indices, "mode": 4,
                                                             "material": part["material"], "targets": targets}],
                       "weights": [0.0] * len(names), "extras": {"targetNames": names}})
        nodes.append({"name": part["name"], "mesh": len(meshes) - 1, "skin": 0})
    png = _skin_texture()
    view = len(blob.views)
    blob.raw(png)
    import pygltflib

    blob.views.append(pygltflib.BufferView(buffer=0, byteOffset=blob.size - len(png) - (-len(png) % 4),
                                           byteLength=len(png)))
    doc.update({
        "nodes": nodes, "meshes": meshes,
        "scenes": [{"name": "Avatar", "nodes": [0] + list(range(len(AVATAR_JOINTS), len(nodes)))}],
        "images": [{"name": "skin", "bufferView": view, "mimeType": "image/png"}],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}],
        "textures": [{"sampler": 0, "source": 0}],
        "materials": [
            {"name": "Skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                      "roughnessFactor": 0.6}},
            {"name": "Eye", "pbrMetallicRoughness": {"baseColorFactor": [0.95, 0.95, 0.95, 1.0],
                                                     "metallicFactor": 0.0, "roughnessFactor": 0.1}},
            {"name": "Teeth", "pbrMetallicRoughness": {"baseColorFactor": [0.93, 0.9, 0.82, 1.0],
                                                       "metallicFactor": 0.0, "roughnessFactor": 0.4}},
        ],
    })
    doc["bufferViews"] = [_plain(v) for v in blob.views]
    doc["accessors"] = [_plain(a) for a in blob.accessors]
    return _write_document(doc, blob, path)


def _sparse_accessor(blob, deltas: np.ndarray) -> int:
    """A morph target as a sparse accessor over zeros: only the vertices it moves are stored."""
    import pygltflib

    moved = np.flatnonzero(np.any(deltas != 0, axis=1)).astype(np.uint32)
    acc = pygltflib.Accessor(componentType=pygltflib.FLOAT, count=len(deltas), type="VEC3",
                             min=[float(v) for v in deltas.min(0)], max=[float(v) for v in deltas.max(0)])
    acc.bufferView = acc.byteOffset = None
    if moved.size:
        index_view = len(blob.views)
        blob.raw(moved.tobytes())
        blob.views.append(pygltflib.BufferView(buffer=0, byteOffset=blob.size - moved.nbytes, byteLength=moved.nbytes))
        values = np.ascontiguousarray(deltas[moved])
        blob.raw(values.tobytes())
        blob.views.append(pygltflib.BufferView(buffer=0, byteOffset=blob.size - values.nbytes, byteLength=values.nbytes))
        acc.sparse = pygltflib.Sparse(count=int(moved.size),
                                      indices=pygltflib.AccessorSparseIndices(bufferView=index_view,
                                                                      componentType=pygltflib.UNSIGNED_INT),
                                      values=pygltflib.AccessorSparseValues(bufferView=index_view + 1))
    blob.accessors.append(acc)
    return len(blob.accessors) - 1


def _joints_accessor(blob, joints: np.ndarray) -> int:
    """JOINTS_0 as unsigned bytes (the blob writes float32 and uint32 only)."""
    import pygltflib

    blob.raw(joints.tobytes())
    size = joints.nbytes + (-joints.nbytes % 4)
    blob.views.append(pygltflib.BufferView(buffer=0, byteOffset=blob.size - size, byteLength=joints.nbytes,
                                           byteStride=4, target=34962))
    blob.accessors.append(pygltflib.Accessor(bufferView=len(blob.views) - 1, byteOffset=0,
                                             componentType=pygltflib.UNSIGNED_BYTE, count=len(joints), type="VEC4"))
    return len(blob.accessors) - 1


def _plain(obj) -> dict:
    """A pygltflib object as the JSON dict it stands for (no None, no empty extras)."""
    import json

    return {k: v for k, v in json.loads(obj.to_json()).items() if v is not None and v != {} and v != []}
