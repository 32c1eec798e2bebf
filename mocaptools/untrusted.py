"""Reading files that may be hostile: bounded JSON/TOML, confined external URIs, size checks.

Every reader of the suite parses JSON and TOML through :func:`loads_json`
and :func:`loads_toml` (nesting depth bounded before parsing, numbers that
overflow a float or an int64 refused) and resolves a glTF's external buffer
through :func:`read_uri` (data URIs, and regular files inside the glTF's
folder only, never more bytes than ``byteLength``). Each refusal is one
:class:`~mocaptools.errors.ReadError` line naming the file and the problem.
"""

from __future__ import annotations

import base64
import binascii
import math
import os
import re
import stat
from pathlib import Path
from typing import Any
from urllib.parse import unquote, unquote_to_bytes, urlsplit

import numpy as np

from .errors import ReadError

#: Deepest nesting of arrays/objects any mocaptools file needs is < 10; real exports' extras stay far below this.
MAX_DEPTH = 100
#: Integers beyond int64 are no count, index or seed of a real file.
MAX_INT = 2**63

_ESCAPE = re.compile(rb"\\.", re.DOTALL)
_STRING = re.compile(rb'"[^"]*"')
_OPEN = np.frombuffer(b"[{", dtype=np.uint8)
_CLOSE = np.frombuffer(b"]}", dtype=np.uint8)


def json_depth(data: bytes) -> int:
    """Deepest nesting of ``[``/``{`` in JSON bytes, strings ignored (vectorised: linear, no recursion)."""
    stripped = _STRING.sub(b"", _ESCAPE.sub(b"", data))
    b = np.frombuffer(stripped, dtype=np.uint8)
    if not b.size:
        return 0
    step = np.isin(b, _OPEN).astype(np.int32) - np.isin(b, _CLOSE).astype(np.int32)
    return int(np.cumsum(step).max(initial=0))


def _parse_int(text: str) -> int:
    value = int(text)
    if abs(value) >= MAX_INT:
        raise OverflowError(f"integer {text[:20]}{'...' if len(text) > 20 else ''} is out of range")
    return value


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise OverflowError(f"number {text[:20]} is out of the range of a float")
    return value


def _refuse_constant(name: str) -> float:
    raise OverflowError(f"{name} is not a JSON number")


def parse_json(data: bytes | str) -> Any:
    """``json.loads`` for untrusted text: depth bounded before parsing, overflowing numbers refused.

    ``NaN`` and ``Infinity`` (not JSON, though Python writes them) are refused too:
    no reader of the suite has a use for them and each would fail later, less clearly.

    Raises ``UnicodeDecodeError`` and ``json.JSONDecodeError`` as ``json`` does,
    and ``ValueError`` naming the problem for nesting and numbers; callers word the error line.
    """
    import json

    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    depth = json_depth(raw)
    if depth > MAX_DEPTH:
        raise ValueError(f"nested {depth} levels deep; at most {MAX_DEPTH} are read")
    text = raw.decode("utf-8-sig")
    try:
        return json.loads(text, parse_int=_parse_int, parse_float=_parse_float, parse_constant=_refuse_constant)
    except (OverflowError, RecursionError) as exc:
        raise ValueError(str(exc) or type(exc).__name__) from None


def loads_json(data: bytes | str, source: str | Path, what: str) -> Any:
    """Parse JSON from an untrusted file; :class:`ReadError` "SOURCE: not WHAT (reason)" otherwise."""
    import json

    try:
        return parse_json(data)
    except UnicodeDecodeError:
        raise ReadError(f"{source}: not {what} (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        raise ReadError(f"{source}: not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:
        raise ReadError(f"{source}: not {what} ({exc})") from None


def read_file(path: str | Path, what: str) -> bytes:
    """The bytes of a regular file (a FIFO, device or folder is refused without blocking on it)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise ReadError(f"{path}: no such file") from None
    except OSError as exc:
        raise ReadError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ReadError(f"{path}: not a regular file, cannot hold {what}")
        try:
            return fh.read()
        except OSError as exc:
            raise ReadError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None


def load_json(path: str | Path, what: str) -> Any:
    """:func:`read_file` then :func:`loads_json`."""
    return loads_json(read_file(path, what), path, what)


def check_toml_values(doc: Any, source: str | Path) -> None:
    """Refuse floats that overflowed (``1e309``, ``inf``, ``nan``) and ints beyond int64 in a parsed TOML document.

    Iterative: a deep document cannot exhaust the stack here.
    """
    stack: list[tuple[str, Any, int]] = [("", doc, 0)]
    while stack:
        where, value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ReadError(f"{source}: nested more than {MAX_DEPTH} levels deep")
        if isinstance(value, dict):
            stack.extend((f"{where}.{k}" if where else str(k), v, depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((f"{where}[{i}]", v, depth + 1) for i, v in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            raise ReadError(f"{source}: {where} = {value} is not a finite number")
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) >= MAX_INT:
            raise ReadError(f"{source}: {where} is an integer out of range")


def loads_toml(text: str, source: str | Path) -> dict[str, Any]:
    """Parse TOML from an untrusted file: :class:`ReadError` for deep nesting and out-of-range numbers.

    ``tomllib.TOMLDecodeError`` propagates (callers report its line).
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise ReadError(f"{source}: nested too deeply to read") from None
    check_toml_values(doc, source)
    return doc


def read_uri(base: str | Path, uri: str, byte_length: int, what: str) -> bytes:
    """The bytes an external glTF ``uri`` names, confined to the folder of the file ``base``.

    A data URI is decoded; anything else must be a relative path to a regular
    file inside ``base``'s folder (after symlinks), at least ``byte_length``
    bytes long; only ``byte_length`` bytes are read (all of it when 0).
    Absolute paths, ``..`` escapes, other schemes, FIFOs and devices are refused.
    """
    base = Path(base)
    if uri.startswith("data:"):
        header, _, payload = uri.partition(",")
        try:
            data = base64.b64decode(payload, validate=True) if header.endswith(";base64") else unquote_to_bytes(payload)
        except (binascii.Error, ValueError) as exc:
            raise ReadError(f"{base}: {what} has a bad data URI ({exc})") from None
        return data
    parts = urlsplit(uri)
    rel = unquote(uri)
    if parts.scheme or parts.netloc or os.path.isabs(rel) or "\0" in rel:
        raise ReadError(f"{base}: {what} uri {uri[:80]!r} is not a file next to the glTF (only relative paths "
                        "inside its folder and data URIs are read)")
    folder = os.path.realpath(base.parent)
    target = os.path.realpath(os.path.join(folder, rel))
    if os.path.commonpath([folder, target]) != folder:
        raise ReadError(f"{base}: {what} uri {uri[:80]!r} points outside the glTF's folder; refused")
    try:
        fd = os.open(target, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        raise ReadError(f"{base}: {what} file {uri[:80]!r} not found next to the glTF") from None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ReadError(f"{base}: {what} uri {uri[:80]!r} is not a regular file; refused")
        if st.st_size < byte_length:
            raise ReadError(f"{base}: {what} is too short: {st.st_size} bytes, byteLength says {byte_length}")
        try:
            return fh.read(byte_length) if byte_length else fh.read()
        except OSError as exc:
            raise ReadError(f"{base}: cannot read {what} file {uri[:80]!r} ({exc.strerror or exc})") from None


__all__ = ["MAX_DEPTH", "check_toml_values", "json_depth", "load_json", "loads_json", "loads_toml", "parse_json", "read_file",
           "read_uri"]
