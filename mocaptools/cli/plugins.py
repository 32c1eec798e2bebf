"""``mocaptools plugins``: what is installed in every extension group."""

from __future__ import annotations

import click

from .. import registry

_GROUPS = ("mocaptools.commands",) + registry.GROUPS


@click.command()
@click.option("--check", is_flag=True, help="Load every entry and report the ones that fail.")
def plugins(check: bool) -> None:
    """List installed commands, layout methods, solvers, noise models and formats."""
    failed = 0
    for group in _GROUPS:
        rows = registry.describe(group)
        click.echo(f"{group} ({len(rows)})")
        for name, dist, value in rows:
            status = ""
            if check:
                try:
                    registry.get(group, name)
                except Exception as exc:  # report, never crash the listing
                    status, failed = f"  BROKEN: {exc}", failed + 1
            click.echo(f"  {name:<14} {dist:<22} {value}{status}")
    if failed:
        raise SystemExit(1)
