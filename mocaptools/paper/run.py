"""The paper as study sweeps: each figure a :class:`~mocaptools.study.schema.StudyConfig`, run by the study engine.

:func:`figure_sweeps` turns the plan into sweeps (one per figure and kind of
layout) over the study's factors: actors, layouts (empirical sets placed on
each actor, K-means fitted on an actor or on a fixed group of actors),
solvers, one jitter condition per level, the test takes. The study engine
(:func:`mocaptools.study.run.execute`) fits, trains, simulates, solves and
measures each cell once, however many figures share it, caches everything
under REPORT_DIR and resumes. The paper then pools a cell's test takes
(§3.2: the error of a cell is over every frame of every test take) and keeps
the findings, plots and report.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..study.schema import EMPIRICAL, Cell, LayoutSpec, StudyConfig
from .inputs import FORMAT_TAG, FORMAT_VERSION, Inputs, MANIFEST, PaperSettings, Progress, base_config, check_actors
from .inputs import take_name
from .plan import CellPlan, LayoutPlan, Plan, make_plan
from .findings import Finding, assess
from .report import write_paper_report

Key = tuple[str, str, str, float]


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
    cells: dict[Key, dict[str, Any]] = field(repr=False, default_factory=dict)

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


# -- the figures as sweeps -------------------------------------------------------------------------


def _layout_spec(lp: LayoutPlan, settings: PaperSettings) -> LayoutSpec:
    """K-means with the paper's own rule (the vertex nearest each centroid): the figures reproduce §6, not our layouts."""
    if lp.group == "K-means":
        return LayoutSpec("kmeans", lp.n_markers, (("random_state", settings.seed), ("representative", "centroid")))
    return LayoutSpec(lp.name, lp.n_markers, (), EMPIRICAL)


def figure_sweeps(inputs: Inputs, settings: PaperSettings, plan: Plan, root: Path | None = None
                  ) -> list[tuple[StudyConfig, list[Cell]]]:
    """The figures as study sweeps, (config, the cells of its sweep the plan uses), one per place a layout is
    chosen: on the cell's actor (the STAR and MAN sets of Figs. 4, 6 and 8 placed on every actor, K-means
    from A on A and B on B for Fig. 7) and on the combined actors (K-means from B+C+D on A and B for Fig. 7
    and on every actor for Fig. 8). A cell two figures share is one cell of the study."""
    base = base_config(inputs, settings, root)
    combined = "+".join(plan.combined)
    where: dict[tuple[str, str], str] = {}  # (actor, layout id) -> where that layout is chosen
    groups: dict[str, dict[str, LayoutPlan]] = defaultdict(dict)
    for c in plan.cells.values():
        own = c.layout.group != "K-means" or c.layout.trained_on == (c.actor,)
        where[(c.actor, c.layout.id)] = "self" if own else combined
        groups[where[(c.actor, c.layout.id)]][c.layout.id] = c.layout
    out = []
    for trained, lps in groups.items():
        specs = list(dict.fromkeys(_layout_spec(lp, settings) for lp in lps.values()))
        cfg = replace(base, layouts=specs, trained_on=[trained])
        out.append((cfg, [c for c in cfg.cells() if where.get((c.actor.spec, _layout_id(c, plan))) == trained]))
    return out


def _layout_id(cell: Cell, plan: Plan) -> str:
    """The plan's layout id of a study cell."""
    if cell.layout.entry == EMPIRICAL:
        return f"{cell.layout.method}@{cell.actor.spec}"
    on = (cell.actor.spec,) if cell.trained_on == "self" else tuple(cell.trained_on.split("+"))
    return f"kmeans{cell.layout.n_markers}-{''.join(on)}"


def paper_key(cell: Cell, plan: Plan) -> Key:
    """The paper cell (actor, layout id, solver, jitter mm) a study cell is one test take of."""
    return (cell.actor.spec, _layout_id(cell, plan), cell.solver.name, float(dict(cell.noise.factors)["jitter.sigma_mm"]))


# -- pooling a cell's test takes ---------------------------------------------------------------------


def pool(cp: CellPlan, parts: list[tuple[Cell, dict[str, Any]]], cfg: StudyConfig, n_vertices: int,
         per_vertex: list[np.ndarray] | None) -> dict[str, Any]:
    """One paper cell from the study cells of its test takes: every error over every frame of every take.

    Vertex RMS, eq. 5 RMSE, weight RMS, the face regions and (for the
    heat-map actor) the per-vertex errors pool exactly (frame-weighted mean
    squares); the worst vertex and the 95th percentile of the per-frame
    error are those of the worst take (the cells keep neither every
    vertex's nor every frame's error).
    """
    lp = cp.layout
    out: dict[str, Any] = {"actor": cp.actor, "layout": lp.id, "layout_label": lp.label, "group": lp.group,
                           "trained_on": list(lp.trained_on), "n_markers": lp.n_markers, "solver": cp.solver,
                           "jitter_mm": cp.jitter_mm, "study_cells": [r.get("key") for _, r in parts]}
    out["seconds"] = {"train": 0.0, "solve": round(sum(float(r.get("seconds", 0.0)) for _, r in parts), 4)}
    failed = [r["error"] for _, r in parts if "error" in r]
    if failed:
        reason = failed[0].partition(": ")[2] or failed[0]
        out["error"] = f"{lp.label} on {cp.actor}, {cp.solver}, {cp.jitter_mm:g} mm: {reason}"
        return out
    n = np.array([r["n_frames"] for _, r in parts], dtype=np.float64)
    m = [r["metrics"] for _, r in parts]
    sq = sum(sum(r["blocks"]["sq_sums_mm2"]) for _, r in parts)
    rms = float(np.sqrt(sq / (n.sum() * n_vertices)))

    def pooled(values: list[float]) -> float:
        return float(np.sqrt(np.dot(n, np.square(values)) / n.sum()))

    regions = {k: pooled([x["regions_mm"][k] for x in m]) for k in m[0].get("regions_mm", {})}
    if per_vertex is not None:
        out["_per_vertex_mm"] = np.sqrt(sum(w * v ** 2 for w, v in zip(n, per_vertex)) / n.sum())
    out["train_jitter_mm"] = cfg.training_jitter(parts[0][0])
    out["metrics"] = {"vertex_rms_mm": rms, "mesh_rmse_mm": rms * float(np.sqrt(n_vertices)),
                      "max_vertex_rms_mm": max(float(x["max_vertex_rms_mm"]) for x in m), "weight_rmse": pooled([x["weight_rms"] for x in m]),
                      "frame_rms_p95_mm": max(float(x["frame_rms_p95_mm"]) for x in m), "regions_mm": regions}
    out["n_frames"], out["n_vertices"] = int(n.sum()), int(n_vertices)
    out["takes"] = [{"name": take_name(c.take), "frames": int(r["n_frames"]),
                     "vertex_rms_mm": float(r["metrics"]["vertex_rms_mm"])} for c, r in parts]
    out["blocks"] = {"frames": [f for _, r in parts for f in r["blocks"]["frames"]],
                     "sq_sums_mm2": [s for _, r in parts for s in r["blocks"]["sq_sums_mm2"]]}
    return out


# -- running ----------------------------------------------------------------------------------------


def run_paper(inputs: Inputs, root: str | Path, settings: PaperSettings = PaperSettings(), *,
              progress: Progress | None = None) -> PaperRun:
    """Run (or resume) every experiment into ``root`` and write the report.

    Parameters
    ----------
    inputs : Inputs
        From :func:`make_inputs`.
    root : path
        REPORT_DIR: ``paper.json``, the study's ``cells/`` and ``cache/``, the report.
    settings : PaperSettings
    progress : callable(stage, done, total), optional
        Called for the study's stages ``"layouts"``, ``"models"`` and ``"cells"``.

    Failed cells (and the layouts and models they failed on) are computed again on the next run.
    """
    from ..files import read_result, write_json
    from ..layout.core import Layout
    from ..study.run import OWNER_ENV, Paths, _Backend, _own_files, execute, lock, read_per_vertex
    import os

    t0 = time.perf_counter()
    settings = settings.checked()
    root = Path(root)
    rigs = check_actors(inputs, settings)
    prepare(root)
    plan = make_plan(inputs, settings)
    sweeps = figure_sweeps(inputs, settings, plan, root)
    work = [(cfg, c) for cfg, cells in sweeps for c in cells]
    paths = Paths(root)
    os.environ[OWNER_ENV] = str(os.getpid())  # the workers die with this process
    with contextlib.ExitStack() as stack:
        parallel = stack.enter_context(_Backend(sweeps[0][0], settings.jobs))
        stack.enter_context(lock(root))
        for part in _own_files(root, {".*.part", "*.error.json"}):
            part.unlink(missing_ok=True)
        manifest = _manifest(inputs, settings, plan, read_result(root / MANIFEST))
        write_json(root / MANIFEST, manifest)
        results, new, _, _ = execute(work, paths, parallel, progress, retry_failed=True)
    parts: dict[Key, list[tuple[StudyConfig, Cell, dict[str, Any]]]] = defaultdict(list)
    for cfg, c in work:
        parts[paper_key(c, plan)].append((cfg, c, results[cfg.cell_key(c)]))
    heat = inputs.actors[0].label
    n_vertices = rigs[0].n_vertices
    done: dict[Key, dict[str, Any]] = {}
    for key, cp in plan.cells.items():
        got = parts[key]
        cfg = got[0][0]
        pv = None
        if cp.actor == heat:
            pv = [read_per_vertex(paths.per_vertex(cfg.cell_key(c)), n_vertices) for _, c, _ in got]
            pv = None if any(v is None for v in pv) else pv
        done[key] = pool(cp, [(c, r) for _, c, r in got], cfg, n_vertices, pv)
    layouts: dict[str, Any] = {}
    for cfg, c in work:
        lid = _layout_id(c, plan)
        if lid not in layouts:
            path = paths.layout(cfg.layout_key(c.actor, c.layout, c.trained_on))
            if path.is_file():
                layouts[lid] = Layout.load(path)
    for lid, layout in sorted(layouts.items()):
        warn = layout.provenance.get("spacing_warning")
        if warn:
            plan.notes.append(f"actor {plan.layouts[lid].placed_on}: {warn} (placed anyway: the experiment puts "
                              "markers on the skin whatever their spacing).")
    fresh = {r["key"] for r in new}
    computed = len({paper_key(c, plan) for cfg, c in work if cfg.cell_key(c) in fresh})
    total = len(plan.cells)
    seconds = time.perf_counter() - t0
    manifest["runs"].append({"at": time.strftime("%Y-%m-%dT%H:%M:%S"), "computed": computed,
                             "reused": total - computed, "study_cells": len(results), "study_cells_computed": len(new),
                             "seconds": round(seconds, 2)})
    write_json(root / MANIFEST, manifest)
    findings = assess(plan, done, settings)
    report = write_paper_report(root, inputs, settings, plan, done, findings, manifest, layouts)
    return PaperRun(root, total, computed, total - computed, time.perf_counter() - t0, report, findings, plan.notes,
                    done)


def _manifest(inputs: Inputs, settings: PaperSettings, plan: Plan, old: dict[str, Any] | None) -> dict[str, Any]:
    from .. import __version__

    runs = list(old.get("runs", [])) if old and old.get("format") == FORMAT_TAG else []
    return {"format": FORMAT_TAG, "version": FORMAT_VERSION, "mocaptools": __version__,
            "settings": asdict(settings), "actors": [asdict(a) for a in inputs.actors],
            "takes": [asdict(t) for t in inputs.takes], "sample": inputs.sample, "combined": list(plan.combined),
            "cells": len(plan.cells), "notes": plan.notes, "runs": runs}
