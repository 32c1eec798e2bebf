"""Fixtures of the add-on tests (run by the bpy environment's python, see ../README.md).

The input files are written by ``make_fixtures.py`` with mocaptools in the
main environment; ``MOCAPTOOLS_BLENDER_FIXTURES`` names their folder.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ADDON_ROOT = Path(__file__).resolve().parents[1]

# Keep Blender's user folder (preferences, extensions cache) out of the home directory.
if "BLENDER_USER_RESOURCES" not in os.environ:
    _user = tempfile.mkdtemp(prefix="mocaptools-blender-user-")
    os.environ["BLENDER_USER_RESOURCES"] = _user
    atexit.register(shutil.rmtree, _user, True)
if str(ADDON_ROOT) not in sys.path:
    sys.path.insert(0, str(ADDON_ROOT))


@pytest.fixture(scope="session")
def fixtures() -> Path:
    """The folder of files written by make_fixtures.py, or skip when it was not made."""
    value = os.environ.get("MOCAPTOOLS_BLENDER_FIXTURES")
    if not value or not (Path(value) / "expected.json").exists():
        pytest.skip("MOCAPTOOLS_BLENDER_FIXTURES not set to a folder made by make_fixtures.py "
                    "(plugins/blender/ci.sh and tests/test_blender_addon.py make it)")
    return Path(value)


@pytest.fixture(scope="session")
def expected(fixtures) -> dict:
    return json.loads((fixtures / "expected.json").read_text(encoding="utf-8"))


@pytest.fixture
def addon():
    """An empty factory scene with the add-on registered (unregistered afterwards)."""
    import bpy

    import mocaptools_blender

    bpy.ops.wm.read_factory_settings(use_empty=True)
    mocaptools_blender.register()
    yield mocaptools_blender
    mocaptools_blender.unregister()
