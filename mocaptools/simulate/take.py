"""Capture simulation: a rig, a layout and weight curves in; a noisy marker take and its truth out.

The noise-free take is the layout's virtual markers following the skin
(``layout.tracks``); noise models then add what a real session has:
misplacement, head motion, jitter and drift, gaps, dropouts, label swaps.
Every model draws from its own generator seeded by ``(seed, model name,
occurrence)``, so adding a model leaves the others' noise unchanged. What
was simulated is recorded in ``take.meta["simulation"]`` and so in the C3D
file the take is written to.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..curves import Curves
from ..errors import ConfigError
from ..markers import MarkerTake
from .noise import Context, NoiseModel, from_settings
from ..pose import RigidMotion


@dataclass(eq=False)
class Truth:
    """Ground truth of a simulated take.

    Attributes
    ----------
    curves : Curves
        The weights that made the take, at its rate, in the rig's shape set.
    head : RigidMotion
        Head poses (identity without a ``head`` model): ``x_take = R x_rig + t``.
    clean : array (n_frames, n_markers, 3)
        Noise-free marker tracks in rig coordinates (the layout as designed).
    events : dict
        What the models recorded: ``gaps`` (mask), ``dropout`` (labels),
        ``swaps``, ``misplacement_mm`` (K, 3), ``placed_layout``...
    """

    curves: Curves
    head: RigidMotion
    clean: np.ndarray
    events: dict[str, Any] = field(default_factory=dict)


def _models(noise: Sequence[Any]) -> list[NoiseModel]:
    out = []
    for item in noise:
        if isinstance(item, NoiseModel):
            out.append(item)
        elif isinstance(item, Mapping):
            out.append(from_settings(dict(item)))
        elif isinstance(item, str):
            out.append(from_settings({"name": item}))
        elif callable(getattr(item, "apply", None)):
            out.append(item)
        else:
            raise ConfigError(f"noise entry {item!r} is not a noise model, its settings or its name")
    return out


def model_rng(seed: int, name: str, occurrence: int) -> np.random.Generator:
    """The generator of one model in one simulation (independent of the other models)."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode("utf-8")), int(occurrence)])


def simulate(rig, layout, curves: Curves, *, noise: Sequence[Any] = (), rate: float | None = None, seed: int = 0,
             mapping: Mapping[str, Sequence[str]] | None = None) -> tuple[MarkerTake, Truth]:
    """Simulate a capture session.

    Parameters
    ----------
    rig : Rig
    layout : Layout
        Markers on the rig; its labels become the take's labels.
    curves : Curves
        Conformed to the rig's shapes (``mapping`` as in :meth:`Curves.conform`).
    noise : sequence of noise models, their settings dicts or names
        Applied in stage order (skin, rigid, sensor, visibility, labelling).
    rate : float, optional
        Capture rate; the curves are resampled to it (default: the curves' rate).
    seed : int, default=0

    Returns
    -------
    take : MarkerTake
        Metres, NaN = missing; ``meta["simulation"]`` holds the settings,
        ``meta["layout"]`` the layout name.
    truth : Truth
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"simulate: seed must be a whole number >= 0, got {seed!r}")
    layout.check(rig)
    src = curves.meta.get("source", "")
    curves = curves.conform(rig.shape_names, mapping, source=str(src or "curves"))
    rate = float(curves.fps if rate is None else rate)
    if not np.isfinite(rate) or rate <= 0:
        raise ConfigError(f"simulate: rate must be a positive number, got {rate}")
    if rate != curves.fps:
        curves = curves.resample(rate)
    models = sorted(_models(noise), key=lambda m: getattr(m, "stage", 2))
    clean = layout.tracks(rig, curves.weights)
    ctx = Context(rate=rate, labels=list(layout.labels), rig=rig, layout=layout, weights=curves.weights)
    positions = clean.copy()
    seen: dict[str, int] = {}
    applied = []
    for m in models:
        name = getattr(m, "name", "") or type(m).__name__
        seen[name] = seen.get(name, 0) + 1
        positions = np.asarray(m.apply(positions, model_rng(seed, name, seen[name] - 1), ctx), dtype=np.float64)
        if positions.shape != clean.shape:
            raise ConfigError(f"noise model {name!r} returned positions of shape {positions.shape}, expected {clean.shape}")
        applied.append(m.settings() if hasattr(m, "settings") else {"name": name})
    from .. import __version__

    settings = {
        "generator": "mocaptools.simulate", "version": __version__, "seed": int(seed), "rate": rate,
        "source_fps": float(curves.meta.get("resampled_from", curves.fps)), "n_frames": int(clean.shape[0]),
        "rig": rig.name, "layout": layout.name, "curves": str(src), "noise": applied,
    }
    stab = [m.name for m in layout.markers if m.role == "stabilisation"]
    meta: dict[str, Any] = {"layout": layout.name or "layout", "simulation": settings}
    if stab:
        meta["parameters"] = {"MOCAPTOOLS:STABILISATION": stab}
    take = MarkerTake(positions, list(layout.labels), rate, meta)
    head = ctx.truth.pop("head", None) or RigidMotion.identity(clean.shape[0], rate)
    return take, Truth(curves, head, clean, ctx.truth)
