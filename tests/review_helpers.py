"""A solved session on the bundled sample rig for the review tests and benchmark (not a test module).

The way a user makes one: a layout placed on the rig, a model trained on a
synthetic ROM, a simulated capture (jitter, gaps, a label swap, head motion)
written as C3D, and ``mocaptools solve`` writing the glb and the JSON report.
"""

from __future__ import annotations

from pathlib import Path

from mocaptools import io, synth
from mocaptools.simulate.noise import Gaps, HeadMotion, Jitter, LabelSwap
from mocaptools.simulate import simulate
from mocaptools.io.c3d import write_markers
from mocaptools.layout.empirical import place
from mocaptools.sample import make_sample_rig
from mocaptools.solve.model import save_model, train_model

LAYOUT = "facerobot35-like"


def make_session(folder: Path, *, seconds: float = 6.0, rate: float = 120.0, swaps: int = 2, seed: int = 0,
                 rig=None) -> dict[str, Path]:
    """Write rig.glb, layout.json, model.npz, take.c3d, then solve: take.glb and report.json. Returns their paths.

    ``rig``: the face (default: the bundled sample rig).
    """
    from cli_helpers import run

    folder.mkdir(parents=True, exist_ok=True)
    rig = make_sample_rig() if rig is None else rig
    paths = {"rig": io.write_rig(rig, folder / "rig.glb")}
    layout = place(LAYOUT, rig)
    paths["layout"] = layout.save(folder / "layout.json")
    rom = synth.rom(rig.shape_names, seconds=40, fps=30.0, seed=seed)
    paths["model"] = save_model(train_model(rig, layout, rom, solver="prior", rig_path=str(paths["rig"])),
                                folder / "model.npz")
    perf = synth.performance(rig.shape_names, seconds=seconds, fps=30.0, seed=seed + 1)
    noise = [Jitter(0.1), Gaps(count=4, mean_length_frames=8), LabelSwap(count=swaps, mean_length_frames=40),
             HeadMotion(rotation_deg=5.0, translation_mm=10.0)]
    take, _ = simulate(rig, layout, perf, noise=noise, rate=rate, seed=seed)
    paths["take"] = write_markers(take, folder / "take.c3d")
    paths["solved"], paths["report"] = folder / "take.glb", folder / "report.json"
    # --keep-labels: the swaps stay in the solve (as without a labelling step) and are flagged, for the page to show
    result = run("solve", paths["take"], "--model", paths["model"], "-o", paths["solved"], "--report", paths["report"],
                 "--keep-labels")
    if result.exit_code != 0:
        raise RuntimeError(result.output)
    return paths
