"""The Blender add-on's own tests, run by the bpy environment's python (bpy pins numpy < 2).

This test writes their input files with mocaptools (sample rig, curves glTFs,
layout and template JSON) and runs ``plugins/blender/tests`` through the bpy
python found at ``$MOCAPTOOLS_BPY_PYTHON`` or ``.ci-bpy-venv/bin/python`` (what
``plugins/blender/ci.sh`` makes); it skips when there is none.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
from pathlib import Path

from optional import missing

ROOT = Path(__file__).resolve().parents[1]
ADDON_TESTS = ROOT / "plugins" / "blender" / "tests"


def _bpy_python() -> Path | None:
    candidates = [os.environ.get("MOCAPTOOLS_BPY_PYTHON"), ROOT / ".ci-bpy-venv" / "bin" / "python"]
    return next((Path(c) for c in candidates if c and Path(c).exists()), None)


def _make_fixtures(out: Path) -> Path:
    spec = importlib.util.spec_from_file_location("blender_make_fixtures", ADDON_TESTS / "make_fixtures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.make(out)


def test_blender_addon_tests_pass_under_bpy(tmp_path):
    python = _bpy_python()
    if python is None:
        missing("bpy", "bpy virtual environment not found (run plugins/blender/ci.sh)")
    _make_fixtures(tmp_path)
    env = dict(os.environ, MOCAPTOOLS_BLENDER_FIXTURES=str(tmp_path))
    env.pop("PYTHONPATH", None)
    run = subprocess.run(
        [str(python), "-m", "pytest", str(ADDON_TESTS), "-p", "no:cacheprovider", "-rs"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output[-4000:]
    summary = output.strip().splitlines()[-1]
    passed = re.search(r"(\d+) passed", summary)
    assert passed and int(passed.group(1)) >= 20, summary
    assert "skipped" not in summary and "failed" not in summary, output[-4000:]
