"""``mocaptools paper``: the paper's Figs. 4, 6, 7, 8 as one resumable run (reduced sweeps on sample actors)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mocaptools import io
from mocaptools.errors import LayoutError
from mocaptools.evaluate import vertex_rms_mm
from mocaptools.paper import (
    MAN_SETS,
    PAPER_FINDINGS,
    STAR_SETS,
    Comparison,
    PaperSettings,
    compare,
    base_config,
    figure_sweeps,
    load_rig,
    make_inputs,
    make_plan,
    paper_key,
    run_paper,
)
from mocaptools.sample import make_sample_rig
from mocaptools.solve.model import train_model
from cli_helpers import run

ROOT = Path(__file__).resolve().parents[1]
#: The reduced sweep of the CLI run below: 50 layouts per (solver, jitter) on 4 sample actors.
CLI_ARGS = ("--sample", "--quick", "--solver", "ridge", "--solver", "lsq", "--jitter-mm", "0,0.5", "-j", "1")
QUICK = PaperSettings.quick(solvers=("ridge", "lsq"), jitters_mm=(0.0, 0.5), jobs=1)




def cell_files(root: Path) -> list[Path]:
    """The study engine's cells: one per (paper cell, test take)."""
    return sorted((root / "cells").glob("*.json"))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "report"
    r = run("paper", *CLI_ARGS, "-o", out)
    assert r.exit_code == 0, r.output
    return out, r.output


# -- the plan ------------------------------------------------------------------------------------


def test_plan_has_every_figure_and_shares_cells():
    s = QUICK.checked()
    plan = make_plan(make_inputs(sample=True, settings=s), s)
    per = len(s.solvers) * len(s.jitters_mm)
    # STAR 4×4 + MAN 4×4 + K-means_A, _B and _BCD on A and B (Fig. 7) + _BCD on C and D (Fig. 8), per count
    assert len(plan.cells) == per * (16 + 16 + 6 * len(s.marker_counts))
    assert plan.combined == ("B", "C", "D") and not plan.notes
    star_a = plan.cells[("A", "mpeg4-53@A", "lsq", 0.5)]
    assert star_a.figures == ("fig4", "fig8")
    km = plan.cells[("A", "kmeans30-BCD", "lsq", 0.5)]
    assert km.figures == ("fig7", "fig8")
    assert {c.actor for c in plan.figure("fig7")} == {"A", "B"}
    assert {c.actor for c in plan.figure("fig8") if c.layout.id == "kmeans30-BCD"} == {"A", "B", "C", "D"}
    assert ("C", "kmeans30-C", "lsq", 0.5) not in plan.cells


def test_fewer_than_three_actors_skip_fig7_with_a_note():
    s = QUICK.checked()
    inputs = make_inputs(sample=True, settings=s)
    two = replace(inputs, actors=inputs.actors[:2])
    plan = make_plan(two, s)
    assert not plan.figure("fig7")
    assert any(n.startswith("Fig. 7 skipped") for n in plan.notes)
    assert plan.combined == ("B",)
    assert {c.layout.id for c in plan.figure("fig8") if c.layout.group == "K-means"} == {"kmeans10-B", "kmeans30-B",
                                                                                         "kmeans50-B"}


# -- the significance rule ------------------------------------------------------------------------


def _cell(blocks, frames=30):
    b = np.asarray(blocks, dtype=np.float64)
    rms = float(np.sqrt(b.sum() / (frames * b.size * 1000)))
    return {"metrics": {"vertex_rms_mm": rms}, "blocks": {"sq_sums_mm2": b.tolist(), "frames": [frames] * b.size}}


def test_compare_rule():
    rng = np.random.default_rng(3)
    base = rng.gamma(2.0, 1.0, 80)
    same = compare(_cell(base * 1.05), _cell(base))
    assert same.verdict == "same" and same.ratio == pytest.approx(np.sqrt(1.05))
    worse = compare(_cell(base * 4.0), _cell(base))
    assert worse == Comparison(pytest.approx(2.0), pytest.approx(2.0), pytest.approx(2.0), "higher")
    better = compare(_cell(base), _cell(base * 2.0 + rng.gamma(0.5, 0.1, 80)))
    assert better.verdict == "lower" and better.high < 1.0
    # a 30 % difference carried by one block out of three is not significant
    spiky = compare(_cell([1.0, 1.0, 1.7]), _cell([1.0, 1.0, 1.0]))
    assert spiky.ratio > 1.1 and spiky.low <= 1.0 and spiky.verdict == "same"
    tiny = compare(_cell([1e-9] * 10), _cell([1e-14] * 10))
    assert tiny.verdict == "same"


# -- the CLI run ----------------------------------------------------------------------------------


def test_report_has_plots_tables_and_every_finding(report):
    out, output = report
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "## Paper findings vs ours" in text
    for finding in PAPER_FINDINGS.values():
        assert f"### {finding}" in text
    for fig in ("Fig. 4", "Fig. 5", "Fig. 6", "Fig. 7", "Fig. 8"):
        assert f"## {fig}" in text
    pngs = [line.split("](")[1].rstrip(")") for line in text.splitlines() if line.startswith("![")]
    assert len(pngs) == 5 * 2  # five figures × two jitter levels
    for name in pngs:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert "experiments: " in output and "computed, 0 reused" in output
    manifest = json.loads((out / "paper.json").read_text())
    assert manifest["runs"][-1]["computed"] == manifest["cells"]


def test_heat_maps_come_from_the_first_actors_per_vertex_errors(report):
    """Fig. 5: the first actor's cells keep per-vertex errors (whose RMS is the cell's), the others do not."""
    out, _ = report
    cells = [json.loads(p.read_text()) for p in cell_files(out)]
    kept = sorted((out / "cells").glob("*.npy"))
    assert kept and {p.stem for p in kept} == {c["key"] for c in cells if c["actor"] == "A"}
    cell = next(c for c in cells if c["actor"] == "A" and c["method"] == "mpeg4-53" and c["solver"] == "lsq"
                and c["factors"] == {"jitter.sigma_mm": 0.5})
    pv = np.load(out / "cells" / f"{cell['key']}.npy")
    assert pv.shape == (3002,) and pv.dtype == np.float32
    assert float(np.sqrt(np.mean(pv.astype(np.float64) ** 2))) == pytest.approx(cell["metrics"]["vertex_rms_mm"],
                                                                                 rel=1e-5)
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "![Fig. 5, lsq, jitter 0.5 mm](fig5_heatmaps_j0.5.png)" in text or "![Fig. 5, ridge, jitter 0.5 mm]" in text
    assert (out / "fig5_heatmaps_j0.5.png").stat().st_size > 50_000


def test_results_csv_holds_every_cell_of_every_figure(report):
    out, _ = report
    rows = list(csv.DictReader(open(out / "results.csv", encoding="utf-8")))
    s = QUICK.checked()
    plan = make_plan(make_inputs(sample=True, settings=s), s)
    assert len(rows) == sum(len(plan.figure(f)) for f in ("fig4", "fig6", "fig7", "fig8"))
    assert len(cell_files(out)) == len(plan.cells)  # one test take: one study cell per paper cell
    assert {r["layout"] for r in rows if r["figure"] == "fig4"} == set(STAR_SETS)
    assert {r["layout"] for r in rows if r["figure"] == "fig6"} == set(MAN_SETS)
    assert all(r["error"] == "" and np.isfinite(float(r["vertex_rms_mm"])) for r in rows)
    # learned solvers train with the test jitter, the rig-aware one needs no training markers
    assert {(r["solver"], r["jitter_mm"], r["train_jitter_mm"]) for r in rows} == {
        ("ridge", "0.0", "0.0"), ("ridge", "0.5", "0.5"), ("lsq", "0.0", "0.0"), ("lsq", "0.5", "0.0")}
    # marker jitter costs accuracy on every cell, and the noise-free rig-aware solve of a full-rank set is exact
    by = {(r["figure"], r["actor"], r["layout"], r["solver"], r["jitter_mm"]): float(r["vertex_rms_mm"]) for r in rows}
    for (fig, a, lay, s_, j), e in by.items():
        if j == "0.0":
            assert by[(fig, a, lay, s_, "0.5")] > e
    assert by[("fig4", "C", "sign3d60-like", "lsq", "0.0")] < 1e-6
    assert 0.05 < by[("fig4", "C", "sign3d60-like", "lsq", "0.5")] < 1.0
    # the eq. 5 RMSE is the vertex RMS times sqrt(number of vertices)
    r = next(r for r in rows if r["solver"] == "lsq" and r["jitter_mm"] == "0.5")
    assert float(r["mesh_rmse_mm"]) == pytest.approx(float(r["vertex_rms_mm"]) * np.sqrt(3002), rel=1e-9)


def test_a_cell_equals_an_independent_solve(report):
    """A paper cell is the study's cell: the layout from the combined actors, a model trained with the cell's
    jitter, the take simulated with the study's jitter model at the study seed, the error over every vertex."""
    from mocaptools.layout.kmeans import KMeansLayout
    from mocaptools.simulate import simulate
    from mocaptools.study.inputs import load_rom, load_take

    out, _ = report
    s = QUICK.checked()
    inputs = make_inputs(sample=True, settings=s)
    cfg = base_config(inputs, s)
    actor = inputs.actors[1]
    rows = {(r["figure"], r["actor"], r["layout"], r["solver"], r["jitter_mm"]): r
            for r in csv.DictReader(open(out / "results.csv", encoding="utf-8"))}
    row = rows[("fig8", "B", "K-means30_B+C+D", "ridge", "0.5")]
    rigs = [load_rig(a, s) for a in inputs.actors[1:]]
    layout = KMeansLayout(30, random_state=s.seed, representative="centroid").fit(rigs, [load_rom(cfg, r, a.rig) for r, a in
                                                              zip(rigs, inputs.actors[1:])]).layout_
    rig = rigs[0]
    model = train_model(rig, layout, load_rom(cfg, rig, actor.rig), solver="ridge", jitter_mm=0.5, seed=s.seed)
    take, truth = simulate(rig, layout, load_take(cfg, inputs.takes[0], rig),
                           noise=[{"name": "jitter", "sigma_mm": 0.5}], seed=s.seed)
    expected = vertex_rms_mm(rig, truth.curves.weights, model.predict(take.positions))
    assert float(row["vertex_rms_mm"]) == pytest.approx(expected, rel=1e-9)
    assert row["n_markers"] == "30" and int(row["n_frames"]) == truth.curves.n_frames


def test_the_figures_are_study_sweeps_sharing_their_cells():
    s = QUICK.checked()
    inputs = make_inputs(sample=True, settings=s)
    plan = make_plan(inputs, s)
    sweeps = figure_sweeps(inputs, s, plan)
    assert sorted(cfg.trained_on[0] for cfg, _ in sweeps) == ["B+C+D", "self"]
    keys = {}
    for cfg, cells in sweeps:
        for c in cells:
            keys.setdefault(paper_key(c, plan), set()).add(cfg.cell_key(c))
    # every paper cell is exactly one study cell per test take, whichever figures show it
    assert set(keys) == set(plan.cells) and all(len(v) == len(inputs.takes) for v in keys.values())
    combined = next(cfg for cfg, _ in sweeps if cfg.trained_on == ["B+C+D"])
    assert [a.spec for a in combined.layout_actors(inputs.actors[0].rig, "B+C+D")] == ["B", "C", "D"]
    cell = next(c for cfg, cells in sweeps for c in cells if c.solver.name == "lsq")
    ridge = next(c for cfg, cells in sweeps for c in cells if c.solver.name == "ridge")
    # learned solvers train with the cell's jitter, rig-aware ones with none
    assert combined.training_jitter(cell) == 0.0
    assert combined.training_jitter(ridge) == dict(ridge.noise.factors)["jitter.sigma_mm"]


def test_rerun_reuses_cells_and_recomputes_missing_ones(report):
    out, _ = report
    files = cell_files(out)
    before = {p: json.loads(p.read_text())["metrics"] for p in files}
    gone = files[:3]
    for p in gone:
        p.unlink()
    heat = next(p for p in files[3:] if json.loads(p.read_text())["actor"] == "A")
    heat.with_suffix(".npy").unlink()  # a heat-map cell without its per-vertex errors is computed again
    inputs = make_inputs(sample=True, settings=QUICK)
    run_ = run_paper(inputs, out, QUICK)
    assert (run_.computed, run_.reused) == (4, len(files) - 4)
    assert heat.with_suffix(".npy").is_file()
    for p in gone:
        assert json.loads(p.read_text())["metrics"] == before[p]


def test_interrupted_run_keeps_finished_cells_and_resumes(tmp_path):
    s = PaperSettings.quick(solvers=("lsq",), jitters_mm=(0.1,), marker_counts=(10, 30), jobs=1)
    inputs = make_inputs(sample=True, settings=s)
    inputs = replace(inputs, actors=inputs.actors[:2])
    seen = []

    def stop_after_some(stage, done, total):
        seen.append((stage, done, total))
        if stage == "cells" and done >= 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_paper(inputs, tmp_path, s, progress=stop_after_some)
    kept = cell_files(tmp_path)
    total = seen[-1][2]
    assert total == 20 and 5 <= len(kept) < total  # STAR 8 + MAN 8 + K-means_B on A and B, 2 sizes
    assert not list(tmp_path.rglob("*.part"))
    again = run_paper(inputs, tmp_path, s)
    assert (again.reused, again.computed) == (len(kept), total - len(kept))
    text = again.report.read_text(encoding="utf-8")
    assert "Fig. 7 skipped" in text and "fig7_" not in text


def test_a_failing_solve_is_recorded_and_retried_on_the_next_run(tmp_path, monkeypatch):
    import mocaptools.solve.model as model_module

    s = PaperSettings.quick(solvers=("lsq",), jitters_mm=(0.1,), marker_counts=(10, 30), jobs=1)
    inputs = make_inputs(sample=True, settings=s)
    inputs = replace(inputs, actors=inputs.actors[:2])
    real = model_module.train_model

    def flaky(rig, layout, *args, **kw):
        if layout.name == "signcom41-like" and rig is load_rig(inputs.actors[1], s):
            raise np.linalg.LinAlgError("SVD did not converge")
        return real(rig, layout, *args, **kw)

    monkeypatch.setattr(model_module, "train_model", flaky)
    first = run_paper(inputs, tmp_path, s)
    assert first.failed == ["signcom41-like on B, lsq, 0.1 mm: LinAlgError: SVD did not converge"]
    text = first.report.read_text(encoding="utf-8")
    assert "**1 cell(s) failed**" in text
    row = next(r for r in csv.DictReader(open(tmp_path / "results.csv", encoding="utf-8"))
               if r["layout"] == "signcom41-like" and r["actor"] == "B" and r["figure"] == "fig4")
    assert row["vertex_rms_mm"] == "" and "LinAlgError" in row["error"]
    monkeypatch.setattr(model_module, "train_model", real)
    second = run_paper(inputs, tmp_path, s)
    assert (second.computed, second.reused, second.failed) == (1, 19, [])


# -- bad input ------------------------------------------------------------------------------------------


def test_rigs_of_different_topology_fail_in_one_line(tmp_path):
    small = tmp_path / "small.glb"
    io.write_rig(make_sample_rig(n_vertices_hint=1200), small)
    r = run("paper", "--rigs", ROOT / "samples" / "sample_rig.glb", small, "-o", tmp_path / "out")
    assert r.exit_code == 1
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("Error: small.glb:") and "topology" in line
    assert not (tmp_path / "out" / "cells").exists()


@pytest.mark.parametrize("args, message", [
    (("--sample", "--rigs", "a.glb"), "not both"),
    ((), "no actors"),
    (("--rigs", "missing_A.glb", "missing_B.glb"), "missing_A.glb: no such rig file"),
    (("--sample", "--solver", "nosuch"), "unknown solver 'nosuch'"),
    (("--sample", "--rom", "r1.json", "--rom", "r2.json"), None),
    (("--sample", "--rom", "r1.json", "--takes", "r2.json", "r1.json"), "r1.json: this test take is the ROM"),
])
def test_bad_arguments_fail_in_one_line(tmp_path, args, message):
    for i, name in enumerate(("r1.json", "r2.json")):
        (tmp_path / name).write_text(json.dumps({"file": i}))
    args = tuple(str(tmp_path / a) if a.startswith("r") and a.endswith(".json") else a for a in args)
    r = run("paper", *args, "-o", tmp_path / "out")
    assert r.exit_code == 1
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("Error:")
    assert (message or "ROM files for 4 actors") in last


def test_bad_marker_counts_are_a_usage_error(tmp_path):
    r = run("paper", "--sample", "--markers", "10,x", "-o", tmp_path / "out")
    assert r.exit_code == 2 and "marker counts" in r.output


def test_sample_and_rig_file_of_other_actor_are_rejected_before_work(tmp_path):
    from mocaptools.paper import check_actors

    s = QUICK.checked()
    inputs = make_inputs([ROOT / "samples" / "sample_rig.glb"], settings=s)
    rigs = check_actors(inputs, s)
    assert rigs[0].n_vertices == make_sample_rig().n_vertices
    bare = make_sample_rig()
    bare.landmarks = {}
    nolm = tmp_path / "nolm.glb"
    io.write_rig(bare, nolm)
    with pytest.raises(LayoutError, match="nolm.glb: rig has no 68"):
        check_actors(make_inputs([nolm], settings=s), s)


# -- real data ----------------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.slow
def test_one_ict_actor_with_the_real_takes(shared_data, tmp_path):
    s = PaperSettings(solvers=("ridge",), marker_counts=(30,), jitters_mm=(0.1,), rom_seconds=40.0, jobs=1)
    takes = [shared_data / "curves" / "livelinkface_performance.csv", shared_data / "curves" / "livelinkface_short_take.csv"]
    inputs = make_inputs([shared_data / "ict-facekit" / "actor_A.glb"], takes=takes, settings=s)
    result = run_paper(inputs, tmp_path, s)
    assert result.n_cells == 9 and result.computed == 9  # 4 STAR + 4 MAN + K-means30 of the actor itself
    cell = result.cells[("A", "kmeans30-A", "ridge", 0.1)]
    assert [t["frames"] for t in cell["takes"]] == [2028, 328]
    assert cell["n_frames"] == 2356 and cell["n_vertices"] == 11248
    assert 0.02 < cell["metrics"]["vertex_rms_mm"] < 0.5
    assert set(cell["metrics"]["regions_mm"]) == {"brows", "eyes", "nose", "cheeks", "mouth", "jaw"}


def _square_or_fail(x):
    if x < 0:
        raise ValueError(f"cannot draw {x}")
    return x * x


def test_report_figures_are_drawn_in_order_on_forked_processes_and_errors_reach_the_caller():
    from mocaptools.paper.report import _draw_all

    tasks = [(_square_or_fail, (i,)) for i in range(7)]
    assert _draw_all(tasks, 2) == _draw_all(tasks, 1) == [i * i for i in range(7)]
    with pytest.raises(ValueError, match="cannot draw -1"):
        _draw_all(tasks + [(_square_or_fail, (-1,))], 2)
