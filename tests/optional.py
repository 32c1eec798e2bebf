"""Tests that need an optional prerequisite skip without it, except where it is required (not a test module).

``MOCAPTOOLS_TEST_REQUIRE`` lists the prerequisites that must be present
(comma-separated: ``shared``, ``bpy``, ``gltf-validator``, ``dask``,
``fps-plugin``, ``chromium``; ``all`` for every one). CI sets it to what it installed, so a
test there fails instead of skipping when its prerequisite went missing.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest

PREREQUISITES = ("shared", "bpy", "gltf-validator", "dask", "fps-plugin", "chromium")
REQUIRED = {p.strip() for p in os.environ.get("MOCAPTOOLS_TEST_REQUIRE", "").split(",") if p.strip()}


def required(name: str) -> bool:
    """True when ``MOCAPTOOLS_TEST_REQUIRE`` names ``name`` (or ``all``)."""
    if name not in PREREQUISITES:
        raise ValueError(f"unknown prerequisite {name!r}; known: {', '.join(PREREQUISITES)}")
    return name in REQUIRED or "all" in REQUIRED


def missing(name: str, reason: str) -> NoReturn:
    """Skip the test because ``name`` is absent, or fail it if ``name`` is required here."""
    if not required(name):
        pytest.skip(reason, allow_module_level=True)
    pytest.fail(f"{reason} (required here: MOCAPTOOLS_TEST_REQUIRE includes {name!r})", pytrace=False)
