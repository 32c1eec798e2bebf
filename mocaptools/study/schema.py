"""What a study is made of: its sources, layout and solver specs, noise conditions, cells and their keys.

The lowest module of :mod:`mocaptools.study`: :mod:`.inputs` loads the
sources, :mod:`.config` parses a TOML file into a :class:`StudyConfig`,
:mod:`.run` computes the cells and :mod:`.report` summarises them; each
imports this module and none imports back up.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..io import json_default

#: Bump when what a cell computes changes: old results then no longer match.
STUDY_VERSION = 1
#: Where a cell's layout is chosen: on the cell's actor, on every other actor of the study (leave one actor
#: out: the layout is fitted on their stacked ROMs and used on the unseen actor), or on all of them.
TRAINED_ON = ("self", "others", "all")
#: ``model_rigs`` entry for a model trained on the cell's own actor.
OWN_RIG = "self"
#: The registered name of ``[layouts] sets``: a bundled empirical set placed from each actor's 68 landmarks.
EMPIRICAL = "empirical"
#: ``[solvers] training_jitter_mm = "noise"``: learned solvers train on markers with the cell's own jitter.
MATCH_NOISE = "noise"


# -- the parsed study -----------------------------------------------------------------

@dataclass(frozen=True)
class Source:
    """An actor or a take: a file, or a generated one (``sample:SEED`` / ``performance:SEED``)."""

    spec: str
    path: Path | None = None
    seed: int | None = None
    fingerprint: str = ""

    @property
    def label(self) -> str:
        return self.path.stem if self.path is not None else self.spec


@dataclass(frozen=True)
class LayoutSpec:
    """A layout method at one marker count with its estimator keywords."""

    method: str
    n_markers: int
    params: tuple[tuple[str, Any], ...] = ()
    entry: str = ""  # the registered method when ``method`` is an alias ([layouts.NAME] method = "...")

    @property
    def registered(self) -> str:
        return self.entry or self.method

    @property
    def label(self) -> str:
        return self.method if self.entry == EMPIRICAL else f"{self.method}{self.n_markers}"

    def kwargs(self) -> dict[str, Any]:
        return {k: _unfreeze(v) for k, v in self.params}


@dataclass(frozen=True)
class SolverSpec:
    name: str
    params: tuple[tuple[str, Any], ...] = ()

    def kwargs(self) -> dict[str, Any]:
        return {k: _unfreeze(v) for k, v in self.params}


@dataclass(frozen=True)
class NoiseCondition:
    """The noise models of one condition (full settings) and the swept values that define it."""

    models: tuple[str, ...]  # canonical JSON of each model's settings
    factors: tuple[tuple[str, float], ...] = ()

    @property
    def settings(self) -> list[dict[str, Any]]:
        return [json.loads(m) for m in self.models]

    @property
    def label(self) -> str:
        if self.factors:
            return ", ".join(factor_text(k, v) for k, v in self.factors)
        names = [json.loads(m)["name"] for m in self.models]
        return "+".join(names) if names else "clean"

    def names(self) -> list[str]:
        return [json.loads(m)["name"] for m in self.models]


_UNITS = {"_mm": "mm", "_deg": "°", "_hz": "Hz", "_frames": "frames"}
_WORDS = {"sigma": "σ", "mean_length": "mean length"}


def _split_factor(name: str) -> tuple[str, str]:
    model, _, param = name.partition(".")
    unit = ""
    for suffix, u in _UNITS.items():
        if param.endswith(suffix):
            param, unit = param[: -len(suffix)], u
            break
    return f"{model} {_WORDS.get(param, param.replace('_', ' '))}", unit


def factor_axis(name: str) -> str:
    """Axis label of a swept noise parameter: ``misplacement.sigma_mm`` → ``misplacement σ (mm)``."""
    text, unit = _split_factor(name)
    return f"{text} ({unit})" if unit else text


def factor_text(name: str, value: float) -> str:
    """One level of a swept parameter: ``misplacement σ 2 mm``."""
    text, unit = _split_factor(name)
    return f"{text} {value:g}" + (f" {unit}" if unit and unit != "°" else unit)


@dataclass(frozen=True)
class RomSpec:
    seconds: float = 60.0
    fps: float = 30.0
    seed: int = 0
    path: Path | None = None
    fingerprint: str = ""

    def key(self) -> dict[str, Any]:
        if self.path is not None:
            return {"file": self.fingerprint}
        return {"synth": "rom", "seconds": self.seconds, "fps": self.fps, "seed": self.seed}


@dataclass(frozen=True)
class Cell:
    """One run: an actor, a take, a layout, a solver, a noise condition and a seed."""

    actor: Source
    take: Source
    layout: LayoutSpec
    solver: SolverSpec
    noise: NoiseCondition
    seed: int
    trained_on: str = "self"
    model_rig: Source | None = None  # None: the model is trained on the actor's own rig

    @property
    def variant(self) -> str:
        """The layout method, with where it was chosen and which rig solved it when not the actor's own."""
        out = self.layout.method
        if self.trained_on != "self":
            out += f"@{self.trained_on}"
        if self.model_rig is not None:
            out += f"/{self.model_rig.label}"
        return out

    def describe(self) -> dict[str, Any]:
        """Human-readable parameters (stored in the cell's result)."""
        return {
            "actor": self.actor.label, "take": self.take.label, "method": self.layout.method,
            "n_markers": self.layout.n_markers, "solver": self.solver.name, "noise": self.noise.label,
            "factors": dict(self.noise.factors), "seed": self.seed, "trained_on": self.trained_on,
            "model_rig": self.model_rig.label if self.model_rig is not None else OWN_RIG, "variant": self.variant,
        }


@dataclass
class StudyConfig:
    """A checked study: what to sweep and how to run each cell."""

    path: Path
    name: str
    actors: list[Source]
    takes: list[Source]
    rom: RomSpec
    layouts: list[LayoutSpec]
    solvers: list[SolverSpec]
    noise: list[NoiseCondition]
    seeds: list[int]
    rate: float | None = None
    take_seconds: float = 20.0
    take_fps: float = 30.0
    sample_vertices: int = 3000
    solve_with: str = "direct"
    evaluate_region: str | None = "face"
    session: dict[str, Any] = field(default_factory=dict)
    scheduler: str | None = None
    text: str = ""
    noise_text: list[str] = field(default_factory=list)
    training_jitter_mm: float | str = 0.2
    noise_fixed: list[str] = field(default_factory=list)
    trained_on: list[str] = field(default_factory=lambda: ["self"])
    model_rigs: list[Source | None] = field(default_factory=lambda: [None])
    #: A ROM per actor (by spec); the others use ``rom``.
    roms: dict[str, RomSpec] = field(default_factory=dict)
    #: Actors (specs) whose cells also keep their per-vertex errors (``cells/KEY.npy``).
    per_vertex: list[str] = field(default_factory=list)

    @property
    def methods(self) -> list[str]:
        return list(dict.fromkeys(l.method for l in self.layouts))

    @property
    def variants(self) -> list[str]:
        """Layout methods crossed with ``trained_on`` and ``model_rigs`` (just the methods when those are defaults)."""
        return list(dict.fromkeys(c.variant for c in self._variant_cells()))

    def _variant_cells(self) -> list[Cell]:
        a, t, s, n = self.actors[0], self.takes[0], self.solvers[0], self.noise[0]
        return [Cell(a, t, l, s, n, 0, tr, mr) for l in self.layouts for tr in self.trained_on for mr in self.model_rigs]

    @property
    def marker_counts(self) -> list[int]:
        return sorted({l.n_markers for l in self.layouts})

    @property
    def factors(self) -> list[str]:
        """Swept noise parameters, in config order (``misplacement.sigma_mm``...)."""
        out: dict[str, None] = {}
        for c in self.noise:
            for k, _ in c.factors:
                out[k] = None
        return list(out)

    def cells(self) -> list[Cell]:
        """Every cell, in a fixed order (actors, takes, layouts, where chosen, model rigs, solvers, noise, seeds)."""
        return [Cell(a, t, l, s, n, seed, tr, mr)
                for a in self.actors for t in self.takes for l in self.layouts for tr in self.trained_on
                for mr in self.model_rigs for s in self.solvers for n in self.noise for seed in self.seeds]

    def layout_actors(self, actor: Source, trained_on: str = "self") -> list[Source]:
        """The actors a layout used on ``actor`` is chosen on (their ROMs stacked).

        ``trained_on`` is one of :data:`TRAINED_ON`, or actor specs joined
        by ``+`` (a fixed group, the same for every actor: the paper's B+C+D).
        """
        if trained_on == "self":
            return [actor]
        if trained_on == "others":
            return [a for a in self.actors if a.fingerprint != actor.fingerprint]
        if trained_on == "all":
            return list(self.actors)
        by = {a.spec: a for a in self.actors}
        return [by[spec] for spec in trained_on.split("+")]

    def rom_for(self, actor: Source) -> RomSpec:
        """The ROM of one actor: its own (``roms``) or the study's."""
        return self.roms.get(actor.spec, self.rom)

    def training_jitter(self, cell: Cell) -> float:
        """Jitter (mm) on the training markers of the cell's model.

        With ``training_jitter_mm = "noise"`` a learned solver trains with the
        cell's own jitter (the ROM is captured by the same system as the take)
        and a rig-aware one, which takes its basis from the rig, with none: one
        model then serves every jitter level.
        """
        if not isinstance(self.training_jitter_mm, str):
            return float(self.training_jitter_mm)
        from .. import registry

        if getattr(registry.get("mocaptools.solvers", cell.solver.name), "input_space", "") == "metric":
            return 0.0
        sq = sum(float(s.get("sigma_mm", 0.0)) ** 2 for s in cell.noise.settings if s.get("name") == "jitter")
        return float(sq ** 0.5)

    # -- stable keys of the shared work ------------------------------------------------
    def layout_key(self, actor: Source, layout: LayoutSpec, trained_on: str = "self") -> str:
        """One layout per (actors it is chosen on, method, K): a leave-one-out layout is shared by no other actor."""
        sources = self.layout_actors(actor, trained_on)
        who: dict[str, Any] = ({"actor": actor.fingerprint} if len(sources) == 1 and sources[0] == actor else
                               {"actors": [a.fingerprint for a in sources]})
        rom = [self.rom_for(a).key() for a in sources] if self.roms else self.rom.key()
        return stable_hash({"v": STUDY_VERSION, **who, "sample_vertices": self._sample_n(actor),
                            "rom": rom, "method": layout.registered, "n_markers": layout.n_markers,
                            "params": dict(layout.params)})

    def model_key(self, actor: Source, layout: LayoutSpec, solver: SolverSpec, trained_on: str = "self",
                  model_rig: Source | None = None, jitter_mm: float | None = None) -> str:
        """One model per (layout, rig it is trained on, solver, training jitter); the rig is the actor's unless ``model_rig``."""
        rig = model_rig or actor
        extra = ({} if model_rig is None and trained_on == "self" else
                 {"rig": rig.fingerprint, "rig_n": self._sample_n(rig)})
        return stable_hash({"layout": self.layout_key(actor, layout, trained_on), "solver": solver.name,
                            "params": dict(solver.params),
                            "training_jitter_mm": self.training_jitter_mm if jitter_mm is None else jitter_mm, **extra})

    def cell_model_key(self, cell: Cell) -> str:
        return self.model_key(cell.actor, cell.layout, cell.solver, cell.trained_on, cell.model_rig,
                              self.training_jitter(cell))

    def cell_key(self, cell: Cell) -> str:
        # a model of another rig solves takes of many actors: the cell then names its actor too
        actor = {} if cell.model_rig is None and cell.trained_on == "self" else {"actor": cell.actor.fingerprint}
        return stable_hash({
            **actor, "model": self.cell_model_key(cell), "take": cell.take.fingerprint,
            "take_seconds": self.take_seconds if cell.take.path is None else None,
            "take_fps": self.take_fps if cell.take.path is None else None,
            "noise": list(cell.noise.models), "seed": cell.seed, "rate": self.rate, "solve_with": self.solve_with,
            "session": self.session if self.solve_with == "session" else None, "region": self.evaluate_region,
        })

    def _sample_n(self, actor: Source) -> int | None:
        return self.sample_vertices if actor.path is None else None


def stable_hash(obj: Any) -> str:
    """16 hex digits of the SHA-256 of ``obj`` as canonical JSON: the same parameters, the same name."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]




def _freeze(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _freeze(x)) for k, x in v.items()))
    return v


def _unfreeze(v: Any) -> Any:
    if isinstance(v, tuple) and v and all(isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], str) for x in v):
        return {k: _unfreeze(x) for k, x in v}
    if isinstance(v, tuple):
        return [_unfreeze(x) for x in v]
    return v


def file_fingerprint(path: Path) -> str:
    """SHA-256 of a file's bytes: a changed input file gives new cells, never stale ones."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


__all__ = ["Cell", "EMPIRICAL", "LayoutSpec", "MATCH_NOISE", "NoiseCondition", "OWN_RIG", "RomSpec", "STUDY_VERSION", "SolverSpec", "Source",
           "StudyConfig", "TRAINED_ON", "factor_axis", "factor_text", "file_fingerprint", "stable_hash"]
