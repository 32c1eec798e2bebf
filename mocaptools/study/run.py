"""Running a study: shared work cached once, cells in parallel, every result kept as it finishes.

Three phases, each parallel (joblib: loky processes, or a Dask cluster):

1. **layouts** — one per (actor, method, marker count), fitted on the
   actor's ROM, cached as ``cache/layouts/KEY.json``;
2. **models** — one per (actor, layout, solver), trained on virtual markers
   of the ROM, cached as ``cache/models/KEY.npz``;
3. **cells** — simulate the capture of a test take with the cell's noise
   and seed, solve it, measure the vertex error against the truth; each
   result is written as ``cells/KEY.json`` by the worker that computed it.

Every file is named by a stable hash of everything that determines it and
written atomically (temporary file, fsync, rename), so a study killed at any
moment resumes with every finished file reused and none half-written: a
rerun only computes what is missing. Noise draws depend on the cell's seed
only (``simulate`` seeds each model by name), so at one seed every layout
and noise level sees the same random numbers (common random numbers: the
differences between layouts are not drowned by the draw).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, MocapError
from ..files import discard_pending, read_result, write_json
from .inputs import load_actor, load_cell_model, load_rom, load_take
from .schema import EMPIRICAL, Cell, LayoutSpec, SolverSpec, Source, StudyConfig

Progress = Callable[[str, int, int], None]
MANIFEST = "study.json"
FORMAT_TAG = "mocaptools.study"

LOCK = ".study.lock"
#: The pid of the study process, in the environment its worker processes inherit.
OWNER_ENV = "MOCAPTOOLS_STUDY_PID"

_WATCHING: list[int] = []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _watch_owner() -> None:
    """In a worker process: die (removing its half-written files) within 0.1 s of the study process dying.

    A loky worker is a child of the study process: when that is killed (even
    ``kill -9``) the worker is re-parented and its parent pid changes. A
    worker further down (a local Dask cluster's, under its nanny) watches
    the study's pid instead. Started once per worker, by the first task it
    runs; nothing in the study process itself, nor on remote machines (they
    do not inherit :data:`OWNER_ENV`).
    """
    owner = os.environ.get(OWNER_ENV)
    if not owner or not owner.isdigit() or int(owner) == os.getpid() or _WATCHING:
        return
    pid = int(owner)
    _WATCHING.append(pid)
    direct = os.getppid() == pid
    if not direct and not _alive(pid):  # the study is already gone
        os._exit(1)

    def watch() -> None:
        while (os.getppid() == pid) if direct else _alive(pid):
            time.sleep(0.1)
        discard_pending()
        os._exit(1)

    threading.Thread(target=watch, name="mocaptools-study-owner", daemon=True).start()


# -- the three kinds of work ----------------------------------------------------------------------

@dataclass(frozen=True)
class Paths:
    """Where a study keeps its files inside RESULTS_DIR."""

    root: Path

    @property
    def cells(self) -> Path:
        return self.root / "cells"

    def layout(self, key: str) -> Path:
        return self.root / "cache" / "layouts" / f"{key}.json"

    def model(self, key: str) -> Path:
        return self.root / "cache" / "models" / f"{key}.npz"

    def failure(self, kind: str, key: str) -> Path:
        return self.root / "cache" / kind / f"{key}.error.json"

    def cell(self, key: str) -> Path:
        return self.cells / f"{key}.json"

    def per_vertex(self, key: str) -> Path:
        return self.cells / f"{key}.npy"


#: What a cell, layout or model records as its failure instead of stopping the study: the project's errors and
#: the numerical ones a solver can meet (a LAPACK non-convergence, a singular system).
FAILURES = (MocapError, np.linalg.LinAlgError, ArithmeticError, ValueError)


def _reason(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, MocapError) else f"{type(exc).__name__}: {exc}"


def fit_layout(cfg: StudyConfig, actor: Source, spec: LayoutSpec, paths: Paths, trained_on: str = "self") -> str:
    """Fit one layout for ``actor`` and cache it (a failure is cached too, with its reason).

    The layout is chosen on :meth:`StudyConfig.layout_actors`: the actor's
    own ROM, or the other actors' (``trained_on="others"``: each method's
    several-actor fit — K-means on the concatenated trajectories, greedy and
    robust on the stacked actors). An empirical set (``[layouts] sets``) is
    placed on the actor from its landmarks, whatever its marker spacing (a
    spacing below the set's minimum is kept in ``provenance["spacing_warning"]``).
    """
    _watch_owner()
    from .. import registry

    key = cfg.layout_key(actor, spec, trained_on)
    sources = cfg.layout_actors(actor, trained_on)
    who = "+".join(a.label for a in sources)
    t0 = time.perf_counter()
    try:
        rigs = [load_actor(a, cfg.sample_vertices) for a in sources]
        if spec.registered == EMPIRICAL:
            layout = _place(spec.method, rigs[0])
        else:
            roms = [load_rom(cfg, r, a) for r, a in zip(rigs, sources)]
            cls = registry.get("mocaptools.layouts", spec.registered)
            est = cls(n_markers=spec.n_markers, **spec.kwargs())
            est.fit(rigs[0], roms[0]) if len(rigs) == 1 else est.fit(rigs, roms)
            layout = est.layout_
    except FAILURES as exc:
        write_json(paths.failure("layouts", key), {"error": f"layout {spec.label} on {who}: {_reason(exc)}"})
        return key
    layout.save(paths.layout(key), extra={"study": {"actor": actor.spec, "trained_on": [a.spec for a in sources],
                                                    "seconds": time.perf_counter() - t0}})
    return key


def _place(name: str, rig):
    """An empirical set placed from the rig's landmarks; a spacing below the set's minimum is noted, not refused."""
    from ..errors import LayoutError
    from ..layout import empirical

    layout = empirical.place(name, rig, check_spacing=False)
    try:
        empirical.check_layout_spacing(layout, rig, empirical.definition(name).min_spacing_mm)
    except LayoutError as exc:
        layout.provenance["spacing_warning"] = str(exc)
    return layout


def train(cfg: StudyConfig, actor: Source, layout_spec: LayoutSpec, solver: SolverSpec, paths: Paths,
          trained_on: str = "self", model_rig: Source | None = None, jitter_mm: float | None = None) -> str:
    """Train one solver on virtual markers of the ROM on the actor's rig (or ``model_rig``) and cache the model.

    ``jitter_mm`` is the jitter on the training markers (default: the study's ``training_jitter_mm``).
    """
    _watch_owner()
    from sklearn.exceptions import ConvergenceWarning  # here: the CLI imports this module at start-up

    from ..layout.core import Layout

    jitter = float(cfg.training_jitter_mm) if jitter_mm is None else float(jitter_mm)
    lkey = cfg.layout_key(actor, layout_spec, trained_on)
    key = cfg.model_key(actor, layout_spec, solver, trained_on, model_rig, jitter_mm)
    failed = read_result(paths.failure("layouts", lkey))
    if failed is not None:
        write_json(paths.failure("models", key), failed)
        return key
    try:
        rig = load_actor(model_rig or actor, cfg.sample_vertices)
        layout = Layout.load(paths.layout(lkey))
        with warnings.catch_warnings():  # a GP's hyper-parameter at its bound, once per model: not the user's to act on
            warnings.simplefilter("ignore", ConvergenceWarning)
            model = _train_model(cfg, rig, layout, load_rom(cfg, rig, model_rig or actor), solver, jitter)
    except FAILURES as exc:
        write_json(paths.failure("models", key),
                   {"error": f"solver {solver.name} on {layout_spec.label} ({actor.label}): {_reason(exc)}"})
        return key
    from ..solve.model import save_model

    save_model(model, paths.model(key))
    return key


def run_cell(cfg: StudyConfig, cell: Cell, paths: Paths) -> dict[str, Any]:
    """Simulate, solve and measure one cell; the worker writes its result file before returning.

    The result holds the metrics, per-second sums of the squared vertex
    errors (``blocks``: what a paired block bootstrap resamples) and, for the
    actors of ``cfg.per_vertex``, the per-vertex errors in ``cells/KEY.npy``.
    """
    _watch_owner()
    from ..simulate.noise import from_settings
    from ..simulate import simulate
    from ..layout.core import Layout

    key = cfg.cell_key(cell)
    lkey = cfg.layout_key(cell.actor, cell.layout, cell.trained_on)
    mkey = cfg.cell_model_key(cell)
    result: dict[str, Any] = {"format": "mocaptools.study.cell", "key": key, "layout_key": lkey, "model_key": mkey,
                              **cell.describe(), "noise_settings": cell.noise.settings}
    t0 = time.perf_counter()
    failed = read_result(paths.failure("models", mkey))
    if failed is not None:
        result["error"] = failed.get("error", "model failed")
    else:
        try:
            rig = load_actor(cell.actor, cfg.sample_vertices)
            layout = Layout.load(paths.layout(lkey))
            model = load_cell_model(paths.model(mkey))
            curves = load_take(cfg, cell.take, rig)
            noise = [from_settings(s) for s in cell.noise.settings]
            take, truth = simulate(rig, layout, curves, noise=noise, rate=cfg.rate, seed=cell.seed)
            solve_rig = rig
            if cell.model_rig is not None:
                solve_rig = load_actor(cell.model_rig, cfg.sample_vertices)
                take = relocate(take, layout, rig, solve_rig)
            W = _solve(cfg, solve_rig, layout, model, take)
            metrics, blocks, per_vertex = _metrics(rig, truth.curves.weights, W, cfg.evaluate_region,
                                                   truth.curves.fps)
            result["metrics"], result["blocks"] = metrics, blocks
            result["n_frames"] = int(W.shape[0])
            if cell.actor.spec in cfg.per_vertex:
                _write_per_vertex(paths.per_vertex(key), per_vertex)
        except FAILURES as exc:
            result["error"] = f"cell {cell.layout.label}/{cell.noise.label}/seed {cell.seed}: {_reason(exc)}"
    result["seconds"] = round(time.perf_counter() - t0, 4)
    result["pid"] = os.getpid()
    write_json(paths.cell(key), result)
    return result


def _write_per_vertex(path: Path, values: np.ndarray) -> None:
    from ..files import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(values, dtype=np.float32), allow_pickle=False)


def read_per_vertex(path: Path, n_vertices: int) -> np.ndarray | None:
    """A cell's per-vertex RMS errors (mm), or None when missing or of another size."""
    try:
        v = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    return v.astype(np.float64) if v.shape == (n_vertices,) else None


def relocate(take, layout, actor_rig, model_rig):
    """The take's markers moved from the actor's neutral to the model rig's: the neutral calibration of a session.

    A technician solving an actor with a model of another rig (the
    character) removes the offset between where the markers sit on the
    actor's neutral face and on the rig's (``solve --neutral``); here the
    offset is exact (from the two neutral faces), so what is left is the
    rig mismatch: the actor's expressions are not the rig's.
    """
    from dataclasses import replace

    offset = layout.positions(model_rig) - layout.positions(actor_rig)
    return replace(take, positions=take.positions + offset[None])


def _solve(cfg: StudyConfig, rig, layout, model, take) -> np.ndarray:
    """Weights from a simulated take: straight through the model, or the full session conversion."""
    if cfg.solve_with == "session":
        from ..session import SessionModel, SessionOptions, convert

        sm = SessionModel.from_rig(rig, layout, model.predict, name="study")
        # one process per cell: the study already runs a worker per core
        return convert(take, sm, options=SessionOptions(**({"workers": 1} | cfg.session))).curves.weights
    return model.predict(take.positions, source=str(take.meta.get("layout", "take")))


def _train_model(cfg: StudyConfig, rig, layout, rom, solver: SolverSpec, jitter_mm: float) -> Any:
    from ..solve.model import train_model

    return train_model(rig, layout, rom, solver=solver.name, params=solver.kwargs(), jitter_mm=jitter_mm,
                       seed=cfg.rom.seed)


#: Length of the blocks of test frames whose squared errors a cell keeps (a block bootstrap resamples them), s.
BLOCK_SECONDS = 1.0


def _metrics(rig, W_true: np.ndarray, W_est: np.ndarray, region: str | None,
             fps: float) -> tuple[dict[str, Any], dict[str, list[float]], np.ndarray]:
    """The cell's figures over the region (all vertices when None), its error blocks, its per-vertex RMS (mm).

    Metrics: vertex RMS, the paper's eq. 5 mesh RMSE, the worst vertex's RMS
    and the 95th percentile of the per-frame RMS (mm), the weight RMS and
    the RMS per face region. ``blocks``: frames and Σ_frames Σ_vertices
    ‖e‖² (mm²) per :data:`BLOCK_SECONDS` of test frames.
    """
    from ..evaluate import evaluate, frame_errors, weight_errors

    ids = np.asarray(rig.regions[region]) if region is not None else None
    ev = evaluate(rig, W_true, W_est, vertices=ids)
    sq = frame_errors(rig, weight_errors(rig, W_true, W_est), ids) ** 2 * ev.n_vertices * 1e6
    step = max(1, int(round(BLOCK_SECONDS * fps)))
    starts = np.arange(0, len(sq), step)
    blocks = {"frames": np.diff(np.append(starts, len(sq))).tolist(), "sq_sums_mm2": np.add.reduceat(sq, starts).tolist()}
    metrics = {"vertex_rms_mm": ev.vertex_rms_mm, "frame_rms_p95_mm": ev.frame_rms_mm["p95"],
               "weight_rms": ev.weight_rmse, "mesh_rmse_mm": ev.mesh_rmse_mm,
               "max_vertex_rms_mm": ev.max_vertex_rms_mm, "regions_mm": ev.regions_mm, "n_vertices": ev.n_vertices}
    return metrics, blocks, ev.per_vertex_mm


# -- orchestration ---------------------------------------------------------------------------------

@dataclass
class StudyRun:
    """What one ``run_study`` call did."""

    root: Path
    n_cells: int
    reused: int
    computed: int
    layouts_fitted: int
    models_trained: int
    seconds: float
    results: list[dict[str, Any]] = field(default_factory=list)

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.results if "error" in r]


def _manifest(cfg: StudyConfig, root: Path, n_cells: int) -> dict[str, Any]:
    from .. import __version__

    return {"format": FORMAT_TAG, "version": __version__, "name": cfg.name, "config": str(cfg.path),
            "cells": n_cells, "methods": cfg.methods, "marker_counts": cfg.marker_counts,
            "solvers": [s.name for s in cfg.solvers], "noise": [c.label for c in cfg.noise],
            "actors": [a.spec for a in cfg.actors], "takes": [t.spec for t in cfg.takes], "seeds": cfg.seeds,
            "solve_with": cfg.solve_with}


def prepare(root: Path, *, fresh: bool, retry_failed: bool = False) -> None:
    """Make RESULTS_DIR; ``fresh`` removes the cells and caches of an earlier study there (nothing else).

    Left-over temporary files of interrupted writes are removed too;
    ``retry_failed`` removes the recorded failures of layouts and models so
    they are tried again. Nothing is followed or removed through a symbolic
    link: a results folder whose ``cells``/``cache`` is a link is refused.
    """
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: exists and is not a folder")
    has_manifest = (root / MANIFEST).is_file()
    ours = [root / "cells", root / "cache"]
    for p in ours:
        if p.is_symlink() or (p.exists() and not p.is_dir()):
            raise ConfigError(f"{p}: is a symbolic link or not a folder; a study keeps its own files in its "
                              "results folder, choose another -o")
    if not has_manifest and any(p.exists() for p in ours):
        raise ConfigError(f"{root}: holds cells/ or cache/ but no {MANIFEST}: not a study results folder, choose another -o")
    if fresh and has_manifest:
        for p in ours:
            if p.exists():
                shutil.rmtree(p)
    # temporary files of writes a kill interrupted (never read: results have exact names), and retried failures
    pattern = {".*.part"} | ({"*.error.json"} if retry_failed else set())
    for part in _own_files(root, pattern):
        part.unlink(missing_ok=True)
    root.mkdir(parents=True, exist_ok=True)


def _own_files(root: Path, patterns: set[str]) -> list[Path]:
    """Files matching ``patterns`` in RESULTS_DIR, its ``cells/`` and ``cache/`` trees, never through a link."""
    import fnmatch

    if not root.is_dir():
        return []
    out = [p for p in root.iterdir() if any(fnmatch.fnmatch(p.name, pat) for pat in patterns) and p.is_file()
           and not p.is_symlink()]
    for top in (root / "cells", root / "cache"):
        if not top.is_dir() or top.is_symlink():
            continue
        for folder, dirs, files in os.walk(top, followlinks=False):
            out += [Path(folder) / f for f in files if any(fnmatch.fnmatch(f, pat) for pat in patterns)]
    return out


def _locked(root: Path, fd: int) -> ConfigError:
    holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "another process"
    return ConfigError(f"{root}: another study is running in this folder (pid {holder}); "
                       "wait for it to finish or choose another -o")


def refuse_if_locked(root: Path) -> None:
    """Raise :class:`ConfigError` now if a running study holds RESULTS_DIR (creates nothing; :func:`lock` decides)."""
    import fcntl

    path = root / LOCK
    if not path.is_file() or path.is_symlink():
        return
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _locked(root, fd) from None
    finally:
        os.close(fd)


@contextlib.contextmanager
def lock(root: Path) -> Iterator[None]:
    """Hold an exclusive lock on RESULTS_DIR (``fcntl.flock`` on ``.study.lock``) or refuse at once.

    The kernel drops the lock when the holder dies, however it dies, so a
    killed study never leaves the folder locked.
    """
    import fcntl

    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK
    if path.is_symlink():
        raise ConfigError(f"{path}: is a symbolic link; choose another -o")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _locked(root, fd) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def run_study(cfg: StudyConfig, root: str | Path, *, jobs: int = 2, fresh: bool = False,
              progress: Progress | None = None, report: bool = True, retry_failed: bool = False) -> StudyRun:
    """Run (or resume) a study into ``root``; returns what was done and every cell's result.

    Parameters
    ----------
    cfg : StudyConfig
        From :func:`~mocaptools.study.config.load_config`.
    root : path
        RESULTS_DIR: ``cells/``, ``cache/``, ``study.json``, and the report.
    jobs : int, default=2
        Parallel worker processes (ignored with a Dask cluster: its workers).
    fresh : bool, default=False
        Recompute everything instead of resuming.
    progress : callable(stage, done, total), optional
        Called for the stages "layouts", "models", "cells".
    report : bool, default=True
        Write ``report.md``, ``results.csv`` and the plots at the end.
    retry_failed : bool, default=False
        Recompute the cells, layouts and models that failed in an earlier
        run (otherwise their recorded failures are reused).

    A second study into the same ``root`` while this one runs is refused at
    once (:func:`lock`); the worker processes die with this process.
    """
    t0 = time.perf_counter()
    root = Path(root)
    cells = cfg.cells()
    keys = [cfg.cell_key(c) for c in cells]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{cfg.path}: two cells of the sweep have the same parameters (a value is listed twice)")
    os.environ[OWNER_ENV] = str(os.getpid())  # workers inherit it and die when this process does
    with contextlib.ExitStack() as stack:  # the lock is held until the report is written
        parallel = stack.enter_context(_Backend(cfg, jobs))  # connect to a cluster before touching RESULTS_DIR
        stack.enter_context(lock(root))
        prepare(root, fresh=fresh, retry_failed=retry_failed)
        paths = Paths(root)
        write_json(root / MANIFEST, _manifest(cfg, root, len(cells)))
        done, new, n_layouts, n_models = execute([(cfg, c) for c in cells], paths, parallel, progress,
                                                 retry_failed=retry_failed)
        # a reused cell may come from another study with other names for the same work: describe it as this one does
        results = [{**done[k], **c.describe()} for c, k in zip(cells, keys) if k in done]
        run = StudyRun(root, len(cells), len(cells) - len(new), len(new), n_layouts, n_models,
                       time.perf_counter() - t0, results)
        _log_run(root, run)
        if report:
            from .report import write_report

            write_report(cfg, root, results, run)
    return run


def execute(work: list[tuple[StudyConfig, Cell]], paths: Paths, parallel: Callable[..., Iterator[Any]],
            progress: Progress | None = None, *, retry_failed: bool = False) -> tuple[dict[str, Any], list[Any], int, int]:
    """Compute the cells of ``work`` (of one or several configs) not already in ``paths``, in three phases.

    Returns ``(done, new, layouts fitted, models trained)``: ``done`` maps every
    cell key to its result (reused or new), ``new`` the results computed now.
    A cell of an actor in its config's ``per_vertex`` is computed again when
    its per-vertex file is missing.
    """
    done: dict[str, Any] = {}
    todo: list[tuple[StudyConfig, Cell]] = []
    seen: set[str] = set()
    for cfg, c in work:
        k = cfg.cell_key(c)
        if k in seen:
            continue
        seen.add(k)
        r = read_result(paths.cell(k))
        kept = c.actor.spec not in cfg.per_vertex or paths.per_vertex(k).is_file() or (r and "error" in r)
        if r is not None and r.get("key") == k and kept and not (retry_failed and "error" in r):
            done[k] = r
        else:
            todo.append((cfg, c))
    layout_jobs: dict[str, tuple[Any, ...]] = {}
    model_jobs: dict[str, tuple[Any, ...]] = {}
    for cfg, c in todo:
        lk = cfg.layout_key(c.actor, c.layout, c.trained_on)
        if not paths.layout(lk).exists() and not paths.failure("layouts", lk).exists():
            layout_jobs.setdefault(lk, (cfg, c.actor, c.layout, paths, c.trained_on))
        mk = cfg.cell_model_key(c)
        if not paths.model(mk).exists() and not paths.failure("models", mk).exists():
            model_jobs.setdefault(mk, (cfg, c.actor, c.layout, c.solver, paths, c.trained_on, c.model_rig,
                                       cfg.training_jitter(c)))
    _stage(parallel, "layouts", [(fit_layout, args) for args in layout_jobs.values()], progress)
    models = sorted(model_jobs.values(), key=lambda a: -_COST.get(a[3].name, 2))
    _stage(parallel, "models", [(train, args) for args in models], progress)
    # the costliest solvers first (balanced workers); the cells of one model together (a worker keeps it loaded)
    cells = sorted(todo, key=lambda w: (-_COST.get(w[1].solver.name, 2), w[0].cell_model_key(w[1])))
    new = _stage(parallel, "cells", [(run_cell, (cfg, c, paths)) for cfg, c in cells], progress, offset=len(done),
                 total=len(done) + len(todo))
    for r in new:
        done[r["key"]] = r
    return done, new, len(layout_jobs), len(model_jobs)


#: Rough relative cost of the solvers' work (longest first, to balance the workers).
_COST = {"gp": 5, "prior": 4, "sogp": 3, "lsq": 1, "ridge": 1}


def _log_run(root: Path, run: StudyRun) -> None:
    """Append one line per run to ``runs.jsonl`` (what was reused and what was computed)."""
    line = json.dumps({"at": time.strftime("%Y-%m-%dT%H:%M:%S"), "cells": run.n_cells, "reused": run.reused,
                       "computed": run.computed, "layouts_fitted": run.layouts_fitted,
                       "models_trained": run.models_trained, "seconds": round(run.seconds, 3)})
    with open(root / "runs.jsonl", "a", encoding="utf-8") as fh:
        fh.write(line + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _stage(parallel: Callable[[Iterable[tuple[Callable[..., Any], tuple[Any, ...]]]], Iterator[Any]], stage: str,
           tasks: list[tuple[Callable[..., Any], tuple[Any, ...]]], progress: Progress | None, *, offset: int = 0,
           total: int | None = None) -> list[Any]:
    total = len(tasks) + offset if total is None else total
    out: list[Any] = []
    if progress:
        progress(stage, offset, total)
    if not tasks:
        return out
    for result in parallel(tasks):
        out.append(result)
        if progress:
            progress(stage, offset + len(out), total)
    return out


class _Backend:
    """Context manager yielding ``parallel(tasks) -> iterator of results`` as they finish."""

    def __init__(self, cfg: StudyConfig, jobs: int) -> None:
        self.cfg = cfg
        self.jobs = int(jobs)
        self.client = None
        self.cluster = None

    def __enter__(self) -> Callable[[Iterable[tuple[Callable[..., Any], tuple[Any, ...]]]], Iterator[Any]]:
        from joblib import Parallel, delayed, parallel_config

        if self.cfg.scheduler:
            self.client, self.cluster = _dask_client(self.cfg.scheduler, self.jobs)
            backend, n_jobs = "dask", -1
        else:
            backend, n_jobs = "loky", self.jobs

        def parallel(tasks: Iterable[tuple[Callable[..., Any], tuple[Any, ...]]]) -> Iterator[Any]:
            tasks = list(tasks)
            if backend == "loky" and (n_jobs == 1 or len(tasks) == 1):
                for fn, args in tasks:
                    yield fn(*args)
                return
            with parallel_config(backend=backend, n_jobs=n_jobs):
                yield from Parallel(return_as="generator_unordered")(delayed(fn)(*args) for fn, args in tasks)

        return parallel

    def __exit__(self, *exc: Any) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _dask_client(scheduler: str, jobs: int) -> tuple[Any, Any]:
    """A distributed client for ``[cluster] scheduler`` ("tcp://host:8786", or "local" for a local cluster)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("[cluster] scheduler needs Dask: pip install 'mocaptools[study]' "
                          "(dask[distributed]), or remove the [cluster] table to run on this machine") from None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout="10s"), None
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"[cluster] scheduler {scheduler!r}: cannot connect ({exc})") from None


__all__ = ["Paths", "StudyRun", "fit_layout", "load_actor", "load_rom", "load_take", "prepare", "run_cell",
           "run_study", "train"]
