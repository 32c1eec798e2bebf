"""Options shared by every command, spelled once."""

from __future__ import annotations

import sys
from typing import Any

import click

seed = click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same bytes).")
output = click.option("-o", "--output", "output", type=click.Path(), required=True, help="Output file.")
output_dir = click.option("-o", "--output", "output", type=click.Path(file_okay=False), required=True, help="Output folder.")
mesh = click.option("--mesh", default=None, help="Name of the face mesh in a multi-mesh glTF (default: the one whose targets move the most surface).")


def registry_choice(group: str) -> click.Choice:
    """The names registered in an entry-point group (plugins included), as a click choice."""
    from .. import registry

    return click.Choice(registry.names(group))


mapping = click.option("--mapping", type=click.Path(dir_okay=False), default=None, help="JSON shape-name mapping file for other rigs.")
#: ``--labels`` is a label map (capture label → layout label); ``--mapping`` always a shape map.
labels = click.option("--labels", "labels_path", type=click.Path(dir_okay=False), default=None,
                      help="JSON label mapping {capture label: layout label}.")


# -- one language: deprecated spellings keep working for one release ---------------------------

def deprecated(old: str, new: str) -> None:
    """The one-line notice (stderr) of an old spelling that still works this release."""
    click.echo(f"Warning: `{old}` is deprecated, write `{new}` (the old spelling goes in the next release).", err=True)


def parse_params(values: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """``-p KEY=VALUE`` pairs → dict; VALUE is read as JSON when it parses (numbers, lists, true, null), else a string.

    KEY is an identifier (dashes read as underscores); a later pair overrides an earlier one.
    """
    import json

    out: dict[str, Any] = {}
    for text in values:
        key, sep, value = text.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise click.BadParameter(f"{text!r} is not KEY=VALUE", param_hint="'-p/--param'")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


params = click.option("-p", "--param", "params", multiple=True, metavar="KEY=VALUE",
                      callback=lambda ctx, param, value: parse_params(value),
                      help="Estimator parameter (repeat); VALUE is JSON when it parses: -p alpha=0.5 "
                           "-p 'exclude=[\"hairline\"]'.")


def is_rig_path(value: str) -> bool:
    """A rig file (an extension some format reads rigs from) or an OBJ folder."""
    from pathlib import Path

    from .. import io

    path = Path(value)
    if path.is_dir():
        return True
    exts = {e for f in io.formats().values() if "rig" in f.readers for e in f.extensions}
    return path.suffix.lower() in exts


def rig_first(command: str, first: str, second: str, other: str) -> tuple[str, str]:
    """(RIG, OTHER) from two positionals given RIG first; the old order (OTHER RIG) still works, with a notice."""
    if not is_rig_path(first) and is_rig_path(second):
        deprecated(f"{command} {other} RIG", f"{command} RIG {other}")
        return second, first
    return first, second


class Progress:
    """Progress of long work on stderr, fed ``(stage, done, total)`` callbacks.

    A click progress bar follows the ``bar`` stage (every stage when None),
    on a terminal only (a log or a pipe keeps just the results and errors);
    any other stage gets one line when it starts and one when it is done.
    Use as a context manager so the bar is closed on errors and Ctrl-C.
    """

    def __init__(self, label: str, *, bar: str | None = None, counts: bool = False) -> None:
        self.label = label
        self.stage = bar
        self.counts = counts
        self._bar: Any = None
        self._done = 0
        self._seen: dict[str, int] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.stage is not None and stage != self.stage:
            if done == 0 and total and stage not in self._seen:
                click.echo(f"{stage}: computing {total}...", err=True)
            elif done == total and total and self._seen.get(stage) != total:
                click.echo(f"{stage}: {total} ready", err=True)
            self._seen[stage] = done
            return
        if not sys.stderr.isatty():
            return
        if self._bar is None:
            self._bar = click.progressbar(length=max(total, 1), label=self.label, file=sys.stderr,
                                          show_pos=self.counts, show_eta=self.counts)
            self._bar.__enter__()
        self._bar.update(done - self._done)
        self._done = done

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
