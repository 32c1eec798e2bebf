"""One paper cell: train, solve and measure an (actor, layout, solver, jitter); its result written atomically."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MocapError
from ..markers import jitter as add_jitter
from .inputs import (
    Actor, BLOCK_SECONDS, CELL_FORMAT, FORMAT_VERSION, Inputs, PaperSettings, _hash, derive_seed, load_rig,
    load_rom, load_takes,
)
from .plan import CellPlan, LayoutPlan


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

    from ..files import write_json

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
    from ..evaluate import evaluate, frame_errors
    from ..solve.model import is_rig_aware, train_model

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
    from ..io import atomic_path

    with atomic_path(per_vertex_path(cell_path)) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(values, dtype=np.float32), allow_pickle=False)


def _read_per_vertex(cell_path: Path, n_vertices: int) -> np.ndarray | None:
    try:
        v = np.load(per_vertex_path(cell_path), allow_pickle=False)
    except (OSError, ValueError):
        return None
    return v.astype(np.float64) if v.shape == (n_vertices,) else None


