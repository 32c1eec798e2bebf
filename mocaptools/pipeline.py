"""The main job as one function: what ``mocaptools demo`` runs.

rig → curves → layout → capture → solve → evaluate on the bundled sample rig,
each step calling the library function a user would call, and each output
written (atomically) as soon as it is ready.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import io, synth
from .sample import make_sample_rig


def run_demo(out: Path, *, n_markers: int = 20, rom_seconds: float = 60.0, take_seconds: float = 20.0,
             jitter_mm: float = 0.1, seed: int = 0, echo: Callable[[str], Any] = print) -> dict[str, Any]:
    """Run the demo into ``out``; returns the summary written to ``summary.json``."""
    from .simulate.noise import Gaps, HeadMotion, Jitter
    from .simulate import simulate
    from .io.c3d import write_markers
    from .layout.empirical import place
    from .layout.greedy import GreedyLayout
    from .layout.kmeans import KMeansLayout
    from .layout.template import write_template

    out.mkdir(parents=True, exist_ok=True)
    rig = make_sample_rig()
    rig_path = io.write_rig(rig, out / "rig.glb")
    echo(f"[1/8] rig       {rig_path.name}: {rig.n_vertices:,} vertices, {rig.n_shapes} shapes, 68 landmarks")

    rom = synth.rom(rig.shape_names, seconds=rom_seconds, fps=30.0, seed=seed)
    take = synth.performance(rig.shape_names, seconds=take_seconds, fps=30.0, seed=seed + 1)
    io.write_curves(rom, out / "rom.json")
    io.write_curves(take, out / "take_truth.glb", rig=rig)
    echo(f"[2/8] curves    rom.json ({rom.n_frames} frames), take_truth.glb ({take.n_frames} frames at {take.fps:g} fps)")

    layouts = {
        "kmeans": KMeansLayout(n_markers, random_state=seed).fit(rig, rom).layout_,
        "greedy": GreedyLayout(n_markers, min_spacing_mm=10.0).fit(rig, rom).layout_,
        "facerobot35-like": place("facerobot35-like", rig),
    }
    for name, lay in layouts.items():
        lay.save(out / f"layout_{name}.json")
    echo("[3/8] layouts   " + ", ".join(f"{n} ({len(l)} markers)" for n, l in layouts.items()))

    files = write_template(layouts["greedy"], rig, out / "template", name="greedy")
    echo(f"[4/8] template  {files.front.relative_to(out)}, {files.side.relative_to(out)}, "
         f"{files.gltf.relative_to(out)}, {files.c3d.relative_to(out)}")

    noise = [Jitter(jitter_mm), Gaps(count=6, mean_length_frames=8), HeadMotion(rotation_deg=5.0, translation_mm=10.0)]
    captured, truth = simulate(rig, layouts["greedy"], take, noise=noise, rate=120.0, seed=seed)
    write_markers(captured, out / "take.c3d")
    echo(f"[5/8] capture   take.c3d: {captured.n_markers} markers, {captured.n_frames} frames at 120 Hz "
         f"(jitter {jitter_mm} mm, gaps, head motion)")

    results = _solve_and_evaluate(out, rig, rig_path, layouts, rom, take, truth, jitter_mm, seed, echo)
    summary = {"rig": rig.name, "markers": n_markers, "jitter_mm": jitter_mm, "seed": seed, "results": results}
    with io.atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    _report(out, summary)
    return summary


def _solve_and_evaluate(out, rig, rig_path, layouts, rom, take, truth, jitter_mm, seed, echo) -> dict[str, Any]:
    from .session import solve_take
    from .evaluate import vertex_rms_mm
    from .solve.model import save_model, train_model

    results: dict[str, Any] = {}
    model = train_model(rig, layouts["greedy"], rom, solver="prior", rig_path=str(rig_path))
    save_model(model, out / "model.npz")
    echo("[6/8] train     model.npz (greedy layout, prior solver)")
    solved = solve_take(out / "take.c3d", model, rig=rig)
    io.write_curves(solved.curves, out / "take_solved.glb", rig=rig)
    io.write_curves(solved.curves, out / "take_solved.csv", flavour="livelink")
    echo(f"[7/8] solve     take_solved.glb, take_solved.csv (marker fit median {solved.report['residual_mm']['median']:.3f} mm)")
    rms = vertex_rms_mm(rig, truth.curves.weights, solved.curves.weights)
    results["captured take, greedy layout"] = round(float(rms), 4)
    for name, lay in layouts.items():
        m = train_model(rig, lay, rom, solver="prior")
        est = m.predict(_noisy(lay.tracks(rig, take.weights), jitter_mm, seed))
        results[f"virtual markers, {name} ({len(lay)})"] = round(float(vertex_rms_mm(rig, take.weights, est)), 4)
    echo("[8/8] evaluate  " + "; ".join(f"{k}: {v:.3f} mm" for k, v in results.items()))
    return results


def _noisy(tracks: np.ndarray, jitter_mm: float, seed: int) -> np.ndarray:
    from .markers import jitter

    return jitter(tracks, jitter_mm, np.random.default_rng(seed))


def _report(out: Path, summary: dict[str, Any]) -> None:
    lines = [
        "# mocaptools demo report", "",
        f"Sample rig, {summary['markers']} markers per optimised layout, jitter {summary['jitter_mm']} mm, seed {summary['seed']}.",
        "", "| what | per-vertex RMS (mm) |", "|---|---|",
    ]
    lines += [f"| {k} | {v:.4f} |" for k, v in summary["results"].items()]
    lines += ["", "Files: `rig.glb`, `rom.json`, `take_truth.glb`, `layout_*.json`, `template/`, `take.c3d`,",
              "`model.npz`, `take_solved.glb` (plays in Blender), `take_solved.csv` (Live Link Face).", ""]
    with io.atomic_path(out / "report.md") as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
