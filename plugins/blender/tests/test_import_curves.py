"""Importing a curves glTF written by mocaptools: shape keys, one action, frame rate and range, values."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy", reason="run these tests with the bpy environment's python (see README.md)")

from mocaptools_blender.operators import action_fcurves, key_range, shape_key_action  # noqa: E402


def _case(expected, fps):
    return next(c for c in expected["curves"] if c["fps"] == fps)


def _shape_key_actions() -> list:
    return [a for a in bpy.data.actions if any(fc.data_path.startswith("key_blocks[") for fc in action_fcurves(a))]


@pytest.mark.parametrize("fps", [30.0, 29.97])
def test_import_curves_plays_the_written_weights(addon, fixtures, expected, fps):
    case = _case(expected, fps)
    scene = bpy.context.scene
    assert scene.render.fps == 24  # factory default: the operator must change it
    assert bpy.ops.mocaptools.import_curves(filepath=str(fixtures / case["file"])) == {"FINISHED"}

    assert scene.render.fps / scene.render.fps_base == pytest.approx(fps, abs=1e-6)
    face = bpy.data.objects[expected["rig_name"]]
    keys = face.data.shape_keys.key_blocks
    assert set(expected["shape_names"]) <= set(keys.keys())

    assert len(_shape_key_actions()) == 1
    action, curves = shape_key_action(face)
    assert action is _shape_key_actions()[0] and len(curves) == len(expected["shape_names"])
    n = case["frames"]
    assert n == round(2.0 * fps)
    assert key_range(curves) == pytest.approx((0.0, n - 1), abs=1e-4)
    assert (scene.frame_start, scene.frame_end) == (0, n - 1)

    weights = case["weights"]
    for frame in (0, 1, 17, n // 2, n - 1):
        scene.frame_set(frame)
        got = [keys[name].value for name in expected["shape_names"]]
        assert got == pytest.approx(weights[frame], abs=1e-4), f"frame {frame}"


def test_import_curves_rejects_a_rig_without_animation(addon, fixtures):
    with pytest.raises(RuntimeError, match="no animation of morph-target weights"):
        bpy.ops.mocaptools.import_curves(filepath=str(fixtures / "rig.glb"))
    assert not bpy.data.objects


def test_import_curves_rejects_a_missing_file(addon, tmp_path):
    with pytest.raises(RuntimeError, match="cannot read"):
        bpy.ops.mocaptools.import_curves(filepath=str(tmp_path / "none.glb"))


def test_import_curves_of_a_whole_avatar_animates_every_mesh_with_targets(addon, fixtures, expected):
    case = expected["avatar"]
    assert bpy.ops.mocaptools.import_curves(filepath=str(fixtures / case["file"])) == {"FINISHED"}
    assert any(o.type == "ARMATURE" for o in bpy.data.objects)  # the skeleton came back
    meshes = {o.data.name: o for o in bpy.data.objects if o.type == "MESH"}  # objects may be "Head.001"
    for name in case["animated"]:
        action, curves = shape_key_action(meshes[name])
        assert action is not None and curves, name
    head = meshes[case["face"]]
    assert any(n.type == "TEX_IMAGE" and n.image is not None
               for slot in head.material_slots for n in slot.material.node_tree.nodes)  # the texture too
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (0, case["frames"] - 1)
    for frame in (0, 7, case["frames"] - 1):
        scene.frame_set(frame)
        for name in ("Head", "Teeth"):
            keys = meshes[name].data.shape_keys.key_blocks
            assert keys[case["jaw_shape"]].value == pytest.approx(case["jaw"][frame], abs=1e-4), (name, frame)
