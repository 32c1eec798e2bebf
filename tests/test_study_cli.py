"""``mocaptools study``: run, resume, recompute, check."""

from __future__ import annotations

from click.testing import CliRunner

from mocaptools.cli.main import cli

CONFIG = """\
[study]
name = "cli"
actors = ["sample:0"]
takes = ["performance:2"]
seeds = 2
take_seconds = 3.0
sample_vertices = 1000
[rom]
seconds = 20.0
[layouts]
methods = ["greedy", "robust"]
n_markers = [8]
[solvers]
names = ["ridge"]
[[noise]]
name = "misplacement"
levels.sigma_mm = [0.0, 2.0]
"""


def test_run_resume_fresh_and_check(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(CONFIG, encoding="utf-8")
    out = tmp_path / "out"
    runner = CliRunner()
    res = runner.invoke(cli, ["study", str(cfg), "-o", str(out), "--jobs", "1"])
    assert res.exit_code == 0, res.output
    assert "8 cells: 8 computed, 0 reused" in res.output
    assert {"report.md", "results.csv", "rms_vs_markers.png", "rms_vs_misplacement_sigma_mm.png", "study.json"} <= {
        p.name for p in out.iterdir()}
    res = runner.invoke(cli, ["study", str(cfg), "-o", str(out), "--jobs", "1"])
    assert res.exit_code == 0 and "8 cells: 0 computed, 8 reused" in res.output
    res = runner.invoke(cli, ["study", str(cfg), "-o", str(out), "--jobs", "1", "--fresh"])
    assert res.exit_code == 0 and "8 cells: 8 computed, 0 reused" in res.output
    res = runner.invoke(cli, ["study", str(cfg), "-o", str(tmp_path / "never"), "--check"])
    assert res.exit_code == 0 and "config OK" in res.output and "8 cells" in res.output
    assert not (tmp_path / "never").exists()


def test_missing_config_is_one_line(tmp_path):
    res = CliRunner().invoke(cli, ["study", str(tmp_path / "none.toml"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 1 and res.output.strip() == f"Error: {tmp_path / 'none.toml'}: no such file"
