"""Studies across actors: layouts chosen on the other actors (leave one out) and models of another rig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mocaptools.errors import ConfigError
from mocaptools.layout.core import Layout
from mocaptools.study import load_config, run_study
from mocaptools.study.run import load_actor, relocate

CROSS = """\
[study]
actors = ["sample:0", "sample:1", "sample:2"]
model_rigs = ["self", "sample:3"]
takes = ["performance:7"]
seeds = [0]
take_seconds = 4.0
sample_vertices = 1200

[rom]
seconds = 20.0

[layouts]
methods = ["kmeans", "greedy"]
n_markers = [12]
trained_on = ["self", "others"]

[solvers]
names = ["lsq"]

[[noise]]
name = "jitter"
levels.sigma_mm = [0.0, 0.3]
"""


def config(tmp_path: Path, text: str = CROSS):
    p = tmp_path / "study.toml"
    p.write_text(text, encoding="utf-8")
    return load_config(p)


@pytest.fixture(scope="module")
def cross_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cross")
    cfg = config(tmp)
    return cfg, run_study(cfg, tmp / "out", jobs=1)


def test_factors_cross_and_defaults_keep_the_old_keys(tmp_path):
    cfg = config(tmp_path)
    assert len(cfg.cells()) == 3 * 2 * 2 * 2 * 2
    assert cfg.variants[:4] == ["kmeans", "kmeans/sample:3", "kmeans@others", "kmeans@others/sample:3"]
    plain = config(tmp_path, CROSS.replace('model_rigs = ["self", "sample:3"]\n', "").replace(
        'trained_on = ["self", "others"]\n', ""))
    c = plain.cells()[0]
    assert plain.layout_key(c.actor, c.layout) == plain.layout_key(c.actor, c.layout, "self")
    # a cell of the defaults is named as before the factors existed (results folders keep their cells)
    assert plain.cell_model_key(c) == plain.model_key(c.actor, c.layout, c.solver)


def test_leave_one_out_layout_is_chosen_on_the_other_actors_only(cross_run):
    cfg, run = cross_run
    a, b, c = cfg.actors
    spec = cfg.layouts[0]
    assert [s.spec for s in cfg.layout_actors(a, "others")] == ["sample:1", "sample:2"]
    # the two other actors' layout: the same for no two held-out actors, different from the actor's own
    keys = {cfg.layout_key(x, spec, "others") for x in cfg.actors}
    assert len(keys) == 3 and cfg.layout_key(a, spec, "others") != cfg.layout_key(a, spec)
    saved = json.loads((run.root / "cache" / "layouts" / f"{cfg.layout_key(a, spec, 'others')}.json").read_text())
    assert saved["study"]["trained_on"] == ["sample:1", "sample:2"]
    own = Layout.load(run.root / "cache" / "layouts" / f"{cfg.layout_key(a, spec)}.json")
    loo = Layout.load(run.root / "cache" / "layouts" / f"{cfg.layout_key(a, spec, 'others')}.json")
    assert not np.array_equal(own.triangles, loo.triangles)


def test_every_cell_is_measured_and_the_report_has_both_tables(cross_run):
    cfg, run = cross_run
    assert run.n_cells == 48 and not run.failed
    kinds = {(r["trained_on"], r["model_rig"]) for r in run.results}
    assert kinds == {("self", "self"), ("others", "self"), ("self", "sample:3"), ("others", "sample:3")}
    text = (run.root / "report.md").read_text()
    assert "## Leave one actor out" in text and "unseen sample:0" in text
    assert "## The rig is not the actor" in text and "model of `sample:3`" in text
    header = (run.root / "results.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["trained_on", "model_rig"]


def test_another_rigs_model_is_exact_on_its_rig_and_not_on_the_actor(cross_run):
    """At 0 mm jitter the actor's own lsq model recovers the weights exactly from a greedy layout (it sees every
    shape); another rig's cannot (the rig mismatch), and that error is measured on the actor."""
    cfg, run = cross_run
    rms = {(r["actor"], r["trained_on"], r["model_rig"], r["factors"]["jitter.sigma_mm"]): r["metrics"]["vertex_rms_mm"]
           for r in run.results if r["method"] == "greedy"}
    for a in ("sample:0", "sample:1", "sample:2"):
        assert rms[(a, "self", "sample:3", 0.0)] > 10 * max(rms[(a, "self", "self", 0.0)], 1e-4)
        assert rms[(a, "self", "self", 0.3)] > rms[(a, "self", "self", 0.0)]


def test_relocate_moves_the_actors_neutral_onto_the_rigs(cross_run):
    from mocaptools.simulate import simulate
    from mocaptools.curves import Curves

    cfg, _ = cross_run
    actor, other = load_actor(cfg.actors[0], 1200), load_actor(cfg.model_rigs[1], 1200)
    layout = Layout.load(next((cross_run[1].root / "cache" / "layouts").glob("*.json")))
    neutral = Curves(np.zeros((3, actor.n_shapes)), actor.shape_names, fps=30.0)
    take, _ = simulate(actor, layout, neutral, seed=0)
    moved = relocate(take, layout, actor, other)
    np.testing.assert_allclose(moved.positions, np.broadcast_to(layout.positions(other), moved.positions.shape),
                               atol=1e-12)


@pytest.mark.parametrize("change, needle, reason", [
    ('trained_on = ["self", "others"]', 'trained_on = ["self", "nobody"]', "'trained_on' must hold"),
    ('model_rigs = ["self", "sample:3"]', 'model_rigs = ["self", "nowhere.glb"]', "no such file"),
    ('levels.sigma_mm = [0.0, 0.3]', 'levels.sigma_mm = [0.0, 0.3]\n[[noise]]\nname = "gaps"\ncount = 1',
     "cannot be combined with noise that needs the session"),
])
def test_bad_cross_actor_configs_are_refused_at_their_line(tmp_path, change, needle, reason):
    with pytest.raises(ConfigError, match=reason) as err:
        config(tmp_path, CROSS.replace(change, needle))
    assert str(err.value).startswith(f"{tmp_path / 'study.toml'}:")


def test_leave_one_out_needs_two_actors(tmp_path):
    text = CROSS.replace('actors = ["sample:0", "sample:1", "sample:2"]', 'actors = ["sample:0"]')
    with pytest.raises(ConfigError, match="at least 2 actors"):
        config(tmp_path, text)


def test_rigs_of_another_mesh_are_refused(tmp_path):
    text = CROSS.replace('sample_vertices = 1200', 'sample_vertices = 1200').replace(
        'model_rigs = ["self", "sample:3"]', f'model_rigs = ["self", "{_other_mesh(tmp_path)}"]')
    with pytest.raises(ConfigError, match="do not share one mesh"):
        config(tmp_path, text)


def _other_mesh(tmp_path: Path) -> str:
    from mocaptools import io
    from mocaptools.sample import make_sample_rig

    return str(io.write_rig(make_sample_rig(seed=0, n_vertices_hint=900), tmp_path / "other.glb"))


@pytest.mark.parametrize("name, cells, variants", [
    ("study_ict.toml", 144, ["kmeans", "kmeans@others", "greedy", "greedy@others", "robust", "robust@others"]),
    ("study_rig.toml", 54, ["kmeans", "kmeans/generic", "greedy", "greedy/generic", "robust", "robust/generic"]),
])
def test_the_ict_sample_studies_are_valid(name, cells, variants):
    from optional import missing

    root = Path(__file__).resolve().parents[1]
    if not (root.parent / "shared" / "data" / "ict-facekit" / "actor_G.glb").is_file():
        missing("shared", "ICT actors G, H, J not found in ../shared/data")
    cfg = load_config(root / "samples" / name)
    assert len(cfg.cells()) == cells and cfg.variants == variants
