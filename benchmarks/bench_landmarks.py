"""Landmarks carried over from the sample rig onto the ICT rigs, against their own 68 landmarks.

For ICT generic and actor_A … actor_D (landmarks removed before the
transfer): mean and largest landmark error in mm, all 68 and without the
jaw contour (0-16), then per group (mean / max: the jaw contour's side 0-3
and 13-16, its lower part 4-12, brows, nose, eyes, outer and inner lips),
the registration's fit and time, and the jaw contour per landmark with how
far the rig's own landmark skin turns from the view there (near 90°, on the
outline, a point's depth is poorly fixed by where it is seen). Then, on a
landmark-free actor_A, how far each empirical layout lands from the same
layout placed with actor_A's own landmarks (mm per marker, over the
markers of the same name: a MAN set is pruned on each rig, a few differ). The baseline
in the same run is the similarity alignment alone (no ICP, no non-rigid
step): what the registration adds. Last, the same transfer as a user gets it:
``mocaptools rig landmarks`` on each rig written as a landmark-free ``.glb``.
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ict_rig
from mocaptools.landmarks import LANDMARKS, transfer_landmarks, with_landmarks
from mocaptools.layout import empirical

RIGS = ("generic", "actor_A", "actor_B", "actor_C", "actor_D")
GROUPS = {
    "jaw side": np.r_[0:4, 13:17], "jaw low": np.arange(4, 13), "brows": np.arange(17, 27),
    "nose": np.arange(27, 36), "eyes": np.arange(36, 48), "outer lips": np.arange(48, 60),
    "inner lips": np.arange(60, 68),
}


def _similarity_only(rig) -> np.ndarray:
    """Landmark ids from the first step alone: the template's landmarks after the similarity, snapped."""
    import trimesh

    from mocaptools.landmarks import _nearest_vertices, _similarity
    from mocaptools.sample import make_sample_rig

    template = make_sample_rig()
    T0, _ = _similarity(template, rig)
    points = trimesh.transform_points(template.landmark_positions(), T0)
    return _nearest_vertices(rig.neutral, rig.triangles, rig.trimesh(), points)


def _view_angles(rig, ids: np.ndarray) -> np.ndarray:
    """How far the skin at ``ids`` turns from the template's view axis after the similarity (degrees; 90: the
    outline seen from the front): the nearer 90°, the less a point's (x, y) on the contour fixes its depth."""
    import trimesh

    from mocaptools.landmarks import _Front, _similarity
    from mocaptools.sample import make_sample_rig

    T0, _ = _similarity(make_sample_rig(), rig)
    mesh = trimesh.Trimesh(trimesh.transform_points(rig.neutral, np.linalg.inv(T0)), rig.triangles, process=False)
    cos = mesh.vertex_normals[ids, 2] * _Front.of(mesh).facing
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def main() -> None:
    for name in RIGS:
        rig = ict_rig(name)
        if rig is None:
            print("ICT rigs not found in ../shared/data: nothing to measure")
            return
        truth = rig.landmarks.pop(LANDMARKS)
        t0 = time.perf_counter()
        t = transfer_landmarks(rig)
        seconds = time.perf_counter() - t0
        err = np.linalg.norm(rig.neutral[t.landmarks] - rig.neutral[truth], axis=1) * 1e3
        base = np.linalg.norm(rig.neutral[_similarity_only(rig)] - rig.neutral[truth], axis=1) * 1e3
        print(f"{name:8s} all 68: mean {err.mean():5.2f} max {err.max():5.2f} mm | 17-67: mean {err[17:].mean():5.2f} "
              f"max {err[17:].max():5.2f} mm | jaw 0-16 mean {err[:17].mean():5.2f} | similarity only: mean "
              f"{base.mean():5.2f} ({base.mean() / err.mean():.2f}x) | fit {t.fit_mm:.2f} mm, {seconds:.1f} s")
        print("         " + " | ".join(f"{g} {err[i].mean():4.1f} / {err[i].max():4.1f}" for g, i in GROUPS.items()))
        print("         jaw contour 0-16, mm:      " + " ".join(f"{e:4.1f}" for e in err[:17]))
        print("         its own skin's angle to the view, °: " + " ".join(f"{a:2.0f}" for a in _view_angles(rig, truth[:17])))
    rig, bare = ict_rig("actor_A"), ict_rig("actor_A")
    bare.landmarks.clear()
    bare.regions.clear()
    with_landmarks(bare)
    print("actor_A without landmarks, empirical layouts vs those from its own landmarks (mm per marker):")
    for name in empirical.names():
        a, b = empirical.place(name, rig), empirical.place(name, bare)
        pa, pb = dict(zip(a.labels, a.positions(rig))), dict(zip(b.labels, b.positions(bare)))
        d = np.array([np.linalg.norm(pa[k] - pb[k]) for k in sorted(set(pa) & set(pb))]) * 1e3
        print(f"  {name:18s} {len(d):3d} of {len(pa):2d} markers in both: mean {d.mean():5.2f} max {d.max():5.2f}")

    _through_the_cli()


def _through_the_cli() -> None:
    """``mocaptools rig landmarks BARE.glb -o OUT.glb`` (default options) against the rig's own landmarks."""
    from mocaptools.io import read_rig, write_rig

    print("through the CLI (`mocaptools rig landmarks` on a landmark-free .glb):")
    with tempfile.TemporaryDirectory() as tmp:
        for name in RIGS:
            rig = ict_rig(name)
            truth = rig.landmark_positions()
            rig.landmarks.clear()
            rig.regions.clear()
            bare, out = Path(tmp) / f"bare_{name}.glb", Path(tmp) / f"lm_{name}.glb"
            write_rig(rig, bare)
            t0 = time.perf_counter()
            subprocess.run(["mocaptools", "rig", "landmarks", str(bare), "-o", str(out)], check=True, capture_output=True)
            err = np.linalg.norm(read_rig(out).landmark_positions() - truth, axis=1) * 1e3
            print(f"  {name:8s} all 68: mean {err.mean():5.2f} max {err.max():5.2f} mm | 17-67: mean "
                  f"{err[17:].mean():5.2f} mm | {time.perf_counter() - t0:.1f} s (process)")


if __name__ == "__main__":
    main()
