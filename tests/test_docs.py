"""The docs that are generated from code are current, and the README's commands exist."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_cli_reference_is_current():
    res = subprocess.run([sys.executable, str(ROOT / "docs" / "make_cli_reference.py"), "--check"], cwd=ROOT)
    assert res.returncode == 0, "docs/cli.md is stale: run python docs/make_cli_reference.py"


def test_readme_quick_start_has_install_demo_and_test_commands():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```sh\n(.*?)```", text, flags=re.S)
    assert any("pip install -e ." in b and "mocaptools demo" in b for b in blocks)
    assert any('pip install -e ".[test]"' in b and "pytest" in b for b in blocks)
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "python -m pytest" in ci and "python -m pytest" in text
