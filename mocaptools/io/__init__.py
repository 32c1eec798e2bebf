"""Readers and writers, dispatched on the file extension (meshio style).

Each format module exposes a :class:`Format` and registers it as an entry
point in ``mocaptools.formats``; third-party formats do the same. Writers go
through :func:`~mocaptools.files.atomic_path` so a failed write never leaves a
partial file and never replaces an input (the file helpers live in
:mod:`mocaptools.files`, below every data module; they are re-exported here).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import registry
from ..errors import ReadError, WriteError
from ..files import atomic_path, check_not_input, discard_pending, json_default, read_json, staged

__all__ = ["Format", "atomic_path", "check_not_input", "discard_pending", "find", "formats", "json_default",
           "read_curves", "read_json", "read_rig", "staged", "write_curves", "write_rig"]


@dataclass(frozen=True)
class Format:
    """A file format: which kinds of data it reads/writes and for which extensions.

    ``readers``/``writers`` map a kind (``"rig"``, ``"curves"``, ``"markers"``)
    to ``read(path, **options)`` / ``write(obj, path, **options)``.
    """

    name: str
    extensions: tuple[str, ...]
    readers: dict[str, Callable[..., Any]] = field(default_factory=dict)
    writers: dict[str, Callable[..., Any]] = field(default_factory=dict)


def formats() -> dict[str, Format]:
    """All registered formats by name."""
    return registry.load_all("mocaptools.formats")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for fmt_suffix in (".tar.gz",):
        if name.endswith(fmt_suffix):
            return fmt_suffix
    return path.suffix.lower()


def find(kind: str, path: str | Path, *, write: bool = False, fmt: str | None = None) -> Callable[..., Any]:
    """The reader (or writer) of ``kind`` data for ``path``'s extension."""
    path = Path(path)
    table = formats()
    err = WriteError if write else ReadError
    if fmt is not None:
        if fmt not in table:
            raise err(f"{path}: unknown format {fmt!r} (known: {', '.join(sorted(table))})")
        candidates = [table[fmt]]
    else:
        ext = _suffix(path)
        candidates = [f for f in table.values() if ext in f.extensions]
    for f in candidates:
        funcs = f.writers if write else f.readers
        if kind in funcs:
            return funcs[kind]
    known = sorted({e for f in table.values() for e in f.extensions if kind in (f.writers if write else f.readers)})
    verb = "write" if write else "read"
    raise err(f"{path}: cannot {verb} {kind} from a {_suffix(path) or 'extension-less'} file (supported: {', '.join(known)})")


def read_rig(path: str | Path, **options: Any):
    """Read a :class:`~mocaptools.rig.Rig` (glTF, an OBJ folder...)."""
    path = Path(path)
    if path.is_dir():
        from .obj import read_obj_folder

        return read_obj_folder(path, **options)
    _exists(path)
    return find("rig", path)(path, **options)


def write_rig(rig, path: str | Path, **options: Any) -> Path:
    path = Path(path)
    return find("rig", path, write=True)(rig, path, **options)


def read_curves(path: str | Path, **options: Any):
    """Read :class:`~mocaptools.curves.Curves` (Live Link Face CSV, glTF animation, JSON...)."""
    path = Path(path)
    _exists(path)
    return find("curves", path)(path, **options)


def write_curves(curves, path: str | Path, **options: Any) -> Path:
    path = Path(path)
    return find("curves", path, write=True)(curves, path, **options)


def _exists(path: Path) -> None:
    if not path.exists():
        raise ReadError(f"{path}: no such file")
    if path.is_dir():
        raise ReadError(f"{path}: is a folder, expected a file")
