"""A study's inputs, loaded once per process: actor rigs (files or sample actors), ROMs and test takes.

Loky workers live across tasks, so each keeps what it loaded in a memo:
the rigs of a sweep are read once per worker, not once per cell.
"""

from __future__ import annotations

import json
from typing import Any

from .schema import Source, StudyConfig

#: Per-process memo of rigs, ROMs and takes (loky workers live across tasks).
_MEMO: dict[tuple[Any, ...], Any] = {}


def load_actor(actor: Source, sample_vertices: int = 3000):
    """The actor's rig: a rig file, or ``make_sample_rig(seed=SEED)`` for ``sample:SEED``."""
    key = ("rig", actor.fingerprint, sample_vertices if actor.path is None else None)
    if key not in _MEMO:
        if actor.path is None:
            from ..sample import make_sample_rig

            rig = make_sample_rig(seed=int(actor.seed or 0), n_vertices_hint=sample_vertices)
        else:
            from .. import io

            rig = io.read_rig(actor.path)
        _MEMO[key] = rig
    return _MEMO[key]


def load_rom(cfg: StudyConfig, rig) -> Any:
    """The ROM curves of one actor, in the rig's shapes."""
    key = ("rom", id(rig), json.dumps(cfg.rom.key(), sort_keys=True))
    if key not in _MEMO:
        if cfg.rom.path is None:
            from .. import synth

            rom = synth.rom(rig.shape_names, seconds=cfg.rom.seconds, fps=cfg.rom.fps, seed=cfg.rom.seed)
        else:
            from .. import io

            rom = io.read_curves(cfg.rom.path).conform(rig.shape_names, source=str(cfg.rom.path))
        _MEMO[key] = rom
    return _MEMO[key]


def load_take(cfg: StudyConfig, take: Source, rig) -> Any:
    """A test take's curves: a curve file, or ``synth.performance(seed=SEED)``."""
    key = ("take", id(rig), take.fingerprint, cfg.take_seconds, cfg.take_fps)
    if key not in _MEMO:
        if take.path is None:
            from .. import synth

            curves = synth.performance(rig.shape_names, seconds=cfg.take_seconds, fps=cfg.take_fps,
                                       seed=int(take.seed or 0))
        else:
            from .. import io

            curves = io.read_curves(take.path).conform(rig.shape_names, source=str(take.path))
        _MEMO[key] = curves
    return _MEMO[key]


__all__ = ["load_actor", "load_rom", "load_take"]
