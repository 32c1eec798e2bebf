"""Options shared by every command, spelled once."""

from __future__ import annotations

import click

seed = click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same bytes).")
output = click.option("-o", "--output", "output", type=click.Path(), required=True, help="Output file.")
output_dir = click.option("-o", "--output", "output", type=click.Path(file_okay=False), required=True, help="Output folder.")
mesh = click.option("--mesh", default=None, help="Name of the face mesh in a multi-mesh glTF (default: the one with the most morph targets).")
mapping = click.option("--mapping", type=click.Path(dir_okay=False), default=None, help="JSON shape-name mapping file for other rigs.")
