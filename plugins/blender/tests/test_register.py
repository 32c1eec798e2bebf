"""The add-on registers and unregisters cleanly, and its file readers reject bad input."""

from __future__ import annotations

import json

import pytest

bpy = pytest.importorskip("bpy", reason="run these tests with the bpy environment's python (see README.md)")

import mocaptools_blender  # noqa: E402
from mocaptools_blender import operators  # noqa: E402
from mocaptools_blender.files import AddonError, load_template, scene_rate  # noqa: E402

OPERATORS = ("MOCAPTOOLS_OT_import_curves", "MOCAPTOOLS_OT_import_template")


def _menu_functions() -> list:
    return list(bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize())


def test_register_unregister_cycles():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for _ in range(2):
        mocaptools_blender.register()
        assert all(hasattr(bpy.types, name) for name in OPERATORS)
        assert bpy.ops.mocaptools.import_curves.idname() == "MOCAPTOOLS_OT_import_curves"
        assert _menu_functions().count(operators.menu_import) == 1
        mocaptools_blender.unregister()
        assert not any(hasattr(bpy.types, name) for name in OPERATORS)
        assert operators.menu_import not in _menu_functions()


def test_bl_info_and_manifest_agree():
    import tomllib
    from pathlib import Path

    manifest = tomllib.loads((Path(mocaptools_blender.__file__).parent / "blender_manifest.toml").read_text())
    assert manifest["version"] == ".".join(map(str, mocaptools_blender.bl_info["version"]))
    assert manifest["blender_version_min"] == ".".join(map(str, mocaptools_blender.bl_info["blender"]))
    assert manifest["type"] == "add-on"


def test_scene_rate_keeps_fractional_rates_exact():
    assert scene_rate(30.0) == (30, 1.0)
    fps, base = scene_rate(29.97)
    assert fps == 30 and abs(fps / base - 29.97) < 1e-9
    with pytest.raises(AddonError):
        scene_rate(0.0)


def _layout(tmp_path, markers, **top):
    path = tmp_path / "layout.json"
    path.write_text(json.dumps({"format": "mocaptools.layout", "version": 1, "name": "t", "markers": markers} | top))
    return path


def test_template_positions_from_marker_or_table(tmp_path):
    m = [{"name": "A", "triangle": 3, "bary": [0.2, 0.3, 0.5]}, {"name": "B", "triangle": 4, "bary": [1, 0, 0]}]
    t = load_template(_layout(tmp_path, m))
    assert not t.has_positions and t.markers[1].corner == 0 and t.markers[0].corner is None
    t = load_template(_layout(tmp_path, m, positions_mm={"A": [1, 2, 3], "B": [4, 5, 6]}))
    assert t.markers[0].position == pytest.approx((0.001, 0.002, 0.003))
    m[0]["position_mm"] = [10, 20, 30]
    t = load_template(_layout(tmp_path, m, positions_mm=[[1, 2, 3], [4, 5, 6]]))
    assert t.markers[0].position == pytest.approx((0.01, 0.02, 0.03))
    assert t.markers[1].position == pytest.approx((0.004, 0.005, 0.006))


@pytest.mark.parametrize("change, message", [
    ({"format": "something"}, "not a mocaptools layout"),
    ({"version": 9}, "newer"),
    ({"markers": []}, "no markers"),
    ({"markers": [{"name": "A", "triangle": 0, "bary": [0.5, 0.6, 0]}]}, "do not sum to 1"),
    ({"markers": [{"name": "A", "bary": [1, 0, 0]}]}, "bad marker entry 0"),
    ({"markers": [{"name": "A", "triangle": 0, "bary": [1, 0, 0]}] * 2}, "duplicate marker names"),
])
def test_bad_layouts_give_one_line(tmp_path, change, message):
    data = {"format": "mocaptools.layout", "version": 1, "markers": [{"name": "A", "triangle": 0, "bary": [1, 0, 0]}]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data | change))
    with pytest.raises(AddonError, match=message) as info:
        load_template(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_enables_as_a_legacy_addon():
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    module = addon_utils.enable("mocaptools_blender", default_set=False, handle_error=_raise)
    assert module is mocaptools_blender and hasattr(bpy.types, "MOCAPTOOLS_OT_import_template")
    addon_utils.disable("mocaptools_blender", default_set=False, handle_error=_raise)
    assert not hasattr(bpy.types, "MOCAPTOOLS_OT_import_template")


def _raise(exc):
    raise exc


INSTALL = """
import sys, bpy
result = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
assert result == {"FINISHED"}, result
assert "bl_ext.user_default.mocaptools" in bpy.context.preferences.addons.keys()
assert bpy.ops.mocaptools.import_template.idname() == "MOCAPTOOLS_OT_import_template"
assert hasattr(bpy.types, "MOCAPTOOLS_OT_import_curves")
print("installed", sys.modules["bl_ext.user_default.mocaptools"].__file__)
"""


def _install(archive, user_dir):
    """Install ``archive`` as an extension in a fresh Blender user folder (own process: no side effects)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user_dir))
    return subprocess.run([sys.executable, "-c", INSTALL, str(archive)], env=env, capture_output=True, text=True,
                          timeout=120)


def test_builds_and_installs_as_a_blender_extension(tmp_path):
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    source = Path(mocaptools_blender.__file__).parent
    run = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(source), "--output-dir",
                          str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    (archive,) = tmp_path.glob("*.zip")
    assert archive.name == f"mocaptools-{'.'.join(map(str, mocaptools_blender.bl_info['version']))}.zip"
    names = set(zipfile.ZipFile(archive).namelist())
    assert {"blender_manifest.toml", "__init__.py", "operators.py", "files.py"} <= names
    assert not any("__pycache__" in n for n in names)
    run = _install(archive, tmp_path / "user")
    assert run.returncode == 0 and "installed" in run.stdout, run.stdout + run.stderr
    assert (tmp_path / "user" / "extensions" / "user_default" / "mocaptools" / "operators.py").exists()


def test_zipped_folder_installs_too(tmp_path):
    import zipfile
    from pathlib import Path

    source = Path(mocaptools_blender.__file__).parent
    archive = tmp_path / "mocaptools_blender.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for f in sorted(source.iterdir()):
            if f.is_file():
                z.write(f, f"mocaptools_blender/{f.name}")
    run = _install(archive, tmp_path / "user")
    assert run.returncode == 0 and "installed" in run.stdout, run.stdout + run.stderr
