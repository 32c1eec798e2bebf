"""The paper as one resumable run: plan, layouts, cells in parallel, findings and the report."""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .inputs import FORMAT_TAG, FORMAT_VERSION, Inputs, MANIFEST, PaperSettings, Progress, _COST, check_actors
from .plan import Plan, build_layouts, make_plan
from .cells import _Task, _run_task, cell_signature, per_vertex_path
from .findings import Finding, assess
from .report import write_paper_report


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
    from ..files import read_result, write_json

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
    from .. import __version__

    runs = list(old.get("runs", [])) if old and old.get("format") == FORMAT_TAG else []
    return {"format": FORMAT_TAG, "version": FORMAT_VERSION, "mocaptools": __version__,
            "settings": asdict(settings), "actors": [asdict(a) for a in inputs.actors],
            "takes": [asdict(t) for t in inputs.takes], "sample": inputs.sample, "combined": list(plan.combined),
            "cells": len(plan.cells), "notes": plan.notes, "runs": runs}


