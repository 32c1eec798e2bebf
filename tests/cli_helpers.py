"""Running the CLI in-process for the tests (not a test module)."""

from __future__ import annotations

from click.testing import CliRunner, Result

from mocaptools.cli.main import cli


def run(*args) -> Result:
    """``mocaptools ARGS...`` (paths become strings); exceptions that are not user errors propagate."""
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
