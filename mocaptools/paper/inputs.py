"""What the paper run reads: its settings, the actors (rig + ROM) and the test takes, as the study's sources."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, LayoutError, ReadError
from ..study.inputs import load_actor, load_rom, load_take
from ..study.run import BLOCK_SECONDS  # the bootstrap's block length: the study's error blocks
from ..study.schema import MATCH_NOISE, NoiseCondition, RomSpec, SolverSpec, Source, StudyConfig, file_fingerprint


FORMAT_TAG = "mocaptools.paper"
FORMAT_VERSION = 2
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
class Actor:
    """One actor: a label (A, B, ...), its rig (a study :class:`~mocaptools.study.schema.Source` whose spec is
    the label) and its ROM."""

    label: str
    rig: Source
    rom: RomSpec
    rom_name: str = ""

    @property
    def rig_name(self) -> str:
        return self.rig.path.name if self.rig.path is not None else f"sample actor {self.rig.seed}"


@dataclass(frozen=True)
class Inputs:
    """The actors and the test takes (the same takes for every actor, conformed to each rig)."""

    actors: tuple[Actor, ...]
    takes: tuple[Source, ...]
    sample: bool = False


def take_name(take: Source) -> str:
    """A test take as the report names it: its file name, or what generated it."""
    return take.path.name if take.path is not None else f"synthetic performance (seed {take.seed})"


def _file(path: str | Path, what: str, spec: str | None = None) -> Source:
    p = Path(path)
    if not p.is_file():
        raise ReadError(f"{p}: no such {what} file")
    return Source(spec or str(p), p, None, f"file:{file_fingerprint(p)}")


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
    n = 4 if sample else len(rigs)
    labels = actor_labels(n)
    if sample:
        rig_sources = [Source(lab, None, k, f"sample:{k}:v{SAMPLE_VERSION}") for k, lab in enumerate(labels)]
    else:
        resolved = [str(Path(r).resolve()) for r in rigs]
        dup = sorted({r for r in resolved if resolved.count(r) > 1})
        if dup:
            raise ConfigError(f"{dup[0]}: the same rig is given twice (each actor needs its own rig file)")
        rig_sources = [_file(r, "rig", lab) for r, lab in zip(rigs, labels)]
    if len(roms) not in (0, 1, n):
        raise ConfigError(f"{len(roms)} ROM files for {n} actors: give none (synthetic ROMs), one for all, or one per rig")
    rom_specs: list[tuple[RomSpec, str]] = []
    for i in range(n):
        if roms:
            f = _file(roms[0] if len(roms) == 1 else roms[i], "ROM curve")
            rom_specs.append((RomSpec(settings.rom_seconds, settings.rom_fps, 0, f.path, f.fingerprint), str(f.path)))
        else:
            s = derive_seed(settings.seed, "rom", i)
            rom_specs.append((RomSpec(settings.rom_seconds, settings.rom_fps, s),
                              f"synthetic ROM {settings.rom_seconds:g} s (seed {s})"))
    if takes:
        take_sources = [_file(t, "take curve") for t in takes]
    else:
        take_sources = [Source(f"performance:{s}", None, s, f"performance:{s}")
                        for s in (derive_seed(settings.seed, "take", t) for t in range(settings.n_synthetic_takes))]
    roms_fp = {r.fingerprint: name for r, name in rom_specs if r.path is not None}
    for t in take_sources:
        if t.fingerprint in roms_fp:
            raise ConfigError(f"{t.path}: this test take is the ROM {roms_fp[t.fingerprint]}: the ROM is for "
                              "training only (§3.2), give other takes")
    actors = tuple(Actor(lab, r, rom, name) for lab, r, (rom, name) in zip(labels, rig_sources, rom_specs))
    return Inputs(actors, tuple(take_sources), bool(sample))


def derive_seed(seed: int, *parts: Any) -> int:
    """A seed for one piece of work, from the run's seed and names (independent of the order of work)."""
    h = hashlib.blake2b(repr((int(seed),) + tuple(parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") % (2**31 - 1)


def base_config(inputs: Inputs, settings: PaperSettings, root: Path | None = None) -> StudyConfig:
    """The study every figure's sweep starts from: the actors (each with its ROM), the pooled test takes, the
    solvers, one noise condition per jitter level, learned solvers trained with the cell's jitter, errors over
    every vertex (eq. 5); no layouts yet (each figure adds its own)."""
    from ..simulate.noise import from_settings

    noise = []
    for j in settings.jitters_mm:
        canon = json.dumps(from_settings({"name": "jitter", "sigma_mm": j}).settings(), sort_keys=True)
        noise.append(NoiseCondition((canon,), (("jitter.sigma_mm", j),)))
    solvers = [SolverSpec(s, tuple(sorted(settings.solver_params.get(s, {}).items()))) for s in settings.solvers]
    return StudyConfig(
        path=Path(root or ".") / MANIFEST, name="paper", actors=[a.rig for a in inputs.actors],
        takes=list(inputs.takes), rom=RomSpec(settings.rom_seconds, settings.rom_fps, settings.seed), layouts=[],
        solvers=solvers, noise=noise, seeds=[settings.seed], take_seconds=settings.take_seconds, take_fps=30.0,
        sample_vertices=settings.sample_vertices, solve_with="direct", evaluate_region=None,
        training_jitter_mm=MATCH_NOISE, roms={a.rig.spec: a.rom for a in inputs.actors},
        per_vertex=[inputs.actors[0].rig.spec])


def load_rig(actor: Actor, settings: PaperSettings):
    """The actor's rig (the study's loader)."""
    return load_actor(actor.rig, settings.sample_vertices)


def check_actors(inputs: Inputs, settings: PaperSettings) -> list[Any]:
    """Load every rig, ROM and take; check the rigs share one topology, shape set and the 68 landmarks; returns the rigs."""
    cfg = base_config(inputs, settings)
    rigs = [load_rig(a, settings) for a in inputs.actors]
    first, fa = rigs[0], inputs.actors[0]
    for a, r in zip(inputs.actors, rigs):
        load_rom(cfg, r, a.rig)
        for t in inputs.takes:
            load_take(cfg, t, r)
    for a, r in zip(inputs.actors, rigs):
        lm = r.landmarks.get("multipie68")
        if lm is None or len(lm) != 68:
            raise LayoutError(f"{a.rig_name}: rig has no 68 'multipie68' landmarks, needed to place the STAR and MAN sets")
        if r.n_vertices != first.n_vertices or r.n_triangles != first.n_triangles or not np.array_equal(r.triangles, first.triangles):
            raise LayoutError(
                f"{a.rig_name}: {r.n_vertices} vertices / {r.n_triangles} triangles, {fa.rig_name}: {first.n_vertices} / "
                f"{first.n_triangles}: the actors must share one mesh topology (layouts are placed on every actor)"
            )
        if list(r.shape_names) != list(first.shape_names):
            raise LayoutError(f"{a.rig_name}: its blendshapes differ from those of {fa.rig_name} (the actors must share one shape set)")
    return rigs


