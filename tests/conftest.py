"""Shared fixtures: the bundled sample rig and the optional real data in ../shared."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

#: ``HYPOTHESIS_PROFILE=ci`` (set by .ci/run): the property tests draw the same examples on every run, so a
#: submission passes or fails on its code, not on the draw; a developer's run keeps exploring new examples.
settings.register_profile("ci", derandomize=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data, or skip: a user's fresh clone does not have the real data."""
    if not (SHARED / "README.md").exists():
        from optional import missing

        missing("shared", f"real data not present at {SHARED} (CI has it; see tests/README.md)")
    return SHARED


@pytest.fixture(scope="session")
def ict_rig(shared_data):
    """ICT-FaceKit actor_A (11,248 vertices, 53 shapes)."""
    from mocaptools.io import read_rig

    return read_rig(shared_data / "ict-facekit" / "actor_A.glb")


@pytest.fixture(scope="session")
def run():
    """``run(*args)``: the CLI in-process (see cli_helpers.py)."""
    from cli_helpers import run

    return run


@pytest.fixture(scope="session")
def sample_rig():
    """The project's own small face rig (made in memory, deterministic)."""
    from mocaptools.sample import make_sample_rig

    return make_sample_rig()
