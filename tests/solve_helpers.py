"""Small shared builders for the solver, model and evaluation tests (not a test module)."""

from __future__ import annotations

import numpy as np

from mocaptools import synth
from mocaptools.layout import vertex_markers


def per_shape_layout(rig, *, extra: int = 0, seed: int = 0):
    """One marker on the vertex each shape moves most (every shape observed), plus ``extra`` random moving vertices."""
    D = np.linalg.norm(rig.deltas.astype(np.float64), axis=-1)  # (L, P)
    ids = list(dict.fromkeys(int(v) for v in D.argmax(1)))
    if extra:
        rng = np.random.default_rng(seed)
        pool = np.setdiff1d(rig.moving_vertices(1e-3), ids)
        ids += [int(v) for v in rng.choice(pool, size=extra, replace=False)]
    return vertex_markers(rig, np.array(ids), name="per-shape")


def rom(rig, seconds: float = 20.0, seed: int = 0):
    return synth.rom(rig.shape_names, seconds=seconds, fps=30.0, seed=seed)


def take(rig, seconds: float = 8.0, seed: int = 1):
    return synth.performance(rig.shape_names, seconds=seconds, fps=30.0, seed=seed)


def jittered(tracks: np.ndarray, mm: float, seed: int = 0) -> np.ndarray:
    return tracks + np.random.default_rng(seed).normal(scale=mm / 1000.0, size=tracks.shape)
