"""Cues for carrying the sample rig's landmarks onto a rig, measured against ICT's own 68 (none adopted).

Each section is a variant of :func:`mocaptools.landmarks.transfer_landmarks`
run on ICT generic and actor_A … actor_D with their landmarks removed,
error against their own landmarks in mm (all 68 mean / max, then per
group), beside the transfer as shipped in the same run:

1. **motion descriptor**: per vertex, how far each shape both rigs share
   (names through :mod:`mocaptools.names`) moves it, over that shape's
   largest motion. Per landmark group: on how many landmarks the descriptor
   at the rig's true landmark is nearer the template landmark's than at the
   transferred one (above chance: the cue points the right way);
2. **per-landmark motion refinement** of the landmarks the registration
   places (brows, nose, outer lips): each goes to the rig vertex within
   ``rho`` of it minimising ``lam·|descriptor gap|² + |offset|²/rho²``;
3. **joint-space correspondences**: mutual nearest neighbours between the
   ICP-aligned template face and the rig in (position, ``w``·descriptor),
   on moving skin, every third one, as ``source_landmarks`` /
   ``target_positions`` of ``nricp_amberg``;
4. **brows at the brow shapes' largest motion**: each brow landmark moved,
   along the vertical at its x, to where the rig's brow-raising shapes move
   the skin most (over their own maxima);
5. **lower jaw contour by how far the skin faces down**: along the vertical
   at each landmark's frontal x, the first front-most point going down whose
   normal points as far below the horizontal as the template's own skin at
   that landmark (self-consistent on the sample);
6. **where the transferred landmarks sit**: mean offset (lateral, up,
   forward, template frame) over the five rigs, per landmark 17-67;
7. **the jaw contour's side at the registration's depth**: the outline
   rule's (x, y), at the rig vertex within 2.5 mm of it (seen from the
   front) whose depth is nearest the registered template point's, or the
   mean of that depth and the outline's.
"""

from __future__ import annotations

import copy
from contextlib import contextmanager
from unittest import mock

import numpy as np
import trimesh
import trimesh.registration
from scipy.spatial import cKDTree

import mocaptools.landmarks as L
from _common import ict_rig
from mocaptools.sample import make_sample_rig

RIGS = ("generic", "actor_A", "actor_B", "actor_C", "actor_D")
GROUPS = {
    "jaw side": np.r_[0:4, 13:17], "jaw low": np.arange(4, 13), "brows": np.arange(17, 27),
    "nose": np.arange(27, 36), "eyes": np.arange(36, 48), "outer lips": np.arange(48, 60),
    "inner lips": np.arange(60, 68),
}
#: Landmarks the registration places (the others come from view rules: the contour, the openings).
REGISTERED = np.r_[17:36, 48:60]


def descriptor(rig, shapes: list[int]) -> np.ndarray:
    """(vertices, shapes): each shape's motion at each vertex over that shape's largest."""
    m = np.linalg.norm(rig.deltas[shapes].astype(np.float64), axis=2)
    return (m / m.max(1, keepdims=True)).T


def _line(name: str, err: np.ndarray, base: np.ndarray | None = None) -> str:
    was = "" if base is None else f" (as shipped {base.mean():4.2f} / {base.max():5.2f})"
    return (f"  {name:8s} all 68 {err.mean():4.2f} / {err.max():5.2f}{was} | "
            + " | ".join(f"{g} {err[i].mean():3.1f}/{err[i].max():4.1f}" for g, i in GROUPS.items()))


@contextmanager
def _patched(target: str, fn):
    with mock.patch(target, fn):
        yield


def main() -> None:
    template = make_sample_rig()
    rigs = {n: ict_rig(n) for n in RIGS}
    if any(r is None for r in rigs.values()):
        print("ICT rigs not found in ../shared/data: nothing to measure")
        return
    truth = {n: r.landmarks.pop(L.LANDMARKS) for n, r in rigs.items()}

    def transfer(name: str) -> np.ndarray:
        return L.transfer_landmarks(copy.deepcopy(rigs[name]), template).landmarks

    def error(name: str, ids: np.ndarray) -> np.ndarray:
        r = rigs[name]
        return np.linalg.norm(r.neutral[ids] - r.neutral[truth[name]], axis=1) * 1e3

    shipped = {n: transfer(n) for n in RIGS}
    base = {n: error(n, shipped[n]) for n in RIGS}
    print("as shipped:")
    for n in RIGS:
        print(_line(n, base[n]))

    desc = {}
    print("1. motion descriptor nearer the template's at the true landmark than at the transferred one "
          "(landmarks of the group; of those off by over 3 mm):")
    for n in RIGS:
        pairs = L._shared_shapes(template, rigs[n])
        Dt = descriptor(template, [p[0] for p in pairs])
        Dr = descriptor(rigs[n], [p[1] for p in pairs])
        desc[n] = (Dt, Dr)
        want = Dt[template.landmarks[L.LANDMARKS]]
        at_truth = np.linalg.norm(Dr[truth[n]] - want, axis=1)
        at_ours = np.linalg.norm(Dr[shipped[n]] - want, axis=1)
        closer, off = at_truth < at_ours, base[n] > 3.0
        print(f"  {n:8s} {len(pairs)} shapes | " + " | ".join(
            f"{g} {closer[i].sum()}/{i.size} ({(closer & off)[i].sum()}/{off[i].sum()})" for g, i in GROUPS.items()))

    for rho_mm, lam in ((6.0, 1.0), (6.0, 10.0), (10.0, 10.0)):
        print(f"2. per-landmark motion refinement of 17-35, 48-59, rho {rho_mm:g} mm, lam {lam:g}:")
        for n in RIGS:
            Dt, Dr = desc[n]
            want = Dt[template.landmarks[L.LANDMARKS]]
            T0, _ = L._similarity(template, rigs[n])
            P = trimesh.transform_points(rigs[n].neutral, np.linalg.inv(T0))
            tree, ids, rho = cKDTree(P), shipped[n].copy(), rho_mm * 1e-3
            for k in REGISTERED:
                p0 = P[shipped[n][k]]
                cand = np.array(tree.query_ball_point(p0, rho))
                cost = lam * ((Dr[cand] - want[k]) ** 2).sum(1) + ((P[cand] - p0) ** 2).sum(1) / rho**2
                ids[k] = cand[cost.argmin()]
            print(_line(n, error(n, ids), base[n]))

    real_nricp = trimesh.registration.nricp_amberg
    for w in (0.01, 0.03):
        print(f"3. joint-space correspondences as nricp_amberg landmarks, w {w:g} m per unit of descriptor:")
        for n in RIGS:
            Dt, Dr = desc[n]
            Dt = Dt[template.regions["face"]]

            def guided(source, target, **kw):
                Ps, Pt = np.asarray(source.vertices), np.asarray(target.vertices)
                Fs, Ft = np.c_[Ps, w * Dt], np.c_[Pt, w * Dr]
                _, j = cKDTree(Ft).query(Fs)
                _, back = cKDTree(Fs).query(Ft[j])
                idx = np.flatnonzero((back == np.arange(len(Ps))) & (np.linalg.norm(Dt, axis=1) > 0.1))[::3]
                return real_nricp(source, target, source_landmarks=idx, target_positions=Pt[j[idx]], **kw)

            with _patched("trimesh.registration.nricp_amberg", guided):
                print(_line(n, error(n, transfer(n)), base[n]))

    print("4. brow landmarks at the largest motion of the rig's brow-raising shapes along the vertical:")
    for n in RIGS:
        r = rigs[n]
        up = [i for i, s in enumerate(r.shape_names) if s.lower().startswith("brow") and "down" not in s.lower()]
        M = descriptor(r, up).max(1)
        T0, _ = L._similarity(template, r)
        P = trimesh.transform_points(r.neutral, np.linalg.inv(T0))
        ids = shipped[n].copy()
        for k in GROUPS["brows"]:
            p = P[ids[k]]
            sel = np.flatnonzero((np.abs(P[:, 0] - p[0]) < 0.003) & (np.abs(P[:, 1] - p[1]) < 0.015) & (P[:, 2] > p[2] - 0.01))
            ids[k] = sel[M[sel].argmax()]
        print(_line(n, error(n, ids), base[n]))

    faces = trimesh.Trimesh(template.neutral, template.triangles, process=False)
    normals = faces.vertex_normals[template.landmarks[L.LANDMARKS]] * L._Front.of(faces).facing
    down = np.arcsin(np.clip(-normals[:, 1], -1.0, 1.0))
    print("   the template's own skin at 4-12, degrees below the horizontal: "
          + " ".join(f"{a:2.0f}" for a in np.degrees(down[4:13])))
    real_outline = L._outline
    for ids_set in (np.arange(4, 13), np.arange(6, 11), np.array([8])):
        print(f"5. lower contour {ids_set.tolist()} along the vertical, where the skin faces down as the template's:")

        def outline(front, points, ids_set=ids_set):
            out = real_outline(front, points)
            mesh = front.mesh
            for k in ids_set:
                ys = np.arange(out[k, 1] + 0.015, out[k, 1] - 0.030, -L.RAY_STEP_M)
                origins = np.c_[np.full(len(ys), out[k, 0]), ys, np.full(len(ys), mesh.vertices[:, 2].max() + 1.0)]
                hits, rays, tris = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(ys), 1)))
                Z, N = np.full(len(ys), -np.inf), np.full((len(ys), 3), np.nan)
                np.maximum.at(Z, rays, hits[:, 2])
                first = np.flatnonzero(hits[:, 2] >= Z[rays])
                N[rays[first]] = mesh.face_normals[tris[first]] * front.facing
                with np.errstate(invalid="ignore"):
                    j = np.flatnonzero(np.isfinite(Z) & (N[:, 2] > 0) & (np.arcsin(np.clip(-N[:, 1], -1, 1)) >= down[k]))
                if j.size:
                    out[k] = [out[k, 0], ys[j[0]], Z[j[0]]]
            return out

        with _patched("mocaptools.landmarks._outline", outline):
            for n in RIGS:
                print(_line(n, error(n, transfer(n)), base[n]))

    print("6. transferred minus true landmark, template frame, mean over the five rigs (mm: lateral, up, forward):")
    offsets = []
    for n in RIGS:
        T0, _ = L._similarity(template, rigs[n])
        P = trimesh.transform_points(rigs[n].neutral, np.linalg.inv(T0))
        d = (P[shipped[n]] - P[truth[n]]) * 1e3
        d[:, 0] *= np.where(np.abs(P[truth[n], 0]) > 0.003, np.sign(P[truth[n], 0]), 0.0)
        offsets.append(d)
    mean = np.mean(offsets, axis=0)
    for g, i in GROUPS.items():
        if i[0] >= 17:
            print(f"  {g:10s} " + " ".join(f"{k}:{mean[k, 0]:+.1f},{mean[k, 1]:+.1f},{mean[k, 2]:+.1f}" for k in i))

    print("7. the jaw contour's side at the outline's (x, y), depth from the registration (or halfway):")
    for halfway in (False, True):
        def side(front, points, halfway=halfway):
            out = real_outline(front, points)
            V = np.asarray(front.mesh.vertices)
            for k in L.SIDE_LANDMARKS:
                near = np.flatnonzero(np.hypot(V[:, 0] - out[k, 0], V[:, 1] - out[k, 1]) < 0.0025)
                if near.size and not np.allclose(out[k], points[k]):
                    z = 0.5 * (points[k, 2] + out[k, 2]) if halfway else points[k, 2]
                    out[k] = V[near[np.abs(V[near, 2] - z).argmin()]]
            return out

        print("   halfway between the two depths:" if halfway else "   the registration's depth:")
        with _patched("mocaptools.landmarks._outline", side):
            for n in RIGS:
                print(_line(n, error(n, transfer(n)), base[n]))


if __name__ == "__main__":
    main()
