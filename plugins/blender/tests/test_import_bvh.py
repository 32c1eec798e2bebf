"""The head-motion BVH that ``solve --bvh`` writes imports in Blender at the take's rate with the same rotations."""

from __future__ import annotations

import math

import pytest

bpy = pytest.importorskip("bpy", reason="run these tests with the bpy environment's python (see README.md)")


def test_head_bvh_imports_at_the_takes_rate_with_its_rotations(fixtures, expected):
    case = expected["bvh"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_enable(module="io_anim_bvh")
    assert bpy.ops.import_anim.bvh(filepath=str(fixtures / case["file"]), update_scene_fps=True,
                                   update_scene_duration=True) == {"FINISHED"}
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(case["fps"], abs=1e-6)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bone = arm.pose.bones[0]
    n = case["frames"]
    first, last = arm.animation_data.action.frame_range
    assert last - first + 1 == n
    for i in (0, 1, n // 3, n // 2, n - 1):
        scene.frame_set(int(first) + i)
        m = bone.matrix_basis.to_3x3()
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (m[0][0] + m[1][1] + m[2][2] - 1) / 2))))
        assert angle == pytest.approx(case["angle_deg"][i], abs=0.05), f"frame {i}"  # angles survive the axis change
