"""Running studies: shared work done once, results kept per cell, resume after SIGKILL with nothing lost."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocaptools.errors import ConfigError
from mocaptools.study import load_config, run_study
from optional import missing

TINY = """\
[study]
name = "tiny"
actors = ["sample:0", "sample:2"]
takes = ["performance:5"]
seeds = [0, 1]
take_seconds = 4.0
sample_vertices = 1200

[rom]
seconds = 20.0

[layouts]
methods = ["kmeans", "greedy"]
n_markers = [8, 12]

[solvers]
names = ["ridge"]

[[noise]]
name = "jitter"
levels.sigma_mm = [0.05, 1.0]
"""


def config(tmp_path: Path, text: str = TINY, name: str = "study.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return load_config(p)


def cell_files(root: Path) -> dict[str, tuple[int, bytes]]:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (root / "cells").glob("*.json")}


def test_tiny_study_shares_work_and_resumes_without_recomputing(tmp_path):
    cfg = config(tmp_path)
    root = tmp_path / "out"
    stages = []
    run = run_study(cfg, root, jobs=1, progress=lambda s, d, t: stages.append((s, d, t)))
    assert run.n_cells == 32 and run.computed == 32 and run.reused == 0 and not run.failed
    # one layout per (actor, method, K), one model per (actor, layout, solver): not one per cell
    assert run.layouts_fitted == 2 * 2 * 2 and run.models_trained == 8
    assert len(list((root / "cache" / "layouts").glob("*.json"))) == 8
    assert len(list((root / "cache" / "models").glob("*.npz"))) == 8
    assert stages[-1] == ("cells", 32, 32)
    rms = {(r["method"], r["n_markers"], r["factors"]["jitter.sigma_mm"], r["actor"], r["seed"]): r["metrics"]["vertex_rms_mm"]
           for r in run.results}
    assert all(np.isfinite(v) and v > 0 for v in rms.values())
    # 20× more jitter costs accuracy in every (layout, actor, seed)
    for (m, k, j, a, s), v in rms.items():
        if j == 0.05:
            assert rms[(m, k, 1.0, a, s)] > v
    before = cell_files(root)
    again = run_study(cfg, root, jobs=1)
    assert again.computed == 0 and again.reused == 32 and again.layouts_fitted == 0 and again.models_trained == 0
    assert cell_files(root) == before  # same bytes, same mtimes: nothing recomputed
    log = [json.loads(line) for line in (root / "runs.jsonl").read_text().splitlines()]
    assert [(e["computed"], e["reused"]) for e in log] == [(32, 0), (0, 32)]
    # the report and the CSV cover every cell
    csv_rows = (root / "results.csv").read_text().splitlines()
    assert len(csv_rows) == 33 and "jitter.sigma_mm" in csv_rows[0]
    assert (root / "report.md").read_text().count("| kmeans |") >= 2
    fresh = run_study(cfg, root, jobs=1, fresh=True, report=False)
    assert fresh.computed == 32 and fresh.layouts_fitted == 8
    assert {r["key"]: r["metrics"] for r in fresh.results} == {r["key"]: r["metrics"] for r in run.results}


def test_two_jobs_give_the_same_cells_as_one(tmp_path):
    text = TINY.replace('actors = ["sample:0", "sample:2"]', 'actors = ["sample:0"]')
    cfg = config(tmp_path, text)
    one = run_study(cfg, tmp_path / "one", jobs=1, report=False)
    two = run_study(cfg, tmp_path / "two", jobs=2, report=False)
    assert {r["key"]: r["metrics"] for r in one.results} == {r["key"]: r["metrics"] for r in two.results}
    assert len({r["pid"] for r in two.results}) >= 1


KILLABLE = TINY.replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3, 4, 5, 6, 7]").replace(
    "levels.sigma_mm = [0.05, 1.0]", "levels.sigma_mm = [0.05, 0.5, 1.0]").replace(
    'actors = ["sample:0", "sample:2"]', 'actors = ["sample:0"]')


def test_killed_study_resumes_with_no_cell_lost_or_recomputed(tmp_path):
    """SIGKILL the whole study (process group) mid-run, rerun, compare with an uninterrupted run."""
    cfg_path = tmp_path / "study.toml"
    cfg_path.write_text(KILLABLE, encoding="utf-8")
    cfg = load_config(cfg_path)
    total = len(cfg.cells())
    root = tmp_path / "killed"
    cmd = [sys.executable, "-c", "from mocaptools.cli.main import cli; cli()", "study", str(cfg_path), "-o", str(root),
           "--jobs", "2"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (root / "cells").is_dir() and len(list((root / "cells").glob("*.json"))) >= 6:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"the study ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    time.sleep(0.5)
    survived = cell_files(root)
    assert 6 <= len(survived) < total, len(survived)
    for name, (_, data) in survived.items():  # every file there is a whole result
        assert json.loads(data)["key"] == name[:-5]
    run = run_study(cfg, root, jobs=1, report=False)
    assert run.reused == len(survived) and run.computed == total - len(survived)
    assert not list(root.rglob(".*.part"))  # interrupted writes cleaned up
    after = cell_files(root)
    assert {k: after[k] for k in survived} == survived  # finished cells untouched
    assert len(after) == total
    clean = run_study(cfg, tmp_path / "clean", jobs=1, report=False)
    assert {r["key"]: r["metrics"] for r in run.results} == {r["key"]: r["metrics"] for r in clean.results}


def test_failing_layout_is_recorded_not_fatal(tmp_path):
    text = TINY.replace("[solvers]", "[layouts.greedy]\nmin_spacing_mm = 300.0\n\n[solvers]").replace(
        'actors = ["sample:0", "sample:2"]', 'actors = ["sample:0"]')
    cfg = config(tmp_path, text)
    run = run_study(cfg, tmp_path / "out", jobs=1)
    failed = run.failed
    assert len(failed) == 8 and all(r["method"] == "greedy" for r in failed)
    assert all("constraints cannot be met" in r["error"] for r in failed)
    assert "**8 cell(s) failed**" in (tmp_path / "out" / "report.md").read_text()
    assert run_study(cfg, tmp_path / "out", jobs=1, report=False).computed == 0


def test_session_path_with_gaps_and_head_motion(tmp_path):
    text = TINY.replace('actors = ["sample:0", "sample:2"]', 'actors = ["sample:0"]').replace(
        'methods = ["kmeans", "greedy"]', 'methods = ["greedy"]').replace("seeds = [0, 1]", "seeds = [0]")
    text += '\n[[noise]]\nname = "gaps"\ncount = 4\nmean_length_frames = 5\n\n[[noise]]\nname = "head"\nrotation_deg = 3.0\n'
    cfg = config(tmp_path, text)
    assert cfg.solve_with == "session"
    run = run_study(cfg, tmp_path / "out", jobs=1, report=False)
    assert not run.failed and run.computed == 4
    for r in run.results:
        assert [s["name"] for s in r["noise_settings"]] == ["jitter", "gaps", "head"]
        assert 0 < r["metrics"]["vertex_rms_mm"] < 20


def test_results_folder_of_something_else_is_refused(tmp_path):
    cfg = config(tmp_path)
    other = tmp_path / "other"
    (other / "cells").mkdir(parents=True)
    (other / "cells" / "keep.txt").write_text("not ours")
    with pytest.raises(ConfigError, match="not a study results folder"):
        run_study(cfg, other, jobs=1, fresh=True)
    assert (other / "cells" / "keep.txt").exists()


def test_dask_cluster_gives_the_same_cells(tmp_path):
    if importlib.util.find_spec("distributed") is None:
        missing("dask", "dask[distributed] not installed (pip install 'mocaptools[study]')")
    text = TINY.replace('actors = ["sample:0", "sample:2"]', 'actors = ["sample:0"]').replace(
        'methods = ["kmeans", "greedy"]', 'methods = ["greedy"]')
    local = run_study(config(tmp_path, text), tmp_path / "loky", jobs=1, report=False)
    cfg = config(tmp_path, text + '\n[cluster]\nscheduler = "local"\n', "dask.toml")
    assert cfg.scheduler == "local"
    run = run_study(cfg, tmp_path / "dask", jobs=2, report=False)
    assert run.computed == 8
    assert {r["key"]: r["metrics"] for r in run.results} == {r["key"]: r["metrics"] for r in local.results}


def test_cells_reused_by_another_study_are_described_by_it(tmp_path):
    first = run_study(config(tmp_path), tmp_path / "out", jobs=1, report=False)
    fixed = TINY.replace("levels.sigma_mm = [0.05, 1.0]", "sigma_mm = 1.0")
    again = run_study(config(tmp_path, fixed, "fixed.toml"), tmp_path / "out", jobs=1, report=False)
    assert again.reused == 16 and again.computed == 0 and again.layouts_fitted == 0
    assert {r["noise"] for r in again.results} == {"jitter"} and all(r["factors"] == {} for r in again.results)
    old = {r["key"]: r["metrics"] for r in first.results}
    assert all(old[r["key"]] == r["metrics"] for r in again.results)


# -- what the paper's sweeps need from the engine ------------------------------------------------------------


def _engine(cfg, root, jobs=1):
    from mocaptools.study.run import Paths, _Backend, execute

    with _Backend(cfg, jobs) as parallel:
        return execute([(cfg, c) for c in cfg.cells()], Paths(root), parallel)


def test_empirical_sets_fixed_actor_groups_and_own_roms(tmp_path):
    """Empirical sets are placed on each actor; a layout chosen on a fixed group of actors is the same for every
    actor; each actor trains on its own ROM."""
    from dataclasses import replace

    from mocaptools.layout.core import Layout
    from mocaptools.study.run import Paths
    from mocaptools.study.schema import EMPIRICAL, LayoutSpec, RomSpec

    base = config(tmp_path, TINY.replace('actors = ["sample:0", "sample:2"]',
                                         'actors = ["sample:0", "sample:1", "sample:2"]'))
    a, b, c = base.actors
    own = {b.spec: RomSpec(20.0, 30.0, 7)}
    cfg = replace(base, layouts=[LayoutSpec("man15-like", 15, (), EMPIRICAL)], roms=own, noise=base.noise[:1],
                  seeds=[0])
    done, new, n_layouts, n_models = _engine(cfg, tmp_path / "e")
    assert len(new) == 3 and n_layouts == 3 and all("error" not in r for r in new)
    paths = Paths(tmp_path / "e")
    placed = {x.spec: Layout.load(paths.layout(cfg.layout_key(x, cfg.layouts[0]))) for x in cfg.actors}
    assert all(len(p) == 15 for p in placed.values())
    assert not np.array_equal(placed[a.spec].barycentric, placed[b.spec].barycentric) or \
        not np.array_equal(placed[a.spec].triangles, placed[b.spec].triangles)  # placed from each actor's landmarks
    group = f"{b.spec}+{c.spec}"
    km = replace(base, layouts=[LayoutSpec("kmeans", 8, (("random_state", 0),))], trained_on=[group], roms=own,
                 noise=base.noise[:1], seeds=[0])
    assert [x.spec for x in km.layout_actors(a, group)] == [b.spec, c.spec] == [x.spec for x in km.layout_actors(b, group)]
    assert km.layout_key(a, km.layouts[0], group) == km.layout_key(b, km.layouts[0], group)
    # b's own ROM enters the layout key: another ROM for b, another layout
    other = replace(km, roms={b.spec: RomSpec(20.0, 30.0, 8)})
    assert other.layout_key(a, km.layouts[0], group) != km.layout_key(a, km.layouts[0], group)
    done, new, n_layouts, _ = _engine(km, tmp_path / "e")
    assert n_layouts == 1 and len(new) == 3 and all("error" not in r for r in new)


def test_training_jitter_that_follows_the_noise(tmp_path):
    """``training_jitter_mm = "noise"``: learned solvers train with the cell's jitter, rig-aware ones with none."""
    from dataclasses import replace

    from mocaptools.study.schema import MATCH_NOISE, SolverSpec

    base = config(tmp_path)
    cfg = replace(base, training_jitter_mm=MATCH_NOISE, solvers=[SolverSpec("ridge"), SolverSpec("lsq")],
                  seeds=[0], layouts=base.layouts[:1], actors=base.actors[:1])
    cells = cfg.cells()
    by = {(c.solver.name, dict(c.noise.factors)["jitter.sigma_mm"]): c for c in cells}
    assert cfg.training_jitter(by[("ridge", 1.0)]) == 1.0 and cfg.training_jitter(by[("ridge", 0.05)]) == 0.05
    assert cfg.training_jitter(by[("lsq", 1.0)]) == 0.0
    keys = {k: cfg.cell_model_key(c) for k, c in by.items()}
    assert keys[("ridge", 1.0)] != keys[("ridge", 0.05)] and keys[("lsq", 1.0)] == keys[("lsq", 0.05)]
    done, new, _, n_models = _engine(cfg, tmp_path / "j")
    assert n_models == 3 and len(new) == 4
    # the study's own default keeps one fixed training jitter (its keys are those of earlier versions)
    assert base.training_jitter(base.cells()[0]) == base.training_jitter_mm == 0.2


def test_cells_keep_error_blocks_and_the_per_vertex_errors_asked_for(tmp_path):
    from dataclasses import replace

    from mocaptools.study.run import Paths, read_per_vertex

    base = config(tmp_path)
    cfg = replace(base, per_vertex=[base.actors[0].spec], evaluate_region=None, seeds=[0], layouts=base.layouts[:1])
    done, new, _, _ = _engine(cfg, tmp_path / "v")
    paths = Paths(tmp_path / "v")
    for c in cfg.cells():
        r = done[cfg.cell_key(c)]
        m, blocks = r["metrics"], r["blocks"]
        assert sum(blocks["frames"]) == r["n_frames"] == 120 and len(blocks["frames"]) == 4  # 4 s at 30 fps
        n_v = m["n_vertices"]
        assert np.sqrt(sum(blocks["sq_sums_mm2"]) / (r["n_frames"] * n_v)) == pytest.approx(m["vertex_rms_mm"], rel=1e-9)
        assert m["mesh_rmse_mm"] == pytest.approx(m["vertex_rms_mm"] * np.sqrt(n_v), rel=1e-9)
        pv = read_per_vertex(paths.per_vertex(r["key"]), n_v)
        if c.actor.spec == cfg.per_vertex[0]:
            assert pv is not None and np.sqrt(np.mean(pv ** 2)) == pytest.approx(m["vertex_rms_mm"], rel=1e-5)
            assert pv.max() == pytest.approx(m["max_vertex_rms_mm"], rel=1e-5)
        else:
            assert pv is None
    # a cell whose per-vertex errors went missing is computed again, the others are reused
    first = next(c for c in cfg.cells() if c.actor.spec == cfg.per_vertex[0])
    paths.per_vertex(cfg.cell_key(first)).unlink()
    _, again, _, _ = _engine(cfg, tmp_path / "v")
    assert [r["key"] for r in again] == [cfg.cell_key(first)]


def test_a_numerical_failure_is_recorded_not_raised(tmp_path, monkeypatch):
    import mocaptools.solve.model as model_module

    def broken(*args, **kw):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(model_module, "train_model", broken)
    cfg = config(tmp_path)
    run = run_study(cfg, tmp_path / "f", jobs=1, report=False)
    assert run.failed and all("LinAlgError: SVD did not converge" in r["error"] for r in run.failed)
    assert len(run.failed) == run.n_cells
