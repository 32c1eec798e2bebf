"""Helpers shared by the benchmark scripts: timing, peak memory, data paths."""

from __future__ import annotations

import compileall
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def cache_bytecode() -> None:
    """Compile mocaptools' bytecode into its ``__pycache__`` folders before timing a command.

    A user's Python caches it at the first run; an environment that sets
    ``PYTHONDONTWRITEBYTECODE`` (some sandboxes and CI images do) would make
    every timed command compile the package again (0.1-0.2 s of start-up).
    """
    compileall.compile_dir(ROOT / "mocaptools", quiet=1)


def best_time(fn: Callable[[], Any], repeat: int = 3) -> tuple[float, Any]:
    """Best wall time of ``repeat`` calls (seconds) and the last result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def peak_memory(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Peak Python-tracked allocation (MB, numpy buffers included) during one call."""
    tracemalloc.start()
    try:
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 1e6, out


def ict_rig(name: str = "actor_A"):
    """The ICT rig from ../shared, or None when the real data is absent."""
    from mocaptools.io import read_rig

    path = SHARED / "ict-facekit" / f"{name}.glb"
    return read_rig(path) if path.exists() else None
