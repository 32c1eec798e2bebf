"""File helpers every floor uses: JSON in and out, and writes that are atomic.

The lowest floor of the package (it imports only :mod:`mocaptools.errors` and
:mod:`mocaptools.untrusted`), so that data modules (``names``, ``layout``)
can read a JSON file and every writer can replace its target atomically
without importing :mod:`mocaptools.io` and the formats above it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import ReadError, WriteError
from .untrusted import parse_json, read_file


def read_json(path: str | Path, what: str) -> Any:
    """Parse a JSON file, or raise one :class:`ReadError` line naming the file and ``what`` it should be."""
    path = Path(path)
    try:
        return parse_json(read_file(path, f"a JSON {what}"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReadError(f"{path}: not a JSON {what} ({type(exc).__name__}: {exc})") from None
    except ValueError as exc:
        raise ReadError(f"{path}: not a JSON {what} ({exc})") from None


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for the values the project writes: numpy arrays and
    scalars, paths, tuples and sets (sorted, so the same data gives the same bytes)."""
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, tuple):
        return list(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def check_format(data: Any, tag: str, newest: int, source: str | Path, what: str) -> int:
    """The format version of a mocaptools file's header ``data`` (``{"format": tag, "version": N}``), or one ReadError line.

    Refuses another format, a version that is no whole number, and one newer
    than ``newest`` (written by a later mocaptools).
    """
    found = data.get("format") if isinstance(data, dict) else None
    if found != tag:
        raise ReadError(f"{source}: not a mocaptools {what} file (format is {found!r}, expected {tag!r})")
    version = data.get("version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ReadError(f"{source}: damaged {what} file (version {version!r} is not a whole number)")
    if version > newest:
        raise ReadError(f"{source}: {what} format version {version} is newer than this mocaptools reads ({newest})")
    return version


def read_result(path: Path) -> dict[str, Any] | None:
    """A finished result written by :func:`write_json`, or None when it is missing or unreadable (then it is recomputed).

    Unlike :func:`read_json`, a bad file is no user error here: a result file
    is the program's own cache, and an unreadable one is simply not done.
    """
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically and durably: temporary file, fsync, rename."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1, sort_keys=True, default=json_default)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())


def check_not_input(target: str | Path, *inputs: str | Path | None) -> None:
    """Raise :class:`WriteError` if ``target`` is one of the ``inputs`` (never overwrite an input)."""
    target = Path(target)
    for src in inputs:
        if src is None:
            continue
        with contextlib.suppress(OSError):
            if target.exists() and os.path.samefile(src, target):
                raise WriteError(f"{target}: refusing to overwrite an input file")


#: Temporary files of writes in progress in this process (removed by :func:`discard_pending`).
_PENDING: set[Path] = set()
_CLOSING: list[bool] = []


def discard_pending(rounds: int = 3, pause: float = 0.02) -> None:
    """Remove the temporary files of writes in progress and refuse new ones: what a process does before it dies on purpose.

    Called from another thread than the writer's: a writer that reopens its
    temporary file by name just after it was removed recreates it, so the
    removal is repeated ``rounds`` times ``pause`` seconds apart.
    """
    import time

    _CLOSING.append(True)
    for k in range(rounds):
        for tmp in list(_PENDING):
            with contextlib.suppress(OSError):
                tmp.unlink()
        if k + 1 < rounds:
            time.sleep(pause)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, inputs: tuple[str | Path, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it over ``path`` on success.

    Refuses to overwrite any of ``inputs``. On any exception the temporary file
    is removed and ``path`` is left as it was.
    """
    path = Path(path)
    check_not_input(path, *inputs)
    if _CLOSING:
        raise WriteError(f"{path}: not written, the process is exiting")
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_path = Path(tmp)
    _PENDING.add(tmp_path)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise
    finally:
        _PENDING.discard(tmp_path)


def _remove_orphans(folder: Path) -> None:
    """Remove the staging folders of :func:`staged` that a killed process (kill -9: no cleanup ran) left in ``folder``."""
    for d in folder.glob(".mocaptools-*-*.part"):
        pid = d.name.split("-")[1]
        if not pid.isdigit() or d.is_symlink() or not d.is_dir():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except (PermissionError, OverflowError):
            pass  # alive under another user, or not a pid: not ours to remove


@contextlib.contextmanager
def staged(paths: list[Path], inputs: tuple[str | Path, ...] = ()) -> Iterator[dict[Path, Path]]:
    """Temporary paths (same file names, in hidden folders next to each target) renamed over the targets at the end.

    Several outputs of one command appear together or not at all: on any
    exception (Ctrl-C included) the temporaries are removed and the targets
    are left as they were. Never overwrites one of ``inputs``.
    """
    for p in paths:
        check_not_input(p, *inputs)
    dirs: dict[Path, Path] = {}
    out: dict[Path, Path] = {}
    try:
        for p in paths:
            parent = p.parent if str(p.parent) else Path(".")
            parent.mkdir(parents=True, exist_ok=True)
            if parent not in dirs:
                _remove_orphans(parent)
                dirs[parent] = Path(tempfile.mkdtemp(prefix=f".mocaptools-{os.getpid()}-", suffix=".part", dir=parent))
            out[p] = dirs[parent] / p.name
        yield out
        for p, tmp in out.items():
            if not tmp.exists():
                raise WriteError(f"{p}: the output was not written")
        for p, tmp in out.items():
            os.replace(tmp, p)
    finally:
        for d in dirs.values():
            shutil.rmtree(d, ignore_errors=True)
