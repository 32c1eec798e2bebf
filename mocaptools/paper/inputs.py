"""What the paper run reads: its settings, the actors (rig + ROM) and the test takes, loaded once per process."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, LayoutError, ReadError


FORMAT_TAG = "mocaptools.paper"
CELL_FORMAT = "mocaptools.paper.cell"
FORMAT_VERSION = 1
MANIFEST = "paper.json"

STAR_SETS = ("mpeg4-53", "facerobot35-like", "signcom41-like", "sign3d60-like")
MAN_SETS = ("man15-like", "man30-like", "man46-like", "man62-like")
DEFAULT_COUNTS = (10, 15, 20, 30, 40, 60)
DEFAULT_JITTERS_MM = (0.0, 0.1, 0.5)
#: What ``--quick`` changes (the solvers' own defaults otherwise).
QUICK = {"marker_counts": (10, 30, 50), "rom_seconds": 20.0, "take_seconds": 8.0, "n_synthetic_takes": 1,
         "solver_params": {"gp": {"n_subsample": 100}, "sogp": {"capacity": 50}}}
#: Relative difference below which two errors count as the same, whatever the statistics say.
SAME_RATIO = 0.10
#: Errors (mm) below this (1 µm, far below any capture's noise) are negligible: all equal.
NEGLIGIBLE_MM = 1e-3
N_BOOTSTRAP = 400
#: Fig. 8 compares a set with K-means at the same count, interpolated inside the sweep, or at the sweep's end
#: when that is at most this many markers away (62 vs 60); sets further outside are not compared.
NEAREST_MARKERS = 3
#: Bootstrap block length, seconds of test frames.
BLOCK_SECONDS = 1.0
#: Rough relative cost of the solvers (longest first, to balance the workers).
_COST = {"gp": 5, "prior": 4, "sogp": 3, "lsq": 1, "ridge": 1}

Progress = Callable[[str, int, int], None]


# -- settings and inputs ------------------------------------------------------------------------


@dataclass(frozen=True)
class PaperSettings:
    """What to run.

    Parameters
    ----------
    solvers : tuple of str
        Names in the ``mocaptools.solvers`` group; empty = every registered solver.
    marker_counts : tuple of int
        K-means sizes of Figs. 7 and 8.
    jitters_mm : tuple of float
        Marker jitter levels, mm (Gaussian, per axis).
    rom_seconds, rom_fps : float
        Length and rate of the synthetic ROM (ignored with ROM files).
    take_seconds : float
        Length of each synthetic test take (ignored with take files).
    n_synthetic_takes : int
        Synthetic test takes when no take file is given.
    seed : int
        Seeds ROMs, synthetic takes, K-means, jitter and the bootstrap.
    solver_params : dict
        ``{solver: {param: value}}`` passed to the solvers.
    jobs : int
        Worker processes (1 = in this process).
    sample_vertices : int
        Vertex count of the sample actors.
    """

    solvers: tuple[str, ...] = ()
    marker_counts: tuple[int, ...] = DEFAULT_COUNTS
    jitters_mm: tuple[float, ...] = DEFAULT_JITTERS_MM
    rom_seconds: float = 100.0
    rom_fps: float = 30.0
    take_seconds: float = 20.0
    n_synthetic_takes: int = 2
    seed: int = 0
    solver_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    jobs: int = 2
    sample_vertices: int = 3000

    @classmethod
    def quick(cls, **overrides: Any) -> "PaperSettings":
        """The CI-sized settings (:data:`QUICK`), with ``overrides`` on top (quick solver settings only for solvers run)."""
        values = QUICK | overrides
        if overrides.get("solvers") and "solver_params" not in overrides:
            values["solver_params"] = {k: v for k, v in QUICK["solver_params"].items() if k in overrides["solvers"]}
        return cls(**values)

    def checked(self) -> "PaperSettings":
        """These settings validated, with the solver list filled in; :class:`ConfigError` otherwise."""
        from .. import registry

        known = registry.names("mocaptools.solvers")
        solvers = tuple(dict.fromkeys(self.solvers)) or tuple(known)
        bad = [s for s in solvers if s not in known]
        if bad:
            raise ConfigError(f"unknown solver {bad[0]!r}: registered solvers are {', '.join(known)}")
        counts = tuple(sorted(set(int(k) for k in self.marker_counts)))
        if not counts or counts[0] < 1:
            raise ConfigError(f"marker counts must be positive integers, got {list(self.marker_counts)}")
        jit = tuple(sorted(set(float(j) for j in self.jitters_mm)))
        if not jit or jit[0] < 0 or not np.all(np.isfinite(jit)):
            raise ConfigError(f"jitter levels must be millimetres >= 0, got {list(self.jitters_mm)}")
        for name, value, low in (("ROM seconds", self.rom_seconds, 0), ("ROM fps", self.rom_fps, 0),
                                 ("take seconds", self.take_seconds, 0)):
            if not np.isfinite(value) or value <= low:
                raise ConfigError(f"{name} must be a positive number, got {value}")
        if self.n_synthetic_takes < 1 or self.jobs < 1 or self.seed < 0:
            raise ConfigError("synthetic takes and jobs must be >= 1 and the seed >= 0")
        unused = sorted(set(self.solver_params) - set(solvers))
        if unused:
            raise ConfigError(f"parameters given for solver {unused[0]!r}, which is not run")
        return replace(self, solvers=solvers, marker_counts=counts, jitters_mm=jit)


@dataclass(frozen=True)
class Source:
    """A rig, ROM or take: a file (``path``) or generated (``seed``); ``fingerprint`` identifies its content."""

    path: str | None
    seed: int | None
    fingerprint: str
    name: str


@dataclass(frozen=True)
class Actor:
    """One actor: a label (A, B, ...), its rig and its ROM."""

    label: str
    rig: Source
    rom: Source


@dataclass(frozen=True)
class Inputs:
    """The actors and the test takes (the same takes for every actor, conformed to each rig)."""

    actors: tuple[Actor, ...]
    takes: tuple[Source, ...]
    sample: bool = False


def _file_source(path: str | Path, what: str) -> Source:
    p = Path(path)
    if not p.is_file():
        raise ReadError(f"{p}: no such {what} file")
    h = hashlib.blake2b(digest_size=10)
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return Source(str(p), None, f"file:{h.hexdigest()}", p.name)


def actor_labels(n: int) -> list[str]:
    """A, B, C, ... (A1, B1, ... after Z)."""
    letters = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    return [letters[i % 26] + (str(i // 26) if i >= 26 else "") for i in range(n)]


def make_inputs(rigs: Sequence[str | Path] = (), *, roms: Sequence[str | Path] = (), takes: Sequence[str | Path] = (),
                sample: bool = False, settings: PaperSettings = PaperSettings()) -> Inputs:
    """Check and fingerprint the inputs: rig files (or 4 sample actors), ROM files (none, one, or one per rig), takes."""
    from ..sample import SAMPLE_VERSION

    if sample and rigs:
        raise ConfigError("give rig files or --sample, not both")
    if not sample and not rigs:
        raise ConfigError("no actors: give rig files (--rigs A.glb B.glb ...) or --sample")
    if sample:
        rig_sources = [Source(None, k, f"sample:{k}:{settings.sample_vertices}:{SAMPLE_VERSION}", f"sample actor {k}")
                       for k in range(4)]
    else:
        resolved = [str(Path(r).resolve()) for r in rigs]
        dup = sorted({r for r in resolved if resolved.count(r) > 1})
        if dup:
            raise ConfigError(f"{dup[0]}: the same rig is given twice (each actor needs its own rig file)")
        rig_sources = [_file_source(r, "rig") for r in rigs]
    n = len(rig_sources)
    if len(roms) not in (0, 1, n):
        raise ConfigError(f"{len(roms)} ROM files for {n} actors: give none (synthetic ROMs), one for all, or one per rig")
    labels = actor_labels(n)
    if roms:
        rom_files = [_file_source(r, "ROM curve") for r in roms]
        rom_sources = rom_files * n if len(rom_files) == 1 else rom_files
    else:
        rom_sources = []
        for i in range(n):
            s = derive_seed(settings.seed, "rom", i)
            rom_sources.append(Source(None, s, f"synth.rom:{settings.rom_seconds}:{settings.rom_fps}:{s}",
                                      f"synthetic ROM {settings.rom_seconds:g} s (seed {s})"))
    if takes:
        take_sources = [_file_source(t, "take curve") for t in takes]
    else:
        take_sources = []
        for t in range(settings.n_synthetic_takes):
            s = derive_seed(settings.seed, "take", t)
            take_sources.append(Source(None, s, f"synth.performance:{settings.take_seconds}:{s}",
                                       f"synthetic performance {settings.take_seconds:g} s (seed {s})"))
    roms_fp = {r.fingerprint: r for r in rom_sources}
    for t in take_sources:
        if t.fingerprint in roms_fp:
            raise ConfigError(f"{t.path}: this test take is the ROM {roms_fp[t.fingerprint].path}: the ROM is for "
                              "training only (§3.2), give other takes")
    actors = tuple(Actor(lab, r, m) for lab, r, m in zip(labels, rig_sources, rom_sources))
    return Inputs(actors, tuple(take_sources), bool(sample))


def derive_seed(seed: int, *parts: Any) -> int:
    """A seed for one piece of work, from the run's seed and names (independent of the order of work)."""
    h = hashlib.blake2b(repr((int(seed),) + tuple(parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") % (2**31 - 1)


def _hash(obj: Any) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=10).hexdigest()


# -- loading (memoised per process: workers keep rigs across tasks) ------------------------------

_MEMO: dict[tuple[Any, ...], Any] = {}


def load_rig(source: Source, settings: PaperSettings):
    """The actor's rig (a file, or ``make_sample_rig(seed=k)``)."""
    key = ("rig", source.fingerprint)
    if key not in _MEMO:
        if source.path is None:
            from ..sample import make_sample_rig

            rig = make_sample_rig(seed=int(source.seed), n_vertices_hint=settings.sample_vertices)
        else:
            from .. import io

            rig = io.read_rig(source.path)
        _MEMO[key] = rig
    return _MEMO[key]


def load_rom(actor: Actor, rig, settings: PaperSettings):
    """The actor's ROM curves in its rig's shapes."""
    key = ("rom", actor.rig.fingerprint, actor.rom.fingerprint)
    if key not in _MEMO:
        if actor.rom.path is None:
            from .. import synth

            rom = synth.rom(rig.shape_names, seconds=settings.rom_seconds, fps=settings.rom_fps, seed=int(actor.rom.seed))
        else:
            from .. import io

            rom = io.read_curves(actor.rom.path).conform(rig.shape_names, source=actor.rom.path)
        _MEMO[key] = rom
    return _MEMO[key]


def load_takes(inputs: Inputs, actor: Actor, rig, settings: PaperSettings) -> list[Any]:
    """The test takes in the actor's rig shapes."""
    key = ("takes", actor.rig.fingerprint, tuple(t.fingerprint for t in inputs.takes))
    if key not in _MEMO:
        out = []
        for t in inputs.takes:
            if t.path is None:
                from .. import synth

                c = synth.performance(rig.shape_names, seconds=settings.take_seconds, fps=30.0, seed=int(t.seed))
            else:
                from .. import io

                c = io.read_curves(t.path).conform(rig.shape_names, source=t.path)
            out.append(c)
        _MEMO[key] = out
    return _MEMO[key]


def check_actors(inputs: Inputs, settings: PaperSettings) -> list[Any]:
    """Load every rig, ROM and take; check the rigs share one topology, shape set and the 68 landmarks; returns the rigs."""
    rigs = [load_rig(a.rig, settings) for a in inputs.actors]
    first, fa = rigs[0], inputs.actors[0]
    for a, r in zip(inputs.actors, rigs):
        load_rom(a, r, settings)
        load_takes(inputs, a, r, settings)
    for a, r in zip(inputs.actors, rigs):
        lm = r.landmarks.get("multipie68")
        if lm is None or len(lm) != 68:
            raise LayoutError(f"{a.rig.name}: rig has no 68 'multipie68' landmarks, needed to place the STAR and MAN sets")
        if r.n_vertices != first.n_vertices or r.n_triangles != first.n_triangles or not np.array_equal(r.triangles, first.triangles):
            raise LayoutError(
                f"{a.rig.name}: {r.n_vertices} vertices / {r.n_triangles} triangles, {fa.rig.name}: {first.n_vertices} / "
                f"{first.n_triangles}: the actors must share one mesh topology (layouts are placed on every actor)"
            )
        if list(r.shape_names) != list(first.shape_names):
            raise LayoutError(f"{a.rig.name}: its blendshapes differ from those of {fa.rig.name} (the actors must share one shape set)")
    return rigs


