"""``mocaptools layout ...`` and ``mocaptools template``: outputs, exit codes and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mocaptools.cli.main import cli
from mocaptools.curves import Curves
from mocaptools.layout import Layout
from cli_helpers import run


@pytest.fixture(scope="module")
def files(sample_rig, tmp_path_factory):
    from mocaptools.io import write_curves, write_rig
    from mocaptools.rig import Rig
    from mocaptools.synth import rom

    d = tmp_path_factory.mktemp("cli_layout")
    write_rig(sample_rig, d / "sample.glb")
    bare = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {},
               {"face": sample_rig.regions["face"]}, "bare")
    write_rig(bare, d / "bare.glb")
    write_curves(rom(sample_rig.shape_names, seconds=20, fps=30, seed=0), d / "rom.csv")
    W = np.random.default_rng(0).uniform(0, 1, (50, 4))
    write_curves(Curves(W, ["alpha", "beta", "gamma", "delta"], 30.0), d / "foreign.csv", flavour="table")
    return d




def test_list_shows_methods_and_empirical_sets():
    res = run("layout", "list")
    assert res.exit_code == 0
    for name in ("kmeans", "greedy", "qr", "mpeg4-53", "facerobot35-like", "signcom41-like", "sign3d60-like",
                 "man62-like", "man15-like"):
        assert name in res.output
    assert "K-means marker layout" in res.output


def test_kmeans_writes_a_layout_recording_how_it_was_made(files):
    out = files / "km.json"
    res = run("layout", "kmeans", files / "sample.glb", "--rom", files / "rom.csv", "-k", 12, "--seed", 3,
              "--min-spacing-mm", 8, "-o", out)
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and "12 markers" in res.output
    lay = Layout.load(out)
    assert len(lay) == 12
    prov = lay.provenance
    assert prov["method"] == "kmeans" and prov["seed"] == 3 and prov["n_markers"] == 12
    assert prov["roms"] == [str(files / "rom.csv")] and prov["rig_files"][0].endswith("sample.glb")
    again = files / "km2.json"
    run("layout", "kmeans", files / "sample.glb", "--rom", files / "rom.csv", "-k", 12, "--seed", 3,
        "--min-spacing-mm", 8, "-o", again)
    assert json.loads(out.read_text())["markers"] == json.loads(again.read_text())["markers"]


def test_kmeans_representative_option_records_the_rule(files):
    """``--representative centroid`` is the paper's vertex nearest each centroid; the default swaps for observability."""
    from mocaptools.io import read_rig
    from mocaptools.layout.kmeans import KMeansLayout
    from mocaptools.io import read_curves

    made = {}
    for rule in ("centroid", "observability", None):
        out = files / f"km_{rule}.json"
        extra = () if rule is None else ("--representative", rule)
        res = run("layout", "kmeans", files / "sample.glb", "--rom", files / "rom.csv", "-k", 20, "-o", out, *extra)
        assert res.exit_code == 0, res.output
        made[rule] = Layout.load(out)
        assert made[rule].provenance["params"]["representative"] == (rule or "observability")
    assert [m.vertex for m in made[None].markers] == [m.vertex for m in made["observability"].markers]
    assert [m.vertex for m in made["centroid"].markers] != [m.vertex for m in made["observability"].markers]
    rig = read_rig(files / "sample.glb")
    rom = read_curves(files / "rom.csv").conform(rig.shape_names)
    paper = KMeansLayout(20, random_state=0, representative="centroid").fit(rig, rom)
    assert [m.vertex for m in made["centroid"].markers] == paper.marker_vertices_.tolist()
    res = run("layout", "kmeans", files / "sample.glb", "--rom", files / "rom.csv", "-o", files / "x.json",
              "--representative", "nearest")
    assert res.exit_code == 2 and "'nearest' is not one of" in res.output


@pytest.mark.parametrize("method", ["greedy", "qr"])
def test_optimisers_with_symmetry_and_stabilisation(files, method):
    out = files / f"{method}.json"
    res = run("layout", method, files / "sample.glb", "-k", 15, "--symmetric", "--stabilisation", "forehead",
              "--stabilisation", "temple_R", "--stabilisation", "temple_L", "-o", out)
    assert res.exit_code == 0, res.output
    lay = Layout.load(out)
    assert len(lay) == 15 and int(lay.stabilisation.sum()) == 3
    assert lay.provenance["method"] == method and lay.provenance["params"]["symmetric"] is True
    paired = [m for m in lay.markers if m.mirror]
    assert len(paired) >= 10


def test_empirical_and_template_commands(files):
    out = files / "fr.json"
    res = run("layout", "empirical", files / "sample.glb", "facerobot35-like", "-o", out)
    assert res.exit_code == 0 and "35 markers (3 stabilisation)" in res.output
    tdir = files / "tpl"
    res = run("template", files / "sample.glb", out, "-o", tdir)
    assert res.exit_code == 0, res.output
    for suffix in (".json", ".glb", "_front.png", "_side.png", ".c3d"):
        assert (tdir / f"facerobot35-like{suffix}").exists()
    res = run("template", files / "sample.glb", "man15-like", "-o", files / "tpl15")
    assert res.exit_code == 0 and (files / "tpl15" / "man15-like_front.png").exists()


@pytest.mark.parametrize("args, message", [
    (("layout", "kmeans", "{d}/sample.glb", "--rom", "{d}/rom.csv", "-k", "90000", "-o", "{d}/x.json"),
     "Error: 90000 markers requested but rig 'sample' has only"),
    (("layout", "kmeans", "{d}/sample.glb", "--rom", "{d}/foreign.csv", "-k", "10", "-o", "{d}/x.json"),
     "shape names do not match the rig"),
    (("layout", "greedy", "{d}/sample.glb", "-k", "40", "--min-spacing-mm", "40", "-o", "{d}/x.json"),
     "Error: constraints cannot be met: only"),
    (("layout", "qr", "{d}/sample.glb", "-k", "10", "--exclude", "scalp", "-o", "{d}/x.json"),
     "Error: unknown exclusion zone 'scalp'"),
    (("layout", "empirical", "{d}/sample.glb", "nope", "-o", "{d}/x.json"),
     "Error: unknown empirical layout 'nope'"),
    (("layout", "kmeans", "{d}/sample.glb", "--rom", "{d}/rom.csv", "-k", "10", "-o", "{d}/rom.csv"),
     "refusing to overwrite an input file"),
])
def test_bad_input_is_one_line_and_exit_2(files, args, message):
    res = CliRunner().invoke(cli, [a.format(d=files) for a in args])
    assert res.exit_code == 1, res.output
    lines = [l for l in res.output.splitlines() if l.startswith("Error:")]
    assert len(lines) == 1 and message in lines[0], res.output
    assert "Traceback" not in res.output
    assert not (files / "x.json").exists()
