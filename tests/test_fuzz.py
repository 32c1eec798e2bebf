"""A short seeded subset of the fuzz harness (tests/fuzz): every format, through the CLI, in child processes.

The full run (300 mutants per format and the issue's hostile files) is
``python tests/fuzz/run.py``; this subset must stay well under a minute.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

FUZZ = Path(__file__).parent / "fuzz"


def test_short_fuzz_run_has_no_traceback_hang_crash_or_leftover(tmp_path):
    res = subprocess.run([sys.executable, str(FUZZ / "run.py"), "--n", "5", "--seed", "15", "--no-hostile",
                          "--timeout", "20", "--work", str(tmp_path / "fuzz")], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    lines = res.stdout.splitlines()
    rows = {line.split()[0]: line.split() for line in lines[1:9]}
    assert sorted(rows) == sorted(["glb", "c3d", "csv", "layout", "curves", "mapping", "model", "toml"])
    for fmt, row in rows.items():
        cases, refused, accepted, *failures = (int(v) for v in row[1:9])
        assert cases == 5 and refused + accepted == 5 and not any(failures), (fmt, row)
    assert "40 cases in" in res.stdout and "0 failed" in res.stdout


def test_outcomes_are_classified(tmp_path):
    sys.path.insert(0, str(FUZZ))
    from harness import run_cli

    (tmp_path / "bad.json").write_text("[" * 200 + "]" * 200)
    refused = run_cli(["curves", "convert", str(tmp_path / "bad.json"), str(tmp_path / "o.csv")], tmp_path)
    assert refused.kind == "refused" and "nested 200 levels deep" in refused.output
    hang = run_cli(["curves", "convert", str(tmp_path / "bad.json"), str(tmp_path / "o.csv")], tmp_path, timeout=0.0)
    assert hang.kind == "hang"
    (tmp_path / "o.csv.part").write_text("")
    left = run_cli(["curves", "convert", str(tmp_path / "bad.json"), str(tmp_path / "o.csv")], tmp_path)
    assert left.kind == "outputs left"
