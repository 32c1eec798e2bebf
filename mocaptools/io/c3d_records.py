"""C3D records: the header and parameter section, parsed with numpy, and the format's limits.

The tolerant reader of :mod:`mocaptools.io.c3d` plans a read from these
before any point data is touched (ezc3d must never meet a broken record);
the writer checks names and sizes against the same limits.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ReadError
from ..markers import METRES_PER_UNIT

BLOCK = 512
PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}
#: ezc3d 1.7 reads at most this many frames (the header's 16-bit frame count).
EZC3D_MAX_FRAMES = 65535
#: Longest string in one element of a C3D parameter (dimensions are one byte).
MAX_STRING = 255
#: Elements per JSON parameter: keeps one parameter under the 32 kB a record offset allows.
JSON_CHUNKS_PER_PARAM = 120
#: Parameter blocks a file can declare (one byte): the whole parameter section.
MAX_PARAMETER_BYTES = 255 * BLOCK
UNIT_SCALE = METRES_PER_UNIT  # metres per C3D POINT:UNITS (the table in mocaptools.markers)
JSON_DESC = "json"
GROUP = "MOCAPTOOLS"
NAME_RE = re.compile(r"^[A-Z0-9_]{1,64}$")
_PRINTABLE = re.compile(r"^[\x21-\x7e][\x20-\x7e]*$")
RESERVED_POINT = {"USED", "FRAMES", "LABELS", "DATA_START", "RATE", "SCALE", "UNITS", "LONG_FRAMES"}


class C3DWarning(UserWarning):
    """A C3D file was read, but parts of it were skipped or assumed."""


# -- low-level decoding ------------------------------------------------------
def int16(proc: int) -> np.dtype:
    return np.dtype(">i2" if proc == 86 else "<i2")


def _uint16(proc: int) -> np.dtype:
    return np.dtype(">u2" if proc == 86 else "<u2")


def floats(buf: bytes | np.ndarray, proc: int) -> np.ndarray:
    """Decode 32-bit floats in a processor's format (Intel, DEC/VAX F, MIPS) to float64."""
    raw = np.frombuffer(buf, dtype=np.uint8) if isinstance(buf, (bytes, bytearray, memoryview)) else buf
    if proc == 86:
        return raw.view(">f4").astype(np.float64)
    if proc != 85:
        return raw.view("<f4").astype(np.float64)
    # DEC F: two little-endian 16-bit words, the first holding sign, exponent and the
    # high mantissa; swapped, the bits are an IEEE float four times the value.
    w = raw.view("<u2").reshape(-1, 2).astype(np.uint32)
    bits = (w[:, 0] << 16) | w[:, 1]
    out = bits.view(np.float32).astype(np.float64) / 4.0
    out[(bits & 0x7F800000) == 0] = 0.0
    return out


@dataclass
class Param:
    """One decoded C3D parameter: type (−1 char, 1 byte, 2 int16, 4 float), dimensions, values."""

    type: int
    dims: tuple[int, ...]
    values: Any
    desc: str = ""

    def number(self) -> float | None:
        if self.type == -1 or len(self.values) == 0:
            return None
        return float(self.values[0])

    def strings(self) -> list[str]:
        if self.type != -1:
            return [str(v) for v in self.values]
        return list(self.values)


@dataclass
class Header:
    """The 512-byte C3D header, decoded in the file's processor format."""

    parameter_block: int
    processor: int
    n_points: int
    analog_words: int
    first_frame: int
    last_frame: int
    scale: float
    data_start: int
    analog_per_channel: int
    rate: float


@dataclass
class Section:
    """Parsed parameters: ``groups[GROUP][NAME] -> Param``, plus what could not be read."""

    groups: dict[str, dict[str, Param]] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)

    def get(self, group: str, name: str) -> Param | None:
        return self.groups.get(group, {}).get(name)


def fail(path: Path, problem: str) -> ReadError:
    return ReadError(f"{path}: {problem}")


def read_header(buf: bytes, path: Path, size: int | None = None) -> Header:
    """Decode the header; raise :class:`ReadError` when this is not a usable C3D file.

    ``buf`` holds at least the header and parameter blocks; ``size`` is the
    file's length (``len(buf)`` when the whole file was read).
    """
    size = len(buf) if size is None else size
    if size == 0:
        raise fail(path, "empty file, not a C3D file")
    if len(buf) < BLOCK:
        raise fail(path, f"truncated C3D file ({size} bytes, shorter than the 512-byte header)")
    if buf[1] != 0x50:
        raise fail(path, f"not a C3D file (byte 2 is 0x{buf[1]:02x}, expected 0x50)")
    pblock = buf[0]
    pstart = (pblock - 1) * BLOCK
    if pblock < 2 or pstart + 4 > len(buf):
        raise fail(path, f"truncated or corrupt C3D file (parameter section at block {pblock} is outside the file)")
    proc = buf[pstart + 3]
    if proc not in PROCESSORS:
        raise fail(path, f"unknown C3D processor type {proc} (expected 84 Intel, 85 DEC or 86 MIPS)")
    u = np.frombuffer(buf[:24], dtype=_uint16(proc))
    scale, rate = floats(buf[12:16], proc)[0], floats(buf[20:24], proc)[0]
    return Header(pblock, proc, int(u[1]), int(u[2]), int(u[3]), int(u[4]), float(scale), int(u[8]), int(u[9]), float(rate))


def read_parameters(buf: bytes, header: Header) -> Section:
    """Walk the parameter records; records that cannot be decoded are skipped and listed."""
    proc = header.processor
    start = (header.parameter_block - 1) * BLOCK
    end = len(buf)
    if buf[start + 2]:
        end = min(end, start + buf[start + 2] * BLOCK)
    if header.data_start > header.parameter_block:
        end = min(end, (header.data_start - 1) * BLOCK)
    i16 = int16(proc)
    group_names: dict[int, str] = {}
    records: list[tuple[int, str, bytes]] = []
    sec = Section()
    p = start + 4
    last_name = "the section start"
    while p + 4 <= end:
        nchars, gid = _sbyte(buf[p]), _sbyte(buf[p + 1])
        if nchars == 0 or gid == 0:
            break
        q = p + 2 + abs(nchars)
        if q + 2 > end:
            sec.skipped.append(f"parameters after {last_name} (record runs past the parameter section)")
            break
        name = bytes(buf[p + 2 : q]).decode("latin-1").strip().upper()
        offset = int(np.frombuffer(buf[q : q + 2], dtype=i16)[0])
        nxt = end if offset == 0 else q + offset
        if offset != 0 and (offset < 2 or nxt > end):
            sec.skipped.append(f"parameters from {name or '?'} on (bad record offset {offset})")
            break
        body = bytes(buf[q + 2 : nxt])
        if not _PRINTABLE.match(name):
            sec.skipped.append(f"record {name!r} after {last_name} (unreadable name)")
        elif gid < 0:
            if not body or 1 + body[0] > len(body):
                sec.skipped.append(f"group {name} description (runs past its record)")
            if -gid in group_names and group_names[-gid] != name:
                sec.skipped.append(f"group {name} (id {-gid} already used by {group_names[-gid]})")
            else:
                group_names[-gid] = name
        else:
            records.append((gid, name, body))
        last_name = name
        if offset == 0:
            break
        p = nxt
    for gid, name, body in records:
        if gid not in group_names:
            sec.skipped.append(f"parameter {name} (its group {gid} is not declared)")
            continue
        gname = group_names[gid]
        try:
            param = _decode_param(body, proc)
        except _DescriptionError as exc:
            sec.skipped.append(f"{gname}:{name} {exc}")
            param = exc.param
        except ValueError as exc:
            sec.skipped.append(f"{gname}:{name} ({exc})")
            continue
        sec.groups.setdefault(gname, {})[name] = param
    for gname in group_names.values():
        sec.groups.setdefault(gname, {})
    return sec


def _sbyte(b: int) -> int:
    return b - 256 if b > 127 else b


def _decode_param(body: bytes, proc: int) -> Param:
    if len(body) < 2:
        raise ValueError("record too short")
    ptype = _sbyte(body[0])
    if ptype not in (-1, 1, 2, 4):
        raise ValueError(f"parameter type {ptype} unrecognised")
    ndims = body[1]
    if len(body) < 2 + ndims:
        raise ValueError("record too short for its dimensions")
    dims = tuple(int(d) for d in body[2 : 2 + ndims])
    count = int(np.prod(dims)) if dims else 1
    size = abs(ptype) * count
    data = body[2 + ndims : 2 + ndims + size]
    if len(data) < size:
        raise ValueError(f"{size} bytes of values declared, {len(data)} present")
    rest = body[2 + ndims + size :]
    if rest and 1 + rest[0] > len(rest):
        raise _DescriptionError(Param(ptype, dims, _values(ptype, dims, data, proc)))
    desc = rest[1 : 1 + rest[0]].decode("latin-1").strip() if rest else ""
    return Param(ptype, dims, _values(ptype, dims, data, proc), desc)


class _DescriptionError(ValueError):
    """A parameter whose values decode but whose description runs past its record."""

    def __init__(self, param: Param) -> None:
        super().__init__("description runs past its record")
        self.param = param


def decode_text(raw: bytes) -> str:
    """A C3D character value as text: UTF-8 when it is valid UTF-8 (what ezc3d and most tools write), else Latin-1.

    The one decoding of labels and other strings, whichever reader read the
    points, so a label mapping matches the same names under both.
    """
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def _values(ptype: int, dims: tuple[int, ...], data: bytes, proc: int) -> Any:
    count = int(np.prod(dims)) if dims else 1
    if ptype == -1:
        width = dims[0] if dims else 1
        n = count // width if width else 0
        return [decode_text(data[k * width : (k + 1) * width]).rstrip(" \x00") for k in range(n)]
    if ptype == 1:
        return np.frombuffer(data, dtype=np.uint8).astype(np.int64)
    if ptype == 2:
        return np.frombuffer(data, dtype=int16(proc)).astype(np.int64)
    return floats(data, proc)
