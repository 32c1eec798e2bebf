"""Write the Blender add-on tests' input files with mocaptools (run by the MAIN environment).

The add-on tests run under bpy, whose numpy 1.x cannot import mocaptools, so
the files they import and the values they expect are made here, with the
real writers: a sample rig glTF, curves glTFs at 30 and 29.97 fps, a layout
JSON, a placement template JSON (layout + neutral positions in mm) and a
take on the sample avatar (three meshes, skinned, textured).
``expected.json`` holds what the files should turn into inside Blender.

Usage: ``python plugins/blender/tests/make_fixtures.py OUT_DIR``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from mocaptools.curves import Curves
from mocaptools.io import read_rig, write_curves, write_rig
from mocaptools.layout import Layout, Marker, vertex_markers, vertex_triangles
from mocaptools.sample import make_sample_rig, write_sample_avatar

SEED = 7
SECONDS = 2.0
FOLLOW_SHAPE = "jawOpen"


def _curves(rig, fps: float, rng: np.random.Generator) -> Curves:
    """A smooth random take of ``SECONDS`` at ``fps``, weights in [0, 1]."""
    n = int(round(SECONDS * fps))
    t = np.arange(n)[:, None] / fps
    freq = rng.uniform(0.3, 2.0, rig.n_shapes)
    phase = rng.uniform(0, 2 * np.pi, rig.n_shapes)
    return Curves(0.5 + 0.5 * np.sin(2 * np.pi * freq * t + phase), list(rig.shape_names), fps)


def _template_layout(rig) -> Layout:
    """Markers where ``FOLLOW_SHAPE`` moves the skin: two on vertices, two inside triangles."""
    moving = np.linalg.norm(rig.deltas[rig.shape_names.index(FOLLOW_SHAPE)], axis=1)
    order = np.argsort(-moving, kind="stable")
    chosen = [int(order[0])]
    for v in order[1:]:
        if np.linalg.norm(rig.neutral[v] - rig.neutral[chosen], axis=1).min() > 0.01:
            chosen.append(int(v))
        if len(chosen) == 4:
            break
    tri_of, _ = vertex_triangles(rig)
    markers = vertex_markers(rig, np.array(chosen[:2]), prefix="V").markers
    markers += [Marker(f"T{i + 1:02d}", int(tri_of[v]), (0.2, 0.3, 0.5), v) for i, v in enumerate(chosen[2:])]
    return Layout(markers, "fixture template", {"method": "fixture", "rig": rig.name})


def make(out: str | Path) -> Path:
    """Write every fixture into ``out`` (created) and return the path of ``expected.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    rig = make_sample_rig(n_vertices_hint=1000)
    write_rig(rig, out / "rig.glb")
    expected: dict = {"rig": "rig.glb", "rig_name": rig.name, "shape_names": list(rig.shape_names), "curves": []}
    for fps, name in ((30.0, "curves_30.glb"), (29.97, "curves_2997.glb")):
        curves = _curves(rig, fps, rng)
        write_curves(curves, out / name, rig=rig)
        expected["curves"].append({"file": name, "fps": fps, "frames": curves.n_frames,
                                   "weights": curves.weights.astype(np.float32).tolist()})

    plain = vertex_markers(rig, np.array([0, rig.n_vertices // 3, rig.n_vertices // 2]), name="plain")
    plain.save(out / "layout.json")
    expected["layout"] = {"file": "layout.json", "positions_m": dict(zip(plain.labels, plain.positions(rig).tolist()))}

    layout = _template_layout(rig)
    neutral = layout.positions(rig)
    data = layout.to_dict()
    for m, p in zip(data["markers"], neutral):
        m["position_mm"] = (p * 1e3).tolist()
    (out / "template").mkdir(exist_ok=True)
    (out / "template" / "template.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    weights = np.zeros((1, rig.n_shapes))
    weights[0, rig.shape_names.index(FOLLOW_SHAPE)] = 1.0
    moved = layout.tracks(rig, weights)[0]
    expected["template"] = {
        "folder": "template",
        "positions_m": dict(zip(layout.labels, neutral.tolist())),
        "follow_shape": FOLLOW_SHAPE,
        "moved_m": dict(zip(layout.labels, moved.tolist())),
        "on_vertex": [m.name for m in layout.markers if max(m.bary) == 1.0],
    }
    # a whole avatar (head, eyes, teeth sharing targets; skinned; textured) animated by a take
    avatar = read_rig(write_sample_avatar(out / "avatar.glb"))
    take = _curves(avatar, 30.0, rng)
    write_curves(take, out / "avatar_curves.glb", rig=avatar)
    jaw = take.shape_names.index(FOLLOW_SHAPE)
    expected["avatar"] = {"file": "avatar_curves.glb", "face": "Head", "animated": ["Head", "Eyes", "Teeth"],
                          "frames": take.n_frames, "jaw_shape": FOLLOW_SHAPE,
                          "jaw": take.weights[:, jaw].astype(np.float32).tolist()}

    # head motion as solve writes it (a one-joint BVH, rotation order chosen away from gimbal lock), at 120 Hz
    from scipy.spatial.transform import Rotation

    from mocaptools.pose import RigidMotion
    from mocaptools.io.bvh import write_head_bvh

    n = int(2.0 * 120)
    t = np.arange(n) / 120.0
    euler = np.stack([25 * np.sin(2 * np.pi * 0.7 * t), 15 * np.sin(2 * np.pi * 1.1 * t + 1), 10 * np.sin(2 * np.pi * 0.4 * t)], 1)
    R = Rotation.from_euler("yxz", euler, degrees=True).as_matrix()
    write_head_bvh(RigidMotion(R, np.zeros((n, 3)), 120.0), out / "head.bvh", order="auto")
    angles = np.degrees(Rotation.from_matrix(R).magnitude())
    expected["bvh"] = {"file": "head.bvh", "fps": 120.0, "frames": n, "angle_deg": angles.tolist()}

    path = out / "expected.json"
    path.write_text(json.dumps(expected) + "\n", encoding="utf-8")
    return path


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python make_fixtures.py OUT_DIR")
    print(make(sys.argv[1]))
