"""The example third-party plugin (plugins/mocaptools-fps): found, listed, usable from the CLI and a study.

CI installs it first: ``pip install -e plugins/mocaptools-fps``.
"""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from mocaptools import registry
from optional import missing

if "fps" not in registry.names("mocaptools.layouts"):
    missing("fps-plugin", "example plugin not installed: pip install -e plugins/mocaptools-fps")


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    from mocaptools import io
    from mocaptools.sample import make_sample_rig

    path = tmp_path_factory.mktemp("rig") / "rig.glb"
    io.write_rig(make_sample_rig(n_vertices_hint=1200), path)
    return path


def test_registry_loads_the_plugin_class():
    cls = registry.get("mocaptools.layouts", "fps")
    assert cls.__module__.startswith("mocaptools_fps") and cls.__name__ == "FPSLayout"
    assert ("fps", "mocaptools-fps", "mocaptools_fps:FPSLayout") in registry.describe("mocaptools.layouts")


def test_listed_by_layout_list_and_plugins():
    from mocaptools.cli.main import cli

    out = CliRunner().invoke(cli, ["layout", "list"])
    assert out.exit_code == 0
    assert any(line.split()[:1] == ["fps"] and "Farthest-point" in line for line in out.output.splitlines())
    out = CliRunner().invoke(cli, ["plugins"])
    assert out.exit_code == 0 and "mocaptools-fps" in out.output


def test_usable_from_the_cli(rig_file, tmp_path):
    from mocaptools.cli.layout_fit import layout
    from mocaptools.cli.main import MocapGroup
    from mocaptools.layout import Layout

    from mocaptools.cli.main import cli

    root = MocapGroup(commands={"layout": layout})
    runner = CliRunner()
    res = runner.invoke(root, ["layout", "fps", str(rig_file), "-k", "12", "-o", str(tmp_path / "a.json")])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and len(Layout.load(tmp_path / "a.json")) == 12
    if cli.get_command(None, "layout") is layout:  # the mocaptools.commands entry point mounts the generic group
        res = runner.invoke(cli, ["layout", "fps", str(rig_file), "-k", "7", "-o", str(tmp_path / "m.json")])
        assert res.exit_code == 0 and len(Layout.load(tmp_path / "m.json")) == 7
    res = runner.invoke(root, ["layout", "fit", "fps", str(rig_file), "-k", "9", "-p", "metric=euclidean",
                               "-p", "motion_power=0", "-o", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    b = Layout.load(tmp_path / "b.json")
    assert len(b) == 9 and b.provenance["params"]["metric"] == "euclidean"
    res = runner.invoke(root, ["layout", "fit", "fps", str(rig_file), "-p", "metrik=euclidean", "-o", str(tmp_path / "c.json")])
    assert res.exit_code == 1 and "has no parameter 'metrik'" in res.output
    assert not (tmp_path / "c.json").exists()


def test_usable_in_a_study(tmp_path):
    from mocaptools.study import load_config, run_study

    cfg = tmp_path / "study.toml"
    cfg.write_text("""
[study]
actors = ["sample:0"]
takes = ["performance:3"]
take_seconds = 4.0
sample_vertices = 1200
[rom]
seconds = 20.0
[layouts]
methods = ["fps", "kmeans"]
n_markers = [10]
[layouts.fps]
metric = "euclidean"
[solvers]
names = ["ridge"]
[[noise]]
name = "jitter"
sigma_mm = 0.2
""", encoding="utf-8")
    run = run_study(load_config(cfg), tmp_path / "out", jobs=1)
    assert run.computed == 2 and not run.failed
    assert {r["method"] for r in run.results} == {"fps", "kmeans"}
    assert "| fps | 10 |" in (tmp_path / "out" / "report.md").read_text()
