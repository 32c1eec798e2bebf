"""A study's inputs, loaded once per process: actor rigs (files or sample actors), ROMs and test takes.

Loky workers live across tasks, so each keeps what it loaded in a memo:
the rigs of a sweep are read once per worker, not once per cell.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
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


def load_rom(cfg: StudyConfig, rig, actor: Source | None = None) -> Any:
    """The ROM curves of one actor (its own when ``cfg.roms`` has one, else the study's), in the rig's shapes."""
    spec = cfg.rom if actor is None else cfg.rom_for(actor)
    key = ("rom", id(rig), json.dumps(spec.key(), sort_keys=True))
    if key not in _MEMO:
        if spec.path is None:
            from .. import synth

            rom = synth.rom(rig.shape_names, seconds=spec.seconds, fps=spec.fps, seed=spec.seed)
        else:
            from .. import io

            rom = io.read_curves(spec.path).conform(rig.shape_names, source=str(spec.path))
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


def load_cell_model(path: Path) -> Any:
    """The model file at ``path`` (:func:`~mocaptools.solve.model.load_model`), kept while the next cell uses it too:
    the cells of one model run one after the other (``execute`` orders them so), and loading a prior model costs
    30 ms (its self-check runs the EM). A file written again (another size, time or inode) is read again."""
    st = path.stat()
    return _model_file(str(path), st.st_size, st.st_mtime_ns, st.st_ino)


@functools.lru_cache(maxsize=1)
def _model_file(path: str, size: int, mtime_ns: int, inode: int) -> Any:
    from ..solve.model import load_model

    return load_model(Path(path))


__all__ = ["load_actor", "load_cell_model", "load_rom", "load_take"]
