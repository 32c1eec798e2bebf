"""Plugin registry over entry points; the built-ins register the same way.

Groups: ``mocaptools.layouts`` (layout methods), ``mocaptools.solvers``
(marker → weight estimators), ``mocaptools.noise`` (capture noise models),
``mocaptools.formats`` (file formats, :class:`mocaptools.io.Format`).
Entries load lazily; one that fails to import is reported by
:func:`broken` and never breaks the others.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from .errors import ConfigError

GROUPS = ("mocaptools.layouts", "mocaptools.solvers", "mocaptools.noise", "mocaptools.formats")

_broken: dict[tuple[str, str], str] = {}


@lru_cache(maxsize=None)
def _points(group: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=group)}


def names(group: str) -> list[str]:
    """Registered names in a group (loadable or not), sorted."""
    return sorted(_points(group))


@lru_cache(maxsize=None)
def get(group: str, name: str) -> Any:
    """The object registered as ``name`` in ``group``."""
    eps = _points(group)
    if name not in eps:
        kind = group.split(".")[-1]
        raise ConfigError(f"unknown {kind[:-1] if kind.endswith('s') else kind} {name!r} (installed: {', '.join(sorted(eps)) or 'none'})")
    try:
        return eps[name].load()
    except Exception as exc:  # a broken plugin must not break the CLI
        _broken[(group, name)] = f"{type(exc).__name__}: {exc}"
        raise ConfigError(f"plugin {name!r} in {group} failed to load: {exc}") from None


def load_all(group: str) -> dict[str, Any]:
    """Every loadable entry of a group; failures are recorded in :func:`broken`."""
    out = {}
    for n in names(group):
        try:
            out[n] = get(group, n)
        except ConfigError:
            pass
    return out


def describe(group: str) -> list[tuple[str, str, str]]:
    """(name, distribution, value) of every entry, for ``mocaptools plugins``."""
    rows = []
    for n, ep in sorted(_points(group).items()):
        dist = ep.dist.name if getattr(ep, "dist", None) is not None else "?"
        rows.append((n, dist, ep.value))
    return rows


def broken() -> dict[tuple[str, str], str]:
    """Entries that failed to load so far, with the reason."""
    return dict(_broken)
