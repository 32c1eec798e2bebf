"""Importing a placement template / layout: one sphere empty per marker, on the skin, following shape keys."""

from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy", reason="run these tests with the bpy environment's python (see README.md)")

from mocaptools_blender.files import to_blender  # noqa: E402

TOL = 1e-4  # metres


def _face(fixtures, expected):
    assert bpy.ops.import_scene.gltf(filepath=str(fixtures / expected["rig"])) == {"FINISHED"}
    return bpy.data.objects[expected["rig_name"]]


def _empties() -> dict:
    return {o.name: o for o in bpy.data.objects if o.type == "EMPTY"}


def _assert_at(empties, positions_m, tol=TOL):
    assert set(empties) == set(positions_m)
    for name, p in positions_m.items():
        got = empties[name].matrix_world.translation
        want = to_blender(p)
        assert (got - type(got)(want)).length <= tol, f"{name}: {tuple(got)} != {want}"


def test_template_folder_makes_one_empty_per_marker_that_follows_shape_keys(addon, fixtures, expected):
    tpl = expected["template"]
    face = _face(fixtures, expected)
    result = bpy.ops.mocaptools.import_template(filepath=str(fixtures / tpl["folder"]), face=face.name)
    assert result == {"FINISHED"}
    empties = _empties()
    _assert_at(empties, tpl["positions_m"])
    for name, e in empties.items():
        assert e.parent is face and e.empty_display_type == "SPHERE"
        assert e.empty_display_size == pytest.approx(0.002)
        assert e.parent_type == ("VERTEX" if name in tpl["on_vertex"] else "VERTEX_3")
    assert not face.show_only_shape_key  # the neutral display used for placing is restored

    face.data.shape_keys.key_blocks[tpl["follow_shape"]].value = 1.0
    bpy.context.view_layer.update()
    for name, moved in tpl["moved_m"].items():
        got = empties[name].matrix_world.translation
        want = type(got)(to_blender(moved))
        travel = (want - type(got)(to_blender(tpl["positions_m"][name]))).length
        assert travel > 0.005  # the shape really moves these markers
        if name in tpl["on_vertex"]:
            assert (got - want).length <= TOL, name
        else:  # carried rigidly by its triangle: exact for a rigidly moving triangle, close otherwise
            assert (got - want).length <= max(TOL, 0.02 * travel), name


def test_layout_without_positions_goes_on_the_active_mesh(addon, fixtures, expected):
    face = _face(fixtures, expected)
    face.location = (0.1, 0.0, 0.2)
    bpy.context.view_layer.objects.active = face
    bpy.context.view_layer.update()
    layout = expected["layout"]
    result = bpy.ops.mocaptools.import_template(filepath=str(fixtures / layout["file"]), follow_surface=False)
    assert result == {"FINISHED"}
    empties = _empties()
    moved = {n: [p[0] + 0.1, p[1] + 0.2, p[2]] for n, p in layout["positions_m"].items()}  # Blender z = rig y
    _assert_at(empties, moved)
    assert all(e.parent is face and e.parent_type == "OBJECT" for e in empties.values())


def test_template_without_face_uses_the_file_positions(addon, fixtures, expected):
    tpl = expected["template"]
    assert bpy.ops.mocaptools.import_template(filepath=str(fixtures / tpl["folder"])) == {"FINISHED"}
    empties = _empties()
    _assert_at(empties, tpl["positions_m"])
    assert all(e.parent is None for e in empties.values())
    assert {c.name for c in bpy.context.scene.collection.children} == {"fixture template markers"}


def test_layout_without_positions_needs_a_matching_face(addon, fixtures, expected):
    layout = fixtures / expected["layout"]["file"]
    with pytest.raises(RuntimeError, match="no face mesh"):
        bpy.ops.mocaptools.import_template(filepath=str(layout))
    bpy.ops.mesh.primitive_cube_add()
    with pytest.raises(RuntimeError, match="has 6 polygons"):
        bpy.ops.mocaptools.import_template(filepath=str(layout), face="Cube")
    assert not _empties()


def test_template_on_another_topology_warns_and_uses_positions(addon, fixtures, expected):
    tpl = expected["template"]
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.data.objects["Cube"]
    assert bpy.ops.mocaptools.import_template(filepath=str(fixtures / tpl["folder"]), face="Cube") == {"FINISHED"}
    empties = _empties()
    _assert_at(empties, tpl["positions_m"])
    assert all(e.parent is cube and e.parent_type == "OBJECT" for e in empties.values())


def test_folder_without_layout_is_an_error(addon, tmp_path):
    (tmp_path / "notes.json").write_text("{}")
    with pytest.raises(RuntimeError, match="no mocaptools layout JSON"):
        bpy.ops.mocaptools.import_template(filepath=str(tmp_path))
