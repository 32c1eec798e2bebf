"""The paper as one run: Reverdy, Gibet & Larboulette (MIG 2015), Figs. 4 to 8.

Per actor (a rig; actors share one topology, like the paper's A, B, C, D):
a range-of-motion (ROM) take trains every solver on virtual markers of
every layout placed on that actor, and the test takes (real curves conformed
to the rig, or synthetic performances) are solved from virtual markers with
seeded Gaussian jitter. The error of a cell is pooled over every frame of
every test take (§3.2); the ROM is never a test frame.

Experiments
-----------
- **Fig. 4**: the STAR sets (``mpeg4-53``, ``facerobot35-like``,
  ``signcom41-like``, ``sign3d60-like``) on every actor.
- **Fig. 5**: per-vertex error heat maps on the first actor (STAR, MAN and
  the K-means set nearest 30 markers), best solver per jitter level; drawn
  from the Fig. 4/6/7/8 cells, no experiment of its own.
- **Fig. 6**: the MAN sets 62/46/30/15 on every actor (RMSE vs number of markers).
- **Fig. 7**: K-means trained on one actor (A on A, B on B) vs on the other
  actors combined (B+C+D: their ROMs concatenated, §6.2), evaluated on A and
  B, RMSE vs number of markers. The combined set is every actor but the
  first; Fig. 7 needs at least 3 actors (A and two or more to combine) and is
  skipped with a note otherwise.
- **Fig. 8**: STAR vs MAN vs K-means from the combined actors (every actor
  but the first; the first actor alone when it is the only one) on all actors.

Every cell is one (actor, layout, solver, jitter). A cell whose solver fails
(a :class:`~mocaptools.errors.MocapError`, or a numerical error such as a
LAPACK non-convergence) is stored with its error, shown in the report, and
computed again on the next run; the other cells go on. A cell shared by two
figures (a STAR set in Figs. 4 and 8, K-means from B+C+D in Figs. 7 and 8) is
computed once. The K-means layout from combined actors is placed on every
actor (markers are triangles + barycentric coordinates, so they transfer
between rigs of one topology); STAR and MAN sets are placed on each actor
from its landmarks.

Jitter
------
Learned solvers (``sogp``, ``gp``, ``ridge``) are trained on ROM markers with
the same jitter as the test markers (the ROM is captured by the same system);
rig-aware solvers (``lsq``, ``prior``) take their marker basis from the rig,
so one model serves every jitter level. At jitter 0 on an exactly linear rig,
every layout with ``3K ≥ L`` independent marker coordinates can be solved
exactly, so the noise-free experiment mostly shows float rounding: the
findings are stated per jitter level.

Findings rule
-------------
Two cells of one actor, solver and jitter (same test frames) are *the same*
unless their vertex RMS differ by more than :data:`SAME_RATIO` (10 %) *and*
the 95 % paired block-bootstrap interval of their ratio (blocks of one
second of test frames, :data:`N_BOOTSTRAP` resamples, seeded) excludes 1;
two errors both below :data:`NEGLIGIBLE_MM` (1 µm) are the same. See
:func:`compare`.

Files in REPORT_DIR
-------------------
``paper.json`` (settings, inputs, runs), ``layouts/*.json`` (every layout,
reused on a rerun), ``cells/ACTOR/LAYOUT/SOLVER_jJITTER.json`` (one per cell,
written atomically as it finishes, so an interrupted run resumes: a cell is
reused when its ``signature`` — a hash of everything that determines it —
matches), ``results.csv`` (every number, one row per figure and cell),
``findings.csv``, ``fig4_star_jJ.png``, ``fig5_heatmaps_jJ.png`` (per-vertex
errors of the first actor's cells, kept as ``cells/…/SOLVER_jJITTER.npy``),
``fig6_man_jJ.png``,
``fig7_kmeans_training_jJ.png``, ``fig8_comparison_jJ.png`` and ``report.md``.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, LayoutError, MocapError, ReadError
from .markers import jitter as add_jitter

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
        from . import registry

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
    from .sample import SAMPLE_VERSION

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
            from .sample import make_sample_rig

            rig = make_sample_rig(seed=int(source.seed), n_vertices_hint=settings.sample_vertices)
        else:
            from . import io

            rig = io.read_rig(source.path)
        _MEMO[key] = rig
    return _MEMO[key]


def load_rom(actor: Actor, rig, settings: PaperSettings):
    """The actor's ROM curves in its rig's shapes."""
    key = ("rom", actor.rig.fingerprint, actor.rom.fingerprint)
    if key not in _MEMO:
        if actor.rom.path is None:
            from . import synth

            rom = synth.rom(rig.shape_names, seconds=settings.rom_seconds, fps=settings.rom_fps, seed=int(actor.rom.seed))
        else:
            from . import io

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
                from . import synth

                c = synth.performance(rig.shape_names, seconds=settings.take_seconds, fps=30.0, seed=int(t.seed))
            else:
                from . import io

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


# -- the plan ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LayoutPlan:
    """One layout of the experiments.

    ``placed_on`` is the actor an empirical set is placed on (its id then
    ends in ``@ACTOR``); K-means layouts are fitted on ``trained_on`` and used
    on every actor.
    """

    id: str
    group: str  # "STAR", "MAN" or "K-means"
    name: str
    n_markers: int
    trained_on: tuple[str, ...] = ()
    placed_on: str | None = None

    @property
    def label(self) -> str:
        if self.group == "K-means":
            return f"K-means{self.n_markers}_{'+'.join(self.trained_on)}"
        return self.name


@dataclass(frozen=True)
class CellPlan:
    """One (actor, layout, solver, jitter) and the figures it appears in."""

    actor: str
    layout: LayoutPlan
    solver: str
    jitter_mm: float
    figures: tuple[str, ...]

    @property
    def key(self) -> tuple[str, str, str, float]:
        return (self.actor, self.layout.id, self.solver, self.jitter_mm)

    def path(self, root: Path) -> Path:
        return root / "cells" / self.actor / self.layout.id / f"{self.solver}_j{self.jitter_mm:g}.json"


@dataclass
class Plan:
    """Every cell of every figure, and why a figure was left out."""

    cells: dict[tuple[str, str, str, float], CellPlan]
    layouts: dict[str, LayoutPlan]
    combined: tuple[str, ...]
    notes: list[str] = field(default_factory=list)

    def figure(self, fig: str) -> list[CellPlan]:
        return [c for c in self.cells.values() if fig in c.figures]


def make_plan(inputs: Inputs, settings: PaperSettings) -> Plan:
    """The cells of Figs. 4, 6, 7 and 8 (deduplicated) for these actors and settings."""
    from .layout import empirical

    labels = [a.label for a in inputs.actors]
    combined = tuple(labels[1:]) if len(labels) >= 2 else tuple(labels[:1])
    sizes = {n: empirical.definition(n).n_markers for n in STAR_SETS + MAN_SETS}
    layouts: dict[str, LayoutPlan] = {}
    cells: dict[tuple[str, str, str, float], CellPlan] = {}
    notes: list[str] = []

    def empirical_plan(group: str, name: str, actor: str) -> LayoutPlan:
        lp = LayoutPlan(f"{name}@{actor}", group, name, sizes[name], (), actor)
        return layouts.setdefault(lp.id, lp)

    def kmeans_plan(k: int, trained_on: tuple[str, ...]) -> LayoutPlan:
        lp = LayoutPlan(f"kmeans{k}-{''.join(trained_on)}", "K-means", f"kmeans{k}", k, trained_on)
        return layouts.setdefault(lp.id, lp)

    def add(fig: str, actor: str, lp: LayoutPlan) -> None:
        for s in settings.solvers:
            for j in settings.jitters_mm:
                key = (actor, lp.id, s, j)
                old = cells.get(key)
                figs = (old.figures if old else ()) + ((fig,) if not old or fig not in old.figures else ())
                cells[key] = CellPlan(actor, lp, s, j, figs)

    for a in labels:
        for name in STAR_SETS:
            add("fig4", a, empirical_plan("STAR", name, a))
    for a in labels:
        for name in MAN_SETS:
            add("fig6", a, empirical_plan("MAN", name, a))
    if len(labels) >= 3:
        for a in labels[:2]:
            for k in settings.marker_counts:
                add("fig7", a, kmeans_plan(k, (a,)))
                add("fig7", a, kmeans_plan(k, combined))
    else:
        notes.append(f"Fig. 7 skipped: it compares K-means trained on one actor with K-means trained on several combined "
                     f"(the paper's B+C+D), which needs at least 3 actors; {len(labels)} given.")
    for a in labels:
        for name in STAR_SETS + MAN_SETS:
            add("fig8", a, empirical_plan("STAR" if name in STAR_SETS else "MAN", name, a))
        for k in settings.marker_counts:
            add("fig8", a, kmeans_plan(k, combined))
    return Plan(cells, layouts, combined, notes)


# -- layouts -----------------------------------------------------------------------------------------


def _definitions_hash() -> str:
    from .layout.empirical import DATA

    return _hash({p.name: p.read_text(encoding="utf-8") for p in sorted(DATA.glob("*.toml"))})


def layout_signature(lp: LayoutPlan, inputs: Inputs, settings: PaperSettings) -> str:
    """Hash of everything that determines a layout."""
    by = {a.label: a for a in inputs.actors}
    if lp.group == "K-means":
        return _hash({"method": "kmeans", "k": lp.n_markers, "seed": settings.seed,
                      "trained_on": [(by[a].rig.fingerprint, by[a].rom.fingerprint) for a in lp.trained_on]})
    return _hash({"method": "empirical", "name": lp.name, "rig": by[lp.placed_on].rig.fingerprint,
                  "definitions": _definitions_hash()})


def build_layouts(plan: Plan, inputs: Inputs, settings: PaperSettings, root: Path,
                  progress: Progress | None = None) -> dict[str, Any]:
    """Every planned layout, fitted or placed once and cached in ``root/layouts/ID.json``."""
    from .layout import empirical
    from .layout.core import Layout
    from .layout.kmeans import KMeansLayout
    from .files import read_result

    by = {a.label: a for a in inputs.actors}
    out: dict[str, Any] = {}
    todo = list(plan.layouts.values())
    for i, lp in enumerate(todo):
        if progress:
            progress("layouts", i, len(todo))
        path = root / "layouts" / f"{lp.id}.json"
        sig = layout_signature(lp, inputs, settings)
        data = read_result(path)
        if data is not None and data.get("paper", {}).get("signature") == sig:
            out[lp.id] = Layout.from_dict(data, source=str(path))
            continue
        if lp.group == "K-means":
            actors = [by[a] for a in lp.trained_on]
            rigs = [load_rig(a.rig, settings) for a in actors]
            roms = [load_rom(a, r, settings) for a, r in zip(actors, rigs)]
            layout = KMeansLayout(lp.n_markers, random_state=settings.seed).fit(rigs, roms).layout_
            layout.name = lp.label
        else:
            rig = load_rig(by[lp.placed_on].rig, settings)
            layout = empirical.place(lp.name, rig, check_spacing=False)
            try:
                empirical.check_layout_spacing(layout, rig, empirical.definition(lp.name).min_spacing_mm)
            except LayoutError as exc:
                layout.provenance["spacing_warning"] = str(exc)
        layout.save(path, extra={"paper": {"signature": sig, "plan": asdict(lp)}})
        out[lp.id] = layout
    if progress:
        progress("layouts", len(todo), len(todo))
    for lid, layout in out.items():
        warn = layout.provenance.get("spacing_warning")
        if warn:
            plan.notes.append(f"actor {plan.layouts[lid].placed_on}: {warn} (placed anyway: the experiment puts "
                              "markers on the skin whatever their spacing).")
    return out


# -- cells ------------------------------------------------------------------------------------------


def cell_signature(cell: CellPlan, layout, inputs: Inputs, settings: PaperSettings) -> str:
    """Hash of everything that determines a cell's numbers."""
    actor = next(a for a in inputs.actors if a.label == cell.actor)
    return _hash({"format": CELL_FORMAT, "version": FORMAT_VERSION, "rig": actor.rig.fingerprint,
                  "rom": actor.rom.fingerprint, "takes": [t.fingerprint for t in inputs.takes],
                  "markers": layout.to_dict()["markers"], "solver": cell.solver,
                  "params": settings.solver_params.get(cell.solver, {}), "jitter_mm": cell.jitter_mm,
                  "seed": settings.seed})


@dataclass(frozen=True)
class _Task:
    """The cells of one (actor, layout, solver): one model per jitter, or one for all (rig-aware solvers)."""

    actor: Actor
    layout: Any
    layout_plan: LayoutPlan
    solver: str
    cells: tuple[tuple[float, str, str], ...]  # (jitter, cell path, signature)
    inputs: Inputs
    settings: PaperSettings
    per_vertex: bool = False  # also keep the per-vertex errors (the heat-map actor, Fig. 5)


def _run_task(task: _Task) -> list[dict[str, Any]]:
    """Train, solve and measure the cells of a task; each result file is written as soon as it is known."""
    from threadpoolctl import threadpool_limits

    from .files import write_json

    results = []
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shared_model = None
        for jitter, path, sig in task.cells:
            result, shared_model = _run_cell(task, jitter, sig, shared_model)
            per_vertex = result.pop("_per_vertex_mm", None)
            if per_vertex is not None:
                _write_per_vertex(Path(path), per_vertex)
            write_json(Path(path), result)
            results.append(result)
    return results


def _run_cell(task: _Task, jitter: float, signature: str, shared_model: Any) -> tuple[dict[str, Any], Any]:
    from .evaluate import evaluate, frame_errors
    from .solve.model import is_rig_aware, train_model

    s = task.settings
    lp = task.layout_plan
    result: dict[str, Any] = {
        "format": CELL_FORMAT, "version": FORMAT_VERSION, "signature": signature, "actor": task.actor.label,
        "rig": task.actor.rig.name, "layout": lp.id, "layout_label": lp.label, "group": lp.group,
        "trained_on": list(lp.trained_on), "n_markers": len(task.layout), "solver": task.solver, "jitter_mm": jitter,
    }
    t0 = time.perf_counter()
    try:
        rig = load_rig(task.actor.rig, s)
        rom = load_rom(task.actor, rig, s)
        takes = load_takes(task.inputs, task.actor, rig, s)
        model = shared_model
        if model is None:
            model = train_model(rig, task.layout, rom, solver=task.solver, params=s.solver_params.get(task.solver),
                                jitter_mm=jitter, seed=derive_seed(s.seed, "train", task.actor.label, lp.id, jitter))
        rig_aware = is_rig_aware(model.solver)
        result["train_jitter_mm"] = 0.0 if rig_aware else jitter
        t1 = time.perf_counter()
        truth, est, per_take, blocks, block_frames = [], [], [], [], []
        for i, (take, src) in enumerate(zip(takes, task.inputs.takes)):
            Wt = take.weights
            P = task.layout.tracks(rig, Wt)
            if jitter > 0:
                rng = np.random.default_rng(derive_seed(s.seed, "test", task.actor.label, lp.id, jitter, i))
                P = add_jitter(P, jitter, rng)
            W = model.predict(P, source=src.name)
            dW = Wt - W
            sq = frame_errors(rig, dW) ** 2 * rig.n_vertices * 1e6  # Σ_p ‖e_np‖² per frame, mm²
            step = max(1, int(round(BLOCK_SECONDS * take.fps)))
            starts = np.arange(0, len(sq), step)
            blocks += np.add.reduceat(sq, starts).tolist() if len(sq) else []
            block_frames += np.diff(np.append(starts, len(sq))).tolist() if len(sq) else []
            per_take.append({"name": src.name, "frames": int(len(sq)),
                             "vertex_rms_mm": float(np.sqrt(sq.sum() / max(len(sq), 1) / rig.n_vertices))})
            truth.append(Wt)
            est.append(W)
        ev = evaluate(rig, np.vstack(truth), np.vstack(est))
        result["metrics"] = {"vertex_rms_mm": ev.vertex_rms_mm, "mesh_rmse_mm": ev.mesh_rmse_mm,
                             "max_vertex_rms_mm": ev.max_vertex_rms_mm, "weight_rmse": ev.weight_rmse,
                             "frame_rms_p95_mm": ev.frame_rms_mm["p95"], "regions_mm": ev.regions_mm}
        result["n_frames"], result["n_vertices"] = ev.n_frames, ev.n_vertices
        result["takes"] = per_take
        result["blocks"] = {"frames": block_frames, "sq_sums_mm2": blocks}
        result["seconds"] = {"train": round(t1 - t0, 4), "solve": round(time.perf_counter() - t1, 4)}
        if task.per_vertex:
            result["_per_vertex_mm"] = ev.per_vertex_mm.astype(np.float32)
        shared_model = model if rig_aware else None
    except (MocapError, np.linalg.LinAlgError, ArithmeticError, ValueError) as exc:
        kind = "" if isinstance(exc, MocapError) else f"{type(exc).__name__}: "
        result["error"] = f"{lp.label} on {task.actor.label}, {task.solver}, {jitter:g} mm: {kind}{exc}"
        result["seconds"] = {"train": round(time.perf_counter() - t0, 4), "solve": 0.0}
    return result, shared_model


def per_vertex_path(cell_path: Path) -> Path:
    """Where a cell's per-vertex RMS errors (mm, float32 ``.npy``) are kept: next to its JSON."""
    return Path(cell_path).with_suffix(".npy")


def _write_per_vertex(cell_path: Path, values: np.ndarray) -> None:
    from .io import atomic_path

    with atomic_path(per_vertex_path(cell_path)) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(values, dtype=np.float32), allow_pickle=False)


def _read_per_vertex(cell_path: Path, n_vertices: int) -> np.ndarray | None:
    try:
        v = np.load(per_vertex_path(cell_path), allow_pickle=False)
    except (OSError, ValueError):
        return None
    return v.astype(np.float64) if v.shape == (n_vertices,) else None


# -- running ----------------------------------------------------------------------------------------


@dataclass
class PaperRun:
    """What one :func:`run_paper` call did."""

    root: Path
    n_cells: int
    computed: int
    reused: int
    seconds: float
    report: Path
    findings: list["Finding"]
    notes: list[str]
    cells: dict[tuple[str, str, str, float], dict[str, Any]] = field(repr=False, default_factory=dict)

    @property
    def failed(self) -> list[str]:
        """The errors of the cells that failed (computed again on the next run)."""
        return [r["error"] for r in self.cells.values() if "error" in r]


def prepare(root: Path) -> None:
    """Make REPORT_DIR; refuse a file, or a folder with ``cells/`` that is not a paper report."""
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: exists and is not a folder")
    if (root / "cells").exists() and not (root / MANIFEST).is_file():
        raise ConfigError(f"{root}: holds cells/ but no {MANIFEST}: not a paper report folder, choose another -o")
    root.mkdir(parents=True, exist_ok=True)


def run_paper(inputs: Inputs, root: str | Path, settings: PaperSettings = PaperSettings(), *,
              progress: Progress | None = None) -> PaperRun:
    """Run (or resume) every experiment into ``root`` and write the report.

    Parameters
    ----------
    inputs : Inputs
        From :func:`make_inputs`.
    root : path
        REPORT_DIR (see the module docstring for its files).
    settings : PaperSettings
    progress : callable(stage, done, total), optional
        Called for the stages ``"layouts"`` and ``"cells"``.
    """
    from .files import read_result, write_json

    t0 = time.perf_counter()
    settings = settings.checked()
    root = Path(root)
    check_actors(inputs, settings)
    prepare(root)
    plan = make_plan(inputs, settings)
    manifest = _manifest(inputs, settings, plan, read_result(root / MANIFEST))
    write_json(root / MANIFEST, manifest)
    layouts = build_layouts(plan, inputs, settings, root, progress)

    by_actor = {a.label: a for a in inputs.actors}
    heat = inputs.actors[0].label
    done: dict[tuple[str, str, str, float], dict[str, Any]] = {}
    groups: dict[tuple[str, str, str], list[tuple[float, str, str]]] = defaultdict(list)
    for key, c in plan.cells.items():
        layout = layouts[c.layout.id]
        sig = cell_signature(c, layout, inputs, settings)
        old = read_result(c.path(root))
        kept = c.actor != heat or per_vertex_path(c.path(root)).is_file()
        if old is not None and old.get("signature") == sig and "error" not in old and kept:
            done[key] = old
        else:
            groups[(c.actor, c.layout.id, c.solver)].append((c.jitter_mm, str(c.path(root)), sig))
    reused = len(done)
    tasks = [_Task(by_actor[a], layouts[lid], plan.layouts[lid], s, tuple(sorted(cells)), inputs, settings, a == heat)
             for (a, lid, s), cells in groups.items()]
    tasks.sort(key=lambda t: (-_COST.get(t.solver, 2), t.layout_plan.id, t.actor.label))
    total = len(plan.cells)
    if progress:
        progress("cells", reused, total)
    for results in _execute(tasks, settings.jobs):
        for r in results:
            done[(r["actor"], r["layout"], r["solver"], float(r["jitter_mm"]))] = r
        if progress:
            progress("cells", len(done), total)
    seconds = time.perf_counter() - t0
    computed = len(done) - reused
    manifest["runs"].append({"at": time.strftime("%Y-%m-%dT%H:%M:%S"), "computed": computed, "reused": reused,
                             "seconds": round(seconds, 2)})
    write_json(root / MANIFEST, manifest)
    findings = assess(plan, done, settings)
    report = write_paper_report(root, inputs, settings, plan, done, findings, manifest, layouts)
    seconds = time.perf_counter() - t0
    return PaperRun(root, total, computed, reused, seconds, report, findings, plan.notes, done)


def _execute(tasks: list[_Task], jobs: int):
    """Results of the tasks as they finish (in this process for one job, else loky workers)."""
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            yield _run_task(t)
        return
    from joblib import Parallel, delayed

    yield from Parallel(n_jobs=jobs, return_as="generator_unordered")(delayed(_run_task)(t) for t in tasks)


def _manifest(inputs: Inputs, settings: PaperSettings, plan: Plan, old: dict[str, Any] | None) -> dict[str, Any]:
    from . import __version__

    runs = list(old.get("runs", [])) if old and old.get("format") == FORMAT_TAG else []
    return {"format": FORMAT_TAG, "version": FORMAT_VERSION, "mocaptools": __version__,
            "settings": asdict(settings), "actors": [asdict(a) for a in inputs.actors],
            "takes": [asdict(t) for t in inputs.takes], "sample": inputs.sample, "combined": list(plan.combined),
            "cells": len(plan.cells), "notes": plan.notes, "runs": runs}


# -- findings ---------------------------------------------------------------------------------------

#: The paper's qualitative findings, in its words.
PAPER_FINDINGS = {
    "star": "STAR sets (Fig. 4): no significant difference between the four state-of-the-art sets.",
    "man": "MAN sets (Fig. 6): the error decreases with the number of markers, with no significant gain "
           "beyond 35–40 markers.",
    "kmeans_training": "K-means (Fig. 7): trained on one actor or on three combined (B+C+D), the error curves "
                       "are the same.",
    "kmeans_minimum": "K-means (Fig. 7): the error decreases quickly with the number of markers and reaches a "
                      "minimum at about 30; more clusters do not give better results.",
    "kmeans_best": "K-means vs empirical (Fig. 8): the K-means sets from B+C+D always give better results than the "
                   "STAR and MAN sets, on all four actors.",
}


@dataclass(frozen=True)
class Comparison:
    """Vertex RMS of cell ``a`` against cell ``b``: ratio, 95 % bootstrap interval, verdict for ``a``."""

    ratio: float
    low: float
    high: float
    verdict: str  # "same", "lower" or "higher"


def compare(a: dict[str, Any], b: dict[str, Any], *, seed: int = 0) -> Comparison:
    """Is cell ``a`` lower, higher or the same as cell ``b`` (same actor, so the same test frames)?

    Same when both are negligible (≤ :data:`NEGLIGIBLE_MM`), when the ratio is within
    :data:`SAME_RATIO` of 1, or when the 95 % paired block-bootstrap
    interval of the ratio (blocks of :data:`BLOCK_SECONDS` of test frames,
    resampled together for both cells) contains 1.
    """
    ea, eb = float(a["metrics"]["vertex_rms_mm"]), float(b["metrics"]["vertex_rms_mm"])
    ratio = ea / eb if eb > 0 else (1.0 if ea == 0 else np.inf)
    if ea <= NEGLIGIBLE_MM and eb <= NEGLIGIBLE_MM:
        return Comparison(ratio, ratio, ratio, "same")
    sa = np.asarray(a["blocks"]["sq_sums_mm2"], dtype=np.float64)
    sb = np.asarray(b["blocks"]["sq_sums_mm2"], dtype=np.float64)
    lo = hi = ratio
    if sa.shape == sb.shape and sa.size > 1:
        rng = np.random.default_rng(derive_seed(seed, "bootstrap"))
        idx = rng.integers(0, sa.size, size=(N_BOOTSTRAP, sa.size))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.sqrt(sa[idx].sum(1) / sb[idx].sum(1))
        lo, hi = (float(v) for v in np.nanpercentile(r, [2.5, 97.5]))
    if 1 / (1 + SAME_RATIO) <= ratio <= 1 + SAME_RATIO or lo <= 1.0 <= hi:
        return Comparison(ratio, lo, hi, "same")
    return Comparison(ratio, lo, hi, "lower" if ratio < 1 else "higher")


@dataclass
class Finding:
    """Whether our numbers show one of the paper's findings, for one solver and jitter level."""

    key: str
    solver: str
    jitter_mm: float
    verdict: str  # "agrees", "partly", "differs" or "n/a"
    numbers: str
    details: list[str] = field(default_factory=list)


class _Cells:
    """Finished cells by (actor, layout id, solver, jitter); failed cells read as None."""

    def __init__(self, done: dict[tuple[str, str, str, float], dict[str, Any]], seed: int) -> None:
        self.done = done
        self.seed = seed

    def get(self, actor: str, layout_id: str, solver: str, jitter: float) -> dict[str, Any] | None:
        r = self.done.get((actor, layout_id, solver, jitter))
        return r if r is not None and "metrics" in r else None

    def rms(self, *key: Any) -> float:
        r = self.get(*key)
        return float(r["metrics"]["vertex_rms_mm"]) if r else float("nan")

    def compare(self, a: dict[str, Any], b: dict[str, Any]) -> Comparison:
        return compare(a, b, seed=self.seed)


def _mm(x: float) -> str:
    """An error in mm for tables: 3 significant decimals, negligible ones as ``<0.001``."""
    if not np.isfinite(x):
        return "—"
    if x < NEGLIGIBLE_MM:
        return f"<{NEGLIGIBLE_MM:g}"
    return f"{x:.3f}" if x >= 0.01 else f"{x:.4f}"


def _assess_star(c: _Cells, actors: list[str], s: str, j: float) -> Finding:
    ratios, sig, n_pairs, details = [], 0, 0, []
    for a in actors:
        got = [(n, c.get(a, f"{n}@{a}", s, j)) for n in STAR_SETS]
        got = [(n, r) for n, r in got if r is not None]
        if len(got) < 2:
            continue
        e = [float(r["metrics"]["vertex_rms_mm"]) for _, r in got]
        f = [max(x, NEGLIGIBLE_MM) for x in e]
        ratios.append(max(f) / min(f))
        for i in range(len(got)):
            for k in range(i + 1, len(got)):
                n_pairs += 1
                cmp = c.compare(got[i][1], got[k][1])
                if cmp.verdict != "same":
                    sig += 1
                    if len(details) < 4:
                        details.append(f"{got[i][0]} {_mm(e[i])} mm vs {got[k][0]} {_mm(e[k])} mm on {a} "
                                       f"(×{cmp.ratio:.2f}, 95 % CI {cmp.low:.2f}–{cmp.high:.2f})")
    if not ratios:
        return Finding("star", s, j, "n/a", "no STAR results")
    exact = all(r == 1.0 for r in ratios) and all(c.rms(a, f"{n}@{a}", s, j) <= NEGLIGIBLE_MM for a in actors for n in STAR_SETS)
    numbers = (f"every STAR set below {NEGLIGIBLE_MM:g} mm (solved exactly up to float rounding)" if exact else
               f"worst/best STAR set ×{min(ratios):.2f}–×{max(ratios):.2f} over actors; "
               f"{sig} of {n_pairs} pairs significantly different")
    return Finding("star", s, j, "agrees" if sig == 0 else "differs", numbers, details)


def _n_markers(name: str) -> int:
    from .layout import empirical

    return empirical.definition(name).n_markers


def _assess_man(c: _Cells, actors: list[str], s: str, j: float) -> Finding:
    """MAN sets: the error falls with the count (no significant rise, largest set below smallest), and the
    last step (46 → 62, beyond 35–40 markers) gains nothing significant. Sets that failed on some actor are left out."""
    names = [n for n in sorted(MAN_SETS, key=_n_markers) if all(c.get(a, f"{n}@{a}", s, j) for a in actors)]
    left_out = [n for n in MAN_SETS if n not in names]
    if len(names) < 3:
        return Finding("man", s, j, "n/a", f"fewer than 3 MAN sets solved on every actor (failed: {', '.join(left_out)})")
    k = [_n_markers(n) for n in names]
    decrease_ok = plateau_ok = 0
    details: list[str] = []
    for a in actors:
        got = [c.get(a, f"{n}@{a}", s, j) for n in names]
        e = [float(r["metrics"]["vertex_rms_mm"]) for r in got]
        ups = [(names[i], names[i + 1]) for i in range(len(got) - 1) if c.compare(got[i + 1], got[i]).verdict == "higher"]
        overall = c.compare(got[-1], got[0]).verdict == "lower"
        if not ups and overall:
            decrease_ok += 1
        else:
            why = f"rises {', '.join(f'{x}→{y}' for x, y in ups)}" if ups else f"{names[-1]} not below {names[0]}"
            details.append(f"on {a}: {why} ({' / '.join(_mm(v) for v in e)} mm)")
        last = c.compare(got[-1], got[-2])
        if last.verdict != "lower":
            plateau_ok += 1
        else:
            details.append(f"on {a}: {names[-2]}→{names[-1]} still gains {100 * (1 - last.ratio):.0f} % "
                           f"(95 % CI {100 * (1 - last.high):.0f}–{100 * (1 - last.low):.0f} %)")
    n_act = len(actors)
    verdict = ("agrees" if decrease_ok == n_act and plateau_ok == n_act else
               "partly" if decrease_ok == n_act or plateau_ok == n_act else "differs")
    mean = [float(np.mean([c.rms(a, f"{n}@{a}", s, j) for a in actors])) for n in names]
    numbers = (f"mean over actors, {'/'.join(map(str, k))} markers: {' / '.join(_mm(v) for v in mean)} mm; "
               f"decreasing on {decrease_ok}/{n_act} actors, no significant gain from {k[-2]} to {k[-1]} on "
               f"{plateau_ok}/{n_act}")
    if left_out:
        numbers += f" ({', '.join(left_out)} failed with this solver)"
    return Finding("man", s, j, verdict, numbers, details[:4])


def _kmeans_id(k: int, trained_on: Sequence[str]) -> str:
    return f"kmeans{k}-{''.join(trained_on)}"


def _assess_training(c: _Cells, plan: Plan, counts: Sequence[int], s: str, j: float) -> Finding:
    if not plan.figure("fig7"):
        return Finding("kmeans_training", s, j, "n/a", "Fig. 7 not run (fewer than 3 actors)")
    actors = [a for a in dict.fromkeys(cp.actor for cp in plan.figure("fig7"))]
    ratios, same, n, details = [], 0, 0, []
    for a in actors:
        for k in counts:
            one, three = c.get(a, _kmeans_id(k, (a,)), s, j), c.get(a, _kmeans_id(k, plan.combined), s, j)
            if one is None or three is None:
                continue
            n += 1
            cmp = c.compare(one, three)
            ratios.append(cmp.ratio)
            if cmp.verdict == "same":
                same += 1
            elif len(details) < 4:
                details.append(f"on {a}, {k} markers: one actor {_mm(c.rms(a, _kmeans_id(k, (a,)), s, j))} mm vs "
                               f"combined {_mm(c.rms(a, _kmeans_id(k, plan.combined), s, j))} mm (×{cmp.ratio:.2f})")
    if not n:
        return Finding("kmeans_training", s, j, "n/a", "no K-means results")
    verdict = "agrees" if same == n else "partly" if same >= 0.75 * n else "differs"
    finite = [r for r in ratios if np.isfinite(r)]
    rng = f"×{min(finite):.2f}–×{max(finite):.2f}" if finite else "—"
    numbers = f"one-actor / combined ratio {rng}; the same at {same} of {n} (actor, marker count) points"
    return Finding("kmeans_training", s, j, verdict, numbers, details)


def _assess_minimum(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], s: str, j: float) -> Finding:
    """K-means curves (Fig. 7's, else Fig. 8's): the error at ~30 markers is significantly below the smallest count,
    and no larger count is significantly below it. Counts that failed on a curve are left out."""
    if plan.figure("fig7"):
        curves = []
        for a in dict.fromkeys(cp.actor for cp in plan.figure("fig7")):
            curves += [(a, (a,)), (a, plan.combined)]
    else:
        curves = [(a, plan.combined) for a in actors]
    usable = [k for k in sorted(counts) if all(c.get(a, _kmeans_id(k, tr), s, j) for a, tr in curves)]
    if not usable:
        return Finding("kmeans_minimum", s, j, "n/a", "no K-means results")
    ref = min(usable, key=lambda k: (abs(k - 30), k))
    if ref == usable[-1] or ref == usable[0]:
        return Finding("kmeans_minimum", s, j, "n/a",
                       f"needs solved marker counts below and above 30 (solved: {', '.join(map(str, usable))})")
    rapid_ok = flat_ok = 0
    argmins, details = [], []
    for a, tr in curves:
        got = {k: c.get(a, _kmeans_id(k, tr), s, j) for k in usable}
        e = {k: float(r["metrics"]["vertex_rms_mm"]) for k, r in got.items()}
        argmins.append(min(e, key=lambda k: max(e[k], NEGLIGIBLE_MM)))  # the first count where it is negligible
        label = f"K-means_{'+'.join(tr)} on {a}"
        if c.compare(got[ref], got[usable[0]]).verdict == "lower":
            rapid_ok += 1
        else:
            details.append(f"{label}: {ref} markers not below {usable[0]} ({_mm(e[ref])} vs {_mm(e[usable[0]])} mm)")
        better = [k for k in usable if k > ref and c.compare(got[k], got[ref]).verdict == "lower"]
        if not better:
            flat_ok += 1
        else:
            details.append(f"{label}: {better[-1]} markers still {100 * (1 - e[better[-1]] / e[ref]):.0f} % below "
                           f"{ref} ({_mm(e[better[-1]])} vs {_mm(e[ref])} mm)")
    n = len(curves)
    verdict = "agrees" if rapid_ok == n and flat_ok == n else "partly" if flat_ok == n else "differs"
    mean = {k: float(np.mean([c.rms(a, _kmeans_id(k, tr), s, j) for a, tr in curves])) for k in usable}
    numbers = (f"mean over {n} curves at {'/'.join(map(str, usable))} markers: "
               f"{' / '.join(_mm(mean[k]) for k in usable)} mm; minimum at {', '.join(map(str, argmins))}; "
               f"{ref} significantly below {usable[0]} on {rapid_ok}/{n} curves, no significant gain beyond {ref} "
               f"on {flat_ok}/{n}")
    failed = [k for k in counts if k not in usable]
    if failed:
        numbers += f" ({', '.join(map(str, failed))} markers failed with this solver)"
    return Finding("kmeans_minimum", s, j, verdict, numbers, details[:4])


def _interpolated(c: _Cells, a: str, tr: Sequence[str], counts: Sequence[int], n: int, s: str, j: float
                  ) -> tuple[float, dict[str, Any] | None, str]:
    """K-means error at ``n`` markers: the cell itself, or log-linear interpolation of the sweep."""
    if n in counts:
        r = c.get(a, _kmeans_id(n, tr), s, j)
        return (float(r["metrics"]["vertex_rms_mm"]) if r else float("nan")), r, "exact"
    pts = [(k, c.rms(a, _kmeans_id(k, tr), s, j)) for k in sorted(counts)]
    pts = [(k, e) for k, e in pts if np.isfinite(e) and e > 0]
    if not pts:
        return float("nan"), None, "none"
    (k_lo, e_lo), (k_hi, e_hi) = pts[0], pts[-1]
    if n < k_lo or n > k_hi:
        k, e = (k_lo, e_lo) if n < k_lo else (k_hi, e_hi)
        return (e, None, f"nearest ({k})") if abs(n - k) <= NEAREST_MARKERS else (float("nan"), None, "none")
    for (k0, e0), (k1, e1) in zip(pts, pts[1:]):
        if k0 <= n <= k1:
            t = (n - k0) / (k1 - k0)
            return float(np.exp((1 - t) * np.log(e0) + t * np.log(e1))), None, "interpolated"
    return float("nan"), None, "none"


def _assess_best(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], s: str, j: float) -> Finding:
    from .layout import empirical

    better = same = worse = 0
    skipped: list[str] = []
    worst: list[tuple[float, str]] = []
    for a in actors:
        for name in STAR_SETS + MAN_SETS:
            r = c.get(a, f"{name}@{a}", s, j)
            if r is None:
                continue
            n = empirical.definition(name).n_markers
            e_km, r_km, how = _interpolated(c, a, plan.combined, counts, n, s, j)
            if not np.isfinite(e_km):
                if name not in skipped:
                    skipped.append(name)
                continue
            e = float(r["metrics"]["vertex_rms_mm"])
            if r_km is not None:
                v = c.compare(r_km, r).verdict
            elif e <= NEGLIGIBLE_MM and e_km <= NEGLIGIBLE_MM:
                v = "same"
            else:
                ratio = e_km / e if e > 0 else np.inf
                v = "same" if 1 / (1 + SAME_RATIO) <= ratio <= 1 + SAME_RATIO else ("lower" if ratio < 1 else "higher")
            if v == "lower":
                better += 1
            elif v == "same":
                same += 1
            else:
                worse += 1
                worst.append((e_km / e if e > 0 else np.inf,
                              f"{name} {_mm(e)} mm beats K-means{n}_{'+'.join(plan.combined)} {_mm(e_km)} mm on {a}"
                              + ("" if how == "exact" else f" (K-means {how})")))
    total = better + same + worse
    if not total:
        return Finding("kmeans_best", s, j, "n/a", "no results to compare")
    verdict = "agrees" if better == total else "partly" if worse == 0 else "differs"
    numbers = (f"K-means lower in {better}, the same in {same}, higher in {worse} of {total} "
               "(actor, STAR/MAN set) comparisons at equal marker count")
    if skipped:
        numbers += f"; not compared (outside the K-means counts {min(counts)}–{max(counts)}): {', '.join(skipped)}"
    worst.sort(key=lambda t: -t[0])
    return Finding("kmeans_best", s, j, verdict, numbers, [w for _, w in worst[:4]])


def assess(plan: Plan, done: dict[tuple[str, str, str, float], dict[str, Any]], settings: PaperSettings) -> list[Finding]:
    """Every finding of the paper, for every solver and jitter level."""
    c = _Cells(done, settings.seed)
    actors = list(dict.fromkeys(cp.actor for cp in plan.cells.values()))
    out = []
    for s in settings.solvers:
        for j in settings.jitters_mm:
            out += [_assess_star(c, actors, s, j), _assess_man(c, actors, s, j),
                    _assess_training(c, plan, settings.marker_counts, s, j),
                    _assess_minimum(c, plan, actors, settings.marker_counts, s, j),
                    _assess_best(c, plan, actors, settings.marker_counts, s, j)]
    return out


# -- plots ---------------------------------------------------------------------------------------------

YLABEL = "vertex RMS (mm)"
_STAR_SHORT = {"mpeg4-53": "MPEG4 53", "facerobot35-like": "FaceRobot 35", "signcom41-like": "SignCom 41",
               "sign3d60-like": "Sign3D 60"}


def _figure(nrows: int, ncols: int, w: float, h: float):
    """A figure of nrows × ncols panels of w × h inches, with fixed margins (tight_layout is slow on log axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    W, H = w * ncols, h * nrows + 0.8
    fig = Figure(figsize=(W, H), dpi=110)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.75 / W, right=1 - 0.15 / W, bottom=0.55 / H, top=1 - 1.0 / H,
                        wspace=0.85 / w, hspace=0.95 / h)
    axes = np.array([[fig.add_subplot(nrows, ncols, r * ncols + k + 1) for k in range(ncols)] for r in range(nrows)])
    return fig, axes


def _floor(values: Sequence[float]) -> np.ndarray:
    """Errors for drawing: negligible ones (< NEGLIGIBLE_MM, e.g. exact solves up to rounding) drawn at NEGLIGIBLE_MM."""
    v = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(v), np.maximum(v, NEGLIGIBLE_MM), np.nan)


def _scale(ax, values: Sequence[float]) -> None:
    """Log y axis when the values span more than a factor of 20; a dotted line marks the negligible-error floor."""
    v = _floor(values)
    v = v[np.isfinite(v)]
    exact = bool(v.size) and v.min() <= NEGLIGIBLE_MM
    if exact or (v.size and v.max() / v.min() > 20):
        from matplotlib.ticker import FuncFormatter, LogLocator

        ax.set_yscale("log")
        ax.minorticks_off()
        ax.yaxis.set_major_locator(LogLocator(numticks=6))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))  # plain labels: mathtext is slow
        if v.size and v.max() / v.min() < 10:
            ax.set_ylim(v.min() / 3, v.max() * 3)
    else:
        ax.set_ylim(bottom=0)
    if exact:
        ax.axhline(NEGLIGIBLE_MM, color="0.4", linestyle=":", linewidth=1.0)
    ax.grid(True, alpha=0.3)


def _save(fig, axes, path: Path, title: str, *, floor_note: bool) -> Path:
    """One legend for the figure (under the title), then write the PNG atomically."""
    from .io import atomic_path

    H = fig.get_size_inches()[1]
    handles, labels = [], []
    for ax in axes.ravel():
        for hd, lb in zip(*ax.get_legend_handles_labels()):
            if lb not in labels:
                handles.append(hd)
                labels.append(lb)
    if floor_note:
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="0.4", linestyle=":"))
        labels.append(f"negligible error (< {NEGLIGIBLE_MM:g} mm, drawn at the line)")
    fig.suptitle(title, fontsize=11, y=1 - 0.12 / H, va="top")
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 5), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.42 / H))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", facecolor="white")
    return path


def _grid(n: int, ncols: int = 3) -> tuple[int, int]:
    ncols = max(1, min(ncols, n))
    return (n + ncols - 1) // ncols, ncols


def _hide_unused(axes, n: int) -> None:
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)


def _exact_any(values: Sequence[float]) -> bool:
    v = np.asarray(values, dtype=np.float64)
    return bool((v[np.isfinite(v)] <= NEGLIGIBLE_MM).any())


def _counts_axis(ax, ticks: Sequence[int]) -> None:
    ax.set_xticks(sorted(set(int(t) for t in ticks)))
    ax.set_xlabel("number of markers")


def plot_fig4(c: _Cells, actors: list[str], solvers: Sequence[str], j: float, path: Path) -> Path:
    """Grouped bars: vertex RMS of each STAR set on each actor, one panel per solver."""
    nr, nc = _grid(len(solvers))
    fig, axes = _figure(nr, nc, 4.4, 3.0)
    x = np.arange(len(actors))
    width = 0.8 / len(STAR_SETS)
    everything: list[float] = []
    for ax, s in zip(axes.ravel(), solvers):
        vals = []
        for i, name in enumerate(STAR_SETS):
            e = [c.rms(a, f"{name}@{a}", s, j) for a in actors]
            vals += e
            ax.bar(x + (i - (len(STAR_SETS) - 1) / 2) * width, np.nan_to_num(_floor(e), nan=0.0), width,
                   label=_STAR_SHORT[name])
        ax.set_xticks(x, [f"actor {a}" for a in actors])
        ax.set_ylabel(YLABEL)
        ax.set_title(s, fontsize=10)
        _scale(ax, vals)
        everything += vals
    _hide_unused(axes, len(solvers))
    return _save(fig, axes, path, f"Fig. 4 — STAR sets, trained and tested on the same actor; marker jitter {j:g} mm",
                 floor_note=_exact_any(everything))


def plot_fig6(c: _Cells, actors: list[str], solvers: Sequence[str], j: float, path: Path) -> Path:
    """Vertex RMS against the number of markers of the MAN sets, one line per actor, one panel per solver."""
    from .layout import empirical

    names = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    ks = [empirical.definition(n).n_markers for n in names]
    nr, nc = _grid(len(solvers))
    fig, axes = _figure(nr, nc, 4.4, 3.0)
    everything: list[float] = []
    for ax, s in zip(axes.ravel(), solvers):
        vals = []
        for a in actors:
            e = [c.rms(a, f"{n}@{a}", s, j) for n in names]
            vals += e
            ax.plot(ks, _floor(e), marker="o", ms=4, label=f"actor {a}")
        _counts_axis(ax, ks)
        ax.set_xlabel("number of markers (MAN set)")
        ax.set_ylabel(YLABEL)
        ax.set_title(s, fontsize=10)
        _scale(ax, vals)
        everything += vals
    _hide_unused(axes, len(solvers))
    return _save(fig, axes, path, f"Fig. 6 — MAN sets 15/30/46/62, same actor in training and test; marker jitter "
                 f"{j:g} mm", floor_note=_exact_any(everything))


def plot_fig7(c: _Cells, plan: Plan, counts: Sequence[int], solvers: Sequence[str], j: float, path: Path) -> Path:
    """K-means trained on one actor (blue) vs on the combined actors (red), evaluated on A and B."""
    actors = list(dict.fromkeys(cp.actor for cp in plan.figure("fig7")))
    fig, axes = _figure(len(solvers), len(actors), 4.6, 2.8)
    comb = "+".join(plan.combined)
    everything: list[float] = []
    for r, s in enumerate(solvers):
        for k, a in enumerate(actors):
            ax = axes[r, k]
            one = [c.rms(a, _kmeans_id(n, (a,)), s, j) for n in counts]
            three = [c.rms(a, _kmeans_id(n, plan.combined), s, j) for n in counts]
            ax.plot(counts, _floor(one), "o-", color="tab:blue", ms=4, label="K-means on the tested actor alone")
            ax.plot(counts, _floor(three), "s--", color="tab:red", ms=4,
                    label=f"K-means on {comb} combined ({len(plan.combined)} actors)")
            _counts_axis(ax, counts)
            ax.set_ylabel(YLABEL)
            ax.set_title(f"{s}: K-means_{a} vs K-means_{comb}, tested on {a}", fontsize=9)
            _scale(ax, one + three)
            everything += one + three
    return _save(fig, axes, path, f"Fig. 7 — K-means from one actor vs from {comb} combined; marker jitter {j:g} mm",
                 floor_note=_exact_any(everything))


def plot_fig8(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], solvers: Sequence[str], j: float,
              path: Path) -> Path:
    """Per solver (rows) and actor (columns): the K-means curve, the MAN curve and the STAR points."""
    from .layout import empirical

    man = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    fig, axes = _figure(len(solvers), len(actors), 3.6, 2.7)
    comb = "+".join(plan.combined)
    everything: list[float] = []
    k_man = [empirical.definition(n).n_markers for n in man]
    k_star = [empirical.definition(n).n_markers for n in STAR_SETS]
    for r, s in enumerate(solvers):
        for k, a in enumerate(actors):
            ax = axes[r, k]
            km = [c.rms(a, _kmeans_id(n, plan.combined), s, j) for n in counts]
            me = [c.rms(a, f"{n}@{a}", s, j) for n in man]
            st = [c.rms(a, f"{n}@{a}", s, j) for n in STAR_SETS]
            ax.plot(counts, _floor(km), "o-", color="tab:red", ms=4, label=f"K-means from {comb}")
            ax.plot(k_man, _floor(me), "^-", color="tab:green", ms=5, label="MAN 15/30/46/62")
            ax.plot(k_star, _floor(st), "s", color="tab:purple", ms=6, linestyle="none",
                    label="STAR (MPEG4 53, FaceRobot 35, SignCom 41, Sign3D 60)")
            ax.set_xlabel("number of markers")
            ax.set_ylabel(YLABEL)
            ax.set_title(f"{s}: actor {a}", fontsize=10)
            _scale(ax, km + me + st)
            everything += km + me + st
    return _save(fig, axes, path, f"Fig. 8 — STAR vs MAN vs K-means from {comb}, on every actor; marker jitter "
                 f"{j:g} mm", floor_note=_exact_any(everything))


# -- report ---------------------------------------------------------------------------------------------


def fig5_layouts(plan: Plan, actor: str, counts: Sequence[int]) -> list[str]:
    """Layout ids of the heat maps: every STAR and MAN set on ``actor`` and the K-means set nearest 30
    markers (trained on ``actor`` itself when Fig. 7 has it, else on the combined actors)."""
    from .layout import empirical

    ids = [f"{n}@{actor}" for n in sorted(STAR_SETS + MAN_SETS, key=lambda n: (n in MAN_SETS, empirical.definition(n).n_markers))]
    k = min(counts, key=lambda k: (abs(k - 30), k))
    own, comb = _kmeans_id(k, (actor,)), _kmeans_id(k, plan.combined)
    ids.append(own if own in plan.layouts else comb)
    return [i for i in ids if i in plan.layouts]


def plot_fig5(root: Path, c: _Cells, plan: Plan, rig, layouts: dict[str, Any], actor: str, counts: Sequence[int],
              solver: str, j: float, path: Path) -> Path | None:
    """Per-vertex error heat maps of the layouts on one actor, one solver and jitter, one colour scale (Fig. 5);
    None when no cell kept its per-vertex errors."""
    from .evaluate import heatmap_grid

    panels = []
    for lid in fig5_layouts(plan, actor, counts):
        r = c.get(actor, lid, solver, j)
        cell = plan.cells.get((actor, lid, solver, j))
        pv = _read_per_vertex(cell.path(root), rig.n_vertices) if r and cell else None
        if pv is None:
            continue
        lp = plan.layouts[lid]
        markers = layouts[lid].positions(rig)
        panels.append((f"{lp.label} ({lp.n_markers}): {_mm(r['metrics']['vertex_rms_mm'])} mm", pv, markers))
    if not panels:
        return None
    return heatmap_grid(rig, panels, path, ncols=3,
                        title=f"Per-vertex RMS error on actor {actor}, {solver}, jitter {j:g} mm (one colour scale)")


def _jtag(j: float) -> str:
    return f"j{j:g}"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    out = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return out + [""]


def _spread(values: Sequence[float]) -> str:
    v = [x for x in values if np.isfinite(x)]
    if not v:
        return "—"
    if len(v) == 1 or max(v) < NEGLIGIBLE_MM:
        return _mm(max(v))
    return f"{_mm(float(np.mean(v)))} ({_mm(min(v))}–{_mm(max(v))})"


def result_rows(plan: Plan, done: dict[tuple[str, str, str, float], dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat row per (figure, cell): every number of the run."""
    rows = []
    for fig in ("fig4", "fig6", "fig7", "fig8"):
        for cp in plan.figure(fig):
            r = done.get(cp.key, {})
            m = r.get("metrics", {})
            row = {"figure": fig, "actor": cp.actor, "rig": r.get("rig", ""), "layout": cp.layout.label,
                   "layout_id": cp.layout.id, "group": cp.layout.group, "trained_on": "+".join(cp.layout.trained_on),
                   "n_markers": r.get("n_markers", cp.layout.n_markers), "solver": cp.solver, "jitter_mm": cp.jitter_mm,
                   "train_jitter_mm": r.get("train_jitter_mm", ""), "vertex_rms_mm": m.get("vertex_rms_mm", ""),
                   "mesh_rmse_mm": m.get("mesh_rmse_mm", ""), "max_vertex_rms_mm": m.get("max_vertex_rms_mm", ""),
                   "frame_rms_p95_mm": m.get("frame_rms_p95_mm", ""), "weight_rmse": m.get("weight_rmse", "")}
            row |= {f"{k}_mm": v for k, v in m.get("regions_mm", {}).items()}
            row |= {f"take:{t['name']}_mm": t["vertex_rms_mm"] for t in r.get("takes", [])}
            row |= {"n_frames": r.get("n_frames", ""), "train_s": r.get("seconds", {}).get("train", ""),
                    "solve_s": r.get("seconds", {}).get("solve", ""), "error": r.get("error", "")}
            rows.append(row)
    return rows


def write_paper_report(root: Path, inputs: Inputs, settings: PaperSettings, plan: Plan,
                       done: dict[tuple[str, str, str, float], dict[str, Any]], findings: list[Finding],
                       manifest: dict[str, Any], layouts: dict[str, Any]) -> Path:
    """``results.csv``, ``findings.csv``, the figures and ``report.md``; returns the report's path.

    ``layouts`` (by id) draws the markers on the heat maps."""
    from .evaluate import write_curve_csv
    from .io import atomic_path
    from .layout import empirical

    c = _Cells(done, settings.seed)
    actors = [a.label for a in inputs.actors]
    solvers, jitters, counts = settings.solvers, settings.jitters_mm, settings.marker_counts
    write_curve_csv(result_rows(plan, done), root / "results.csv")
    write_curve_csv([{"finding": f.key, "solver": f.solver, "jitter_mm": f.jitter_mm, "verdict": f.verdict,
                      "numbers": f.numbers, "details": " | ".join(f.details)} for f in findings], root / "findings.csv")
    pngs: dict[str, list[tuple[float, str]]] = defaultdict(list)
    heat_maps: list[tuple[float, str, str]] = []
    for j in jitters:
        pngs["fig4"].append((j, plot_fig4(c, actors, solvers, j, root / f"fig4_star_{_jtag(j)}.png").name))
        pngs["fig6"].append((j, plot_fig6(c, actors, solvers, j, root / f"fig6_man_{_jtag(j)}.png").name))
        if plan.figure("fig7"):
            pngs["fig7"].append((j, plot_fig7(c, plan, counts, solvers, j,
                                              root / f"fig7_kmeans_training_{_jtag(j)}.png").name))
        pngs["fig8"].append((j, plot_fig8(c, plan, actors, counts, solvers, j,
                                          root / f"fig8_comparison_{_jtag(j)}.png").name))
        heat_solver = _best_solver(c, actors, solvers, j)
        fig5 = plot_fig5(root, c, plan, load_rig(inputs.actors[0].rig, settings), layouts, actors[0], counts,
                         heat_solver, j, root / f"fig5_heatmaps_{_jtag(j)}.png")
        if fig5 is not None:
            heat_maps.append((j, heat_solver, fig5.name))

    comb = "+".join(plan.combined)
    errors = [r["error"] for r in done.values() if "error" in r]
    runs = manifest.get("runs", [])
    by_solver: dict[str, float] = defaultdict(float)
    for r in done.values():
        by_solver[r["solver"]] += float(r.get("seconds", {}).get("train", 0)) + float(r.get("seconds", {}).get("solve", 0))
    cell_s = sum(by_solver.values())
    L = []
    L += ["# Reverdy et al. 2015, \"Optimal Marker Set for Motion Capture of Dynamical Facial Expressions\": "
          "Figs. 4 to 8 reproduced", ""]
    L += ["## Setup", ""]
    for a in inputs.actors:
        rig = load_rig(a.rig, settings)
        L.append(f"- actor {a.label}: `{a.rig.path or a.rig.name}` ({rig.n_vertices} vertices, {rig.n_shapes} shapes); "
                 f"ROM: {('`' + a.rom.path + '`') if a.rom.path else a.rom.name}")
    first = load_rig(inputs.actors[0].rig, settings)
    takes = load_takes(inputs, inputs.actors[0], first, settings)
    for t, cv in zip(inputs.takes, takes):
        L.append(f"- test take: {('`' + t.path + '`') if t.path else t.name}, {cv.n_frames} frames at {cv.fps:g} fps "
                 "(conformed to each rig)")
    L += [f"- solvers: {', '.join(solvers)}" + "".join(f"; {s} with {p}" for s, p in settings.solver_params.items()),
          f"- marker jitter (Gaussian, per axis): {', '.join(f'{j:g}' for j in jitters)} mm; learned solvers (sogp, gp, "
          "ridge) are trained on ROM markers with the same jitter, rig-aware ones (lsq, prior) use the rig's own "
          "marker basis",
          f"- K-means marker counts: {', '.join(map(str, counts))}; combined actors: {comb}; seed {settings.seed}",
          f"- cells: {len(plan.cells)} (actor × layout × solver × jitter); this run computed "
          f"{runs[-1]['computed'] if runs else 0} and reused {runs[-1]['reused'] if runs else 0} in "
          f"{runs[-1]['seconds'] if runs else 0:.0f} s wall time ({settings.jobs} worker(s))"
          + (f"; {len(runs)} runs in this folder took {sum(r['seconds'] for r in runs):.0f} s in all" if len(runs) > 1
             else "") + f"; training + solving time summed over all cells: {cell_s:.0f} s ("
          + ", ".join(f"{k} {v:.0f} s" for k, v in sorted(by_solver.items(), key=lambda kv: -kv[1])) + ")",
          "- error: per-vertex RMS over all vertices of the mesh and all frames of all test takes (the ROM is never a "
          "test frame), in mm; the paper's eq. 5 (which grows with the number of vertices) is `mesh_rmse_mm` in "
          "`results.csv`, with per-region errors, per-take errors, weight RMSE and timings.",
          f"- \"significant\": a difference larger than {100 * SAME_RATIO:.0f} % whose 95 % paired block-bootstrap "
          f"interval ({BLOCK_SECONDS:g} s blocks of test frames, {N_BOOTSTRAP} resamples) excludes 1; errors below "
          f"{NEGLIGIBLE_MM:g} mm are negligible and all equal (tables print them as <{NEGLIGIBLE_MM:g}).", ""]
    for note in plan.notes:
        L += [f"> **Note.** {note}", ""]
    if errors:
        L += [f"> **{len(errors)} cell(s) failed** (shown as —; computed again on the next run):", ">"]
        L += [f"> - {n} × {why} (e.g. {first})" for why, (n, first) in _failure_kinds(done).items()]
        L.append("")

    L += ["## Paper findings vs ours", ""]
    L += _findings_section(findings, solvers, jitters, _noise_free_note(done))

    L += ["## Fig. 4 — STAR sets", ""]
    L += [f"![Fig. 4, jitter {j:g} mm]({p})" for j, p in pngs["fig4"]] + [""]
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["STAR set", *solvers], [[name, *[_spread([c.rms(a, f"{name}@{a}", s, j) for a in actors])
                                                      for s in solvers]] for name in STAR_SETS])
    jmax, sbest = jitters[-1], _best_solver(c, actors, solvers, jitters[-1])
    regions = _region_rows(c, actors, sbest, jmax)
    if regions:
        names = list(regions[0][1])
        L += [f"Per-region vertex RMS (mm) of the STAR sets with {sbest} at {jmax:g} mm (mean over actors): errors "
              "are distributed differently over the face (the paper's Fig. 5 remark)", ""]
        L += _table(["STAR set", *names], [[n, *[_mm(v[k]) for k in names]] for n, v in regions])

    L += ["## Fig. 5 — where the error is", ""]
    if heat_maps:
        L += [f"Per-vertex RMS error on actor {actors[0]} for the STAR and MAN sets and K-means, with the best solver "
              "of each jitter level (lowest mean error over the STAR sets), all panels of a figure on one colour "
              "scale; white dots are the markers.", ""]
        L += [f"![Fig. 5, {s}, jitter {j:g} mm]({p})" for j, s, p in heat_maps] + [""]
    else:
        L += ["No cell of the first actor kept its per-vertex errors (they are kept from this version on); "
              "rerun to draw the heat maps.", ""]

    L += ["## Fig. 6 — MAN sets", ""]
    L += [f"![Fig. 6, jitter {j:g} mm]({p})" for j, p in pngs["fig6"]] + [""]
    man = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["MAN set", *solvers], [[name, *[_spread([c.rms(a, f"{name}@{a}", s, j) for a in actors])
                                                     for s in solvers]] for name in man])

    L += ["## Fig. 7 — K-means trained on one actor vs on several combined", ""]
    if plan.figure("fig7"):
        L += [f"![Fig. 7, jitter {j:g} mm]({p})" for j, p in pngs["fig7"]] + [""]
        f7 = list(dict.fromkeys(cp.actor for cp in plan.figure("fig7")))
        for j in jitters:
            for a in f7:
                L += [f"Vertex RMS (mm) on actor {a}, jitter {j:g} mm: K-means_{a} / K-means_{comb}", ""]
                L += _table(["markers", *solvers],
                            [[k, *[f"{_mm(c.rms(a, _kmeans_id(k, (a,)), s, j))} / "
                                   f"{_mm(c.rms(a, _kmeans_id(k, plan.combined), s, j))}" for s in solvers]]
                             for k in counts])
    else:
        L += [n for n in plan.notes if n.startswith("Fig. 7")] + [""]

    L += [f"## Fig. 8 — STAR vs MAN vs K-means (from {comb}) on every actor", ""]
    L += [f"![Fig. 8, jitter {j:g} mm]({p})" for j, p in pngs["fig8"]] + [""]
    sets = sorted([(empirical.definition(n).n_markers, n, f"{n}@{{a}}") for n in STAR_SETS + MAN_SETS]
                  + [(k, f"K-means{k}_{comb}", _kmeans_id(k, plan.combined)) for k in counts])
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["layout", "markers", *solvers],
                    [[label, k, *[_spread([c.rms(a, lid.format(a=a), s, j) for a in actors]) for s in solvers]]
                     for k, label, lid in sets])
    L += ["## Files", "",
          "- `results.csv`: every cell of every figure (all metrics, regions, takes, timings); `findings.csv`: the "
          "verdicts above; `cells/`: one JSON per cell (reused on a rerun); `layouts/`: every layout; `paper.json`: "
          "settings and runs.", ""]
    path = root / "report.md"
    with atomic_path(path, inputs=tuple(p for p in [*(a.rig.path for a in inputs.actors),
                                                    *(t.path for t in inputs.takes)] if p)) as tmp:
        tmp.write_text("\n".join(L), encoding="utf-8")
    return path


def _failure_kinds(done: dict[tuple[str, str, str, float], dict[str, Any]]) -> dict[str, tuple[int, str]]:
    """Failed cells grouped by solver and reason: {reason: (count, first cell)}."""
    out: dict[str, tuple[int, str]] = {}
    for r in done.values():
        if "error" not in r:
            continue
        where, _, why = r["error"].partition(": ")
        key = f"{r['solver']}: {why}"
        n, first = out.get(key, (0, where))
        out[key] = (n + 1, first)
    return out


def _best_solver(c: _Cells, actors: list[str], solvers: Sequence[str], j: float) -> str:
    def mean(s: str) -> float:
        v = [c.rms(a, f"{n}@{a}", s, j) for a in actors for n in STAR_SETS]
        v = [x for x in v if np.isfinite(x)]
        return float(np.mean(v)) if v else np.inf

    return min(solvers, key=mean)


def _region_rows(c: _Cells, actors: list[str], s: str, j: float) -> list[tuple[str, dict[str, float]]]:
    rows = []
    for name in STAR_SETS:
        per = defaultdict(list)
        for a in actors:
            r = c.get(a, f"{name}@{a}", s, j)
            for k, v in (r["metrics"].get("regions_mm", {}) if r else {}).items():
                per[k].append(v)
        if per:
            rows.append((name, {k: float(np.nanmean(v)) for k, v in per.items()}))
    return rows


_VERDICT = {"agrees": "agrees", "partly": "partly", "differs": "**differs**", "n/a": "n/a"}


def _noise_free_note(done: dict[tuple[str, str, str, float], dict[str, Any]]) -> str:
    """How many noise-free cells are negligible (exact solves on a linear rig): the jitter-0 findings compare those."""
    zero = [r for r in done.values() if float(r["jitter_mm"]) == 0 and "metrics" in r]
    if not zero:
        return ""
    tiny = [r for r in zero if r["metrics"]["vertex_rms_mm"] < NEGLIGIBLE_MM]
    worst = max(zero, key=lambda r: r["metrics"]["vertex_rms_mm"])
    return (f"At 0 mm jitter, {len(tiny)} of {len(zero)} cells are below {NEGLIGIBLE_MM:g} mm: the rigs are exactly "
            "linear in their weights, so any layout whose markers see every shape is solved exactly (up to float "
            "rounding) and the noise-free findings mostly compare negligible errors (which count as the same); the "
            f"largest noise-free error is {_mm(worst['metrics']['vertex_rms_mm'])} mm ({worst['layout_label']} on "
            f"{worst['actor']}, {worst['solver']}). The paper's differences come from a capture pipeline and a GP "
            "without a linear part; ours appear under marker jitter.")


def _findings_section(findings: list[Finding], solvers: Sequence[str], jitters: Sequence[float],
                      noise_free: str = "") -> list[str]:
    L = ["Verdicts per solver and jitter level (rules in Setup). \"partly\": part of the finding holds (see the "
         "numbers).", ""]
    if noise_free:
        L += [noise_free, ""]
    by = {(f.key, f.solver, f.jitter_mm): f for f in findings}
    for key, text in PAPER_FINDINGS.items():
        fs = [by[(key, s, j)] for s in solvers for j in jitters if (key, s, j) in by]
        counts = {v: sum(f.verdict == v for f in fs) for v in ("agrees", "partly", "differs", "n/a")}
        L += [f"### {text}", ""]
        applicable = len(fs) - counts["n/a"]
        if not applicable:
            L += [f"Not assessed: {fs[0].numbers if fs else 'no results'}.", ""]
            continue
        agree = [f"{f.solver} @ {f.jitter_mm:g} mm" for f in fs if f.verdict == "agrees"]
        differ = [f"{f.solver} @ {f.jitter_mm:g} mm" for f in fs if f.verdict == "differs"]
        summary = f"**Ours agree in {counts['agrees']} of {applicable} (solver, jitter) conditions"
        summary += f", partly in {counts['partly']}" if counts["partly"] else ""
        summary += f", and differ in {counts['differs']}**." if counts["differs"] else "**."
        if differ:
            summary += f" They differ for {', '.join(differ)}."
        if agree and differ:
            summary += f" They agree for {', '.join(agree)}."
        L += [summary, ""]
        L += _table(["solver", "jitter (mm)", "verdict", "numbers"],
                    [[f.solver, f"{f.jitter_mm:g}", _VERDICT[f.verdict], f.numbers] for f in fs])
        notable = [(f, d) for f in fs if f.verdict in ("differs", "partly") for d in f.details[:2]]
        if notable:
            L += ["Where ours differ:", ""]
            L += [f"- {f.solver} @ {f.jitter_mm:g} mm: {d}" for f, d in notable[:12]] + [""]
    return L
