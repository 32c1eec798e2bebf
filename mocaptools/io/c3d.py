"""C3D marker files: write with ezc3d, read files from any vendor.

Writing goes through ezc3d (float storage, Intel processor, millimetres) with
every value checked first: ezc3d aborts the whole process on some bad input
(a point rate of 0). A missing sample is written as zero coordinates with
residual −1, a present one with residual 0, so ezc3d and the pure-Python
``c3d`` package read the same points, labels, rate and missing flags.
Settings travel as JSON in ``MOCAPTOOLS`` parameters, split in 255-character
strings (a C3D dimension is one byte).

Reading first parses the header and parameter section with a tolerant
pure-numpy reader. It validates what ezc3d must never meet: ezc3d 1.7
segfaults on some broken records (a dimension count past its record, a
parameter turned into a group, analog data without ANALOG:SCALE/OFFSET) and
reads truncated files or a rate of 0 without complaint. Only files that pass
go to ezc3d for the points. Files ezc3d rejects (some vendors write
parameter sections it calls "not standard"), files it cannot read (MIPS
processor, more than 65,535 frames) and files with unreadable records are
read by the numpy reader, which skips what it cannot decode and says so in
a :class:`C3DWarning` and ``meta["skipped"]``.
"""

from __future__ import annotations

import json
import os
import re
import stat
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..linalg import finite_points
from ..errors import ReadError, WriteError
from ..markers import MarkerTake
from . import Format, atomic_path
from .c3d_records import (
    BLOCK,
    C3DWarning,
    EZC3D_MAX_FRAMES,
    fail,
    floats,
    GROUP,
    Header,
    int16,
    JSON_CHUNKS_PER_PARAM,
    JSON_DESC,
    MAX_PARAMETER_BYTES,
    MAX_STRING,
    NAME_RE,
    Param,
    PROCESSORS,
    read_header,
    read_parameters,
    RESERVED_POINT,
    Section,
    UNIT_SCALE,
)


# -- reading -------------------------------------------------------------------
@dataclass
class _Layout:
    """Where the point data lies and how to decode it."""

    proc: int
    n_points: int
    n_frames: int
    first_frame: int
    is_float: bool
    scale: float
    rate: float
    units: str
    data_offset: int
    frame_words: int
    raw_labels: list[str]
    skipped: list[str]
    clean: bool


def _count(p: Param | None) -> int | None:
    """A count stored as int16 (read unsigned) or float."""
    if p is None or p.type == -1 or len(p.values) == 0:
        return None
    v = float(p.values[0])
    if p.type in (1, 2) and v < 0:
        v += 65536
    return int(v)


def _frames(header: Header, sec: Section) -> tuple[int, int, int]:
    """First frame, number of frames (the largest of header, TRIAL:ACTUAL_*_FIELD, POINT:LONG_FRAMES,
    POINT:FRAMES: long takes overflow the header's 16 bits) and the header's own count."""
    first = header.first_frame
    n = header.last_frame - header.first_frame + 1 if header.last_frame >= header.first_frame else 0
    n_header = n
    start, stop = sec.get("TRIAL", "ACTUAL_START_FIELD"), sec.get("TRIAL", "ACTUAL_END_FIELD")
    if start is not None and stop is not None and start.type == 2 and stop.type == 2 and len(start.values) >= 2 and len(stop.values) >= 2:
        a = int(start.values[0]) % 65536 + 65536 * (int(start.values[1]) % 65536)
        b = int(stop.values[0]) % 65536 + 65536 * (int(stop.values[1]) % 65536)
        if b >= a and b - a + 1 > n:
            first, n = a, b - a + 1
    for name in ("LONG_FRAMES", "FRAMES"):
        c = _count(sec.get("POINT", name))
        if c is not None and c > n:
            n = c
    return first, n, n_header


def _labels(sec: Section, n_points: int) -> list[str]:
    out: list[str] = []
    k = 1
    while True:
        p = sec.get("POINT", "LABELS" if k == 1 else f"LABELS{k}")
        if p is None:
            break
        out.extend(p.strings())
        k += 1
    return out[:n_points]


def _plan(buf: bytes, path: Path, size: int) -> tuple[Section, _Layout]:
    """Parameters and point-data layout, validated (what ezc3d must not meet).

    ``plan.skipped`` lists parameter records that could not be decoded and
    values that had to be assumed; ``plan.clean`` says ezc3d may read the file.
    """
    header = read_header(buf, path, size)
    sec = read_parameters(buf, header)
    skipped = list(sec.skipped)
    needed = ("USED", "RATE", "SCALE", "LABELS", "DATA_START")
    clean = not skipped and all(sec.get("POINT", n) is not None for n in needed)
    unsafe = _ezc3d_unsafe(header, sec)
    skipped.extend(unsafe)
    clean = clean and not unsafe
    if "POINT" not in sec.groups:
        skipped.append("POINT group (absent or unreadable; header values used)")
    used = _count(sec.get("POINT", "USED"))
    n_points = header.n_points if used is None else used
    if n_points == 0:
        raise fail(path, "the file holds no 3D points (POINT:USED is 0)")
    scale_p = sec.get("POINT", "SCALE")
    scale = header.scale if scale_p is None or scale_p.number() is None else scale_p.number()
    rate_p = sec.get("POINT", "RATE")
    rate = header.rate if rate_p is None or rate_p.number() is None else rate_p.number()
    if not np.isfinite(rate) or rate <= 0:
        raise fail(path, f"point rate is {rate:g} (POINT:RATE must be a positive number)")
    if not np.isfinite(scale) or scale == 0:
        raise fail(path, f"point scale is {scale:g} (POINT:SCALE must be a non-zero number)")
    units_p = sec.get("POINT", "UNITS")
    units = units_p.strings()[0].strip().lower() if units_p is not None and units_p.type == -1 and units_p.strings() else ""
    first, n_frames, n_header = _frames(header, sec)
    if n_frames <= 0:
        raise fail(path, "the file holds no frames")
    ds = _count(sec.get("POINT", "DATA_START"))
    data_start = header.data_start if not ds else ds
    if data_start <= header.parameter_block:
        raise fail(path, f"corrupt C3D file (data starts at block {data_start}, before the parameters end)")
    is_float = scale < 0
    wb = 4 if is_float else 2
    frame_words = 4 * n_points + header.analog_words
    offset = (data_start - 1) * BLOCK
    need = offset + n_frames * frame_words * wb
    if need > size and 0 < n_header < n_frames and offset + n_header * frame_words * wb <= size:
        skipped.append(f"frame count parameters ({n_frames} frames; the data holds the header's {n_header})")
        n_frames, need = n_header, offset + n_header * frame_words * wb
        clean = False
    if need > size:
        have = max(0, (size - offset) // (frame_words * wb))
        raise fail(path, f"truncated C3D file ({have} of {n_frames} frames present, {size} of {need} bytes)")
    labels = _labels(sec, n_points)
    if sec.get("POINT", "LABELS") is None and "POINT" in sec.groups:
        skipped.append("POINT:LABELS (absent or unreadable; points named by index)")
    plan = _Layout(header.processor, n_points, n_frames, first, is_float, scale, float(rate), units, offset,
                   frame_words, labels, skipped, clean)
    return sec, plan


def _ezc3d_unsafe(header: Header, sec: Section) -> list[str]:
    """Inconsistencies that make ezc3d 1.7 crash (segfault) or misread the frames: read those without it."""
    out = []
    used = _count(sec.get("POINT", "USED"))
    if used is not None and used != header.n_points:
        out.append(f"POINT:USED {used} differs from the header's {header.n_points} points (POINT:USED used)")
    if header.analog_words:
        a_used = _count(sec.get("ANALOG", "USED"))
        per = header.analog_per_channel
        if a_used is None or a_used * per != header.analog_words:
            out.append(f"ANALOG:USED {a_used} x {per} samples does not match the header's {header.analog_words} analog words per frame (analog data ignored)")
        for name in ("SCALE", "OFFSET"):
            p = sec.get("ANALOG", name)
            if a_used and (p is None or p.type == -1 or len(p.values) < a_used):
                out.append(f"ANALOG:{name} (absent or too short; analog data ignored)")
    return out


def _read_head(path: Path) -> tuple[bytes, int]:
    """The header and parameter blocks of a file, and the file's size."""
    try:
        st = path.stat()
        size = st.st_size
        if not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):  # a FIFO or device would block or never end
            raise fail(path, "not a regular file")
        with open(path, "rb") as fh:
            head = fh.read(BLOCK)
            if len(head) < BLOCK or head[0] < 2:
                return head, size
            fh.seek((head[0] - 1) * BLOCK)
            first = fh.read(4)
            nblocks = first[2] if len(first) == 4 and first[2] else 255
            fh.seek(0)
            return fh.read((head[0] - 1 + nblocks) * BLOCK), size
    except FileNotFoundError:
        raise fail(path, "no such file") from None
    except IsADirectoryError:
        raise fail(path, "is a folder, expected a C3D file") from None
    except OSError as exc:
        raise fail(path, f"cannot read ({exc.strerror or exc})") from None


def _decode_points(words: np.ndarray, plan: _Layout) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates (n, K, 3) in file units and a missing mask (n, K) from raw data words."""
    n = words.shape[0]
    K = plan.n_points
    if plan.is_float:
        vals = floats(np.ascontiguousarray(words[:, : 4 * K * 4]).reshape(-1), plan.proc).reshape(n, K, 4)
        xyz = vals[..., :3]
        missing = vals[..., 3] < 0
    else:
        raw = np.ascontiguousarray(words[:, : 4 * K * 2]).reshape(-1).view(int16(plan.proc)).reshape(n, K, 4)
        xyz = raw[..., :3].astype(np.float64) * abs(plan.scale)
        missing = raw[..., 3] < 0
    missing |= ~finite_points(xyz)
    xyz[missing] = np.nan
    return xyz, missing


def _numpy_points(path: Path, plan: _Layout, start: int = 0, stop: int | None = None, *, chunk: int = 32768) -> np.ndarray:
    """Point coordinates of frames ``start:stop`` (file units, NaN missing), memory-mapped.

    Decoded ``chunk`` frames at a time into the output, so the temporaries
    stay small next to the result on long sessions.
    """
    stop = plan.n_frames if stop is None else stop
    wb = 4 if plan.is_float else 2
    frame_bytes = plan.frame_words * wb
    out = np.empty((stop - start, plan.n_points, 3))
    mm = np.memmap(path, dtype=np.uint8, mode="r", offset=plan.data_offset + start * frame_bytes,
                   shape=((stop - start) * frame_bytes,))
    try:
        frames = mm.reshape(stop - start, frame_bytes)
        for s in range(0, stop - start, chunk):
            out[s : s + chunk] = _decode_points(frames[s : s + chunk], plan)[0]
    finally:
        del mm
    return out


def _ezc3d_points(path: Path, plan: _Layout) -> tuple[np.ndarray, list[str], float, str]:
    """Points (file units, NaN missing), labels, rate and units as ezc3d reads them."""
    import ezc3d

    c = ezc3d.c3d(str(path))
    point = c["parameters"]["POINT"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)
    res = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)[0]
    xyz = np.ascontiguousarray(pts[:3].transpose(2, 1, 0))
    missing = (res.T < 0) | ~finite_points(xyz)
    xyz[missing] = np.nan
    labels: list[str] = []
    k = 1
    while (key := "LABELS" if k == 1 else f"LABELS{k}") in point:
        labels.extend(str(s) for s in point[key]["value"])
        k += 1
    units = point["UNITS"]["value"][0].strip().lower() if "UNITS" in point and len(point["UNITS"]["value"]) else ""
    rate = float(np.ravel(point["RATE"]["value"])[0])
    return xyz, labels[: plan.n_points], rate, units


def _units_of(units: str, path: Path) -> float:
    """Metres per unit of an override (``mm``, ``cm``, ``m``); one error line for another name."""
    from ..markers import UNIT_NAMES

    if units not in UNIT_NAMES:
        raise ReadError(f"{path}: units must be one of {', '.join(UNIT_NAMES)}, got {units!r}")
    return UNIT_SCALE[units]


def _unit_factor(units: str, path: Path, meta: dict[str, Any]) -> float:
    if units in UNIT_SCALE:
        return UNIT_SCALE[units]
    meta.setdefault("skipped", []).append(f"POINT:UNITS {units!r} (unknown; millimetres assumed)" if units else "POINT:UNITS (absent; millimetres assumed)")
    return 1e-3


_UNLABELLED = re.compile(r"^(\*\d+|unlabel+ed.*|unnamed.*|)$", re.IGNORECASE)


def clean_labels(raw: list[str], n_points: int, *, prefix_strip: bool = True) -> tuple[list[str], dict[str, Any]]:
    """Labels fit for a :class:`MarkerTake`: subject prefixes stripped, blanks named, duplicates made unique.

    ``Actor1:LBRO`` becomes ``LBRO`` unless two subjects share a marker name
    (then both keep their prefix). Empty labels become ``*<index>``, the
    Vicon spelling of an unlabelled point.
    """
    raw = [str(s).strip() for s in raw] + [""] * max(0, n_points - len(raw))
    raw = raw[:n_points]
    subjects = sorted({s.rsplit(":", 1)[0] for s in raw if ":" in s})
    out = [s.rsplit(":", 1)[1] if prefix_strip and ":" in s else s for s in raw]
    counts: dict[str, int] = {}
    for s in out:
        counts[s] = counts.get(s, 0) + 1
    out = [raw[i] if s and counts[s] > 1 and ":" in raw[i] else s for i, s in enumerate(out)]
    unlabelled = [i for i, s in enumerate(out) if _UNLABELLED.match(s.rsplit(":", 1)[-1])]
    out = [f"*{i}" if not s else s for i, s in enumerate(out)]
    seen: dict[str, int] = {}
    final = []
    for s in out:
        if s in seen:
            seen[s] += 1
            s = f"{s}_{seen[s]}"
            while s in seen:
                s += "_"
        seen.setdefault(s, 1)
        final.append(s)
    meta: dict[str, Any] = {"labels_original": raw}
    if subjects:
        meta["subjects"] = subjects
    if unlabelled:
        meta["unlabelled"] = [final[i] for i in unlabelled]
    return final, meta


def _decoded_parameters(sec: Section) -> dict[str, Any]:
    """The MOCAPTOOLS group as ``{"GROUP:NAME": value}``, JSON parameters decoded."""
    params = sec.groups.get(GROUP, {})
    out: dict[str, Any] = {}
    for name, p in params.items():
        if re.fullmatch(r".+\d", name) and p.desc.startswith(JSON_DESC + " "):
            continue
        if p.type == -1 and p.desc == JSON_DESC:
            parts = list(p.strings())
            k = 2
            while (cont := params.get(f"{name}{k}")) is not None and cont.desc == f"{JSON_DESC} {k}":
                parts.extend(cont.strings())
                k += 1
            try:
                out[f"{GROUP}:{name}"] = json.loads("".join(parts))
            except json.JSONDecodeError:
                out[f"{GROUP}:{name}"] = "".join(parts)
        elif p.type == -1:
            s = p.strings()
            out[f"{GROUP}:{name}"] = s[0] if len(s) == 1 else s
        else:
            v = np.asarray(p.values)
            out[f"{GROUP}:{name}"] = v.item() if v.size == 1 else v.tolist()
    return out


def _take(path: Path, xyz: np.ndarray, labels: list[str], rate: float, units: str, plan: _Layout, sec: Section,
          reader: str, skipped: list[str], prefix_strip: bool, override: str | None = None) -> MarkerTake:
    meta: dict[str, Any] = {
        "source": str(path), "reader": reader, "processor": PROCESSORS[plan.proc],
        "storage": "float" if plan.is_float else "int16", "units": units or "mm", "scale": plan.scale,
        "first_frame": plan.first_frame, "groups": sorted(sec.groups),
    }
    if skipped:
        meta["skipped"] = list(skipped)
    if override is not None:  # what the numbers really are, whatever the file declares: converted here, once
        meta["units_override"] = override
        factor = _units_of(override, path)
    else:
        factor = _unit_factor(units, path, meta)
    names, label_meta = clean_labels(labels, plan.n_points, prefix_strip=prefix_strip)
    meta.update(label_meta)
    params = _decoded_parameters(sec)
    if f"{GROUP}:LAYOUT" in params:
        meta["layout"] = params.pop(f"{GROUP}:LAYOUT")
    if f"{GROUP}:SETTINGS" in params:
        meta["simulation"] = params.pop(f"{GROUP}:SETTINGS")
    if params:
        meta["parameters"] = params
    xyz *= factor
    return MarkerTake(xyz, names, rate, meta)


def read_markers(path: str | Path, *, prefix_strip: bool = True, reader: str = "auto",
                 units: str | None = None) -> MarkerTake:
    """Read the 3D points of a C3D file as a :class:`MarkerTake` in metres.

    Parameters
    ----------
    path : path to a ``.c3d`` file
    prefix_strip : bool, default=True
        Drop subject prefixes (``Actor1:LBRO`` → ``LBRO``); the file's labels
        stay in ``meta["labels_original"]``.
    reader : {"auto", "ezc3d", "numpy"}, default="auto"
        ``"auto"`` reads with ezc3d and falls back on the tolerant numpy
        reader (with a :class:`C3DWarning`) when ezc3d rejects the file or
        the parameter section has records ezc3d could crash on; MIPS files
        and takes longer than 65,535 frames, which ezc3d cannot read, go to
        the numpy reader silently. ``"numpy"`` forces the tolerant reader.
    units : {"mm", "cm", "m"}, optional
        What the numbers really are, whatever ``POINT:UNITS`` declares (the
        take is in metres either way; ``meta["units_override"]`` records it).

    Samples with a negative residual (or non-finite coordinates) are NaN.
    ``meta`` records the reader, processor, storage, units, subjects,
    unlabelled points, the MOCAPTOOLS parameters (``layout``,
    ``simulation``) and, in ``skipped``, parameters that could not be read.
    """
    path = Path(path)
    override = units  # the name is the file's declared units below
    if reader not in ("auto", "ezc3d", "numpy"):
        raise ReadError(f"{path}: unknown C3D reader {reader!r} (use auto, ezc3d or numpy)")
    buf, size = _read_head(path)
    sec, plan = _plan(buf, path, size)
    skipped = list(plan.skipped)
    long_take = plan.n_frames > EZC3D_MAX_FRAMES
    if reader == "ezc3d" and (not plan.clean or long_take):
        why = f"{plan.n_frames} frames (ezc3d reads at most {EZC3D_MAX_FRAMES})" if long_take else "unreadable parameters: " + "; ".join(skipped or ["POINT parameters missing"])
        raise fail(path, f"ezc3d cannot read this file ({why}); use reader='auto'")
    mips = plan.proc == 86  # ezc3d 1.7: "MIPS processor type not supported yet"
    use_ezc3d = reader == "ezc3d" or (reader == "auto" and plan.clean and not long_take and not mips)
    if use_ezc3d:
        try:
            xyz, labels, rate, units = _ezc3d_points(path, plan)
        except (OSError, RuntimeError, ValueError, IndexError, KeyError, TypeError) as exc:
            if reader == "ezc3d":
                raise fail(path, f"ezc3d rejected the file ({_one_line(exc)})") from None
            skipped.insert(0, f"ezc3d rejected the file ({_one_line(exc)})")
        else:
            if xyz.shape[:2] == (plan.n_frames, plan.n_points):
                # labels as the parameter parser decoded them (decode_text), not ezc3d's own decoding
                return _take(path, xyz, plan.raw_labels or labels, rate, units, plan, sec, "ezc3d", skipped, prefix_strip,
                             override)
            skipped.insert(0, f"ezc3d read {xyz.shape[0]} frames x {xyz.shape[1]} points, the file declares {plan.n_frames} x {plan.n_points}")
    if skipped:
        warnings.warn(f"{path}: read with the tolerant C3D reader: {'; '.join(skipped)}", C3DWarning, stacklevel=2)
    xyz = _numpy_points(path, plan)
    return _take(path, xyz, plan.raw_labels, plan.rate, plan.units, plan, sec, "numpy", skipped, prefix_strip, override)


def iter_markers(path: str | Path, *, chunk_frames: int = 8192, prefix_strip: bool = True,
                 units: str | None = None) -> Iterator[MarkerTake]:
    """Read a C3D file in chunks of ``chunk_frames`` frames (bounded memory for long sessions).

    Uses the tolerant numpy reader on a memory map; each chunk is a
    :class:`MarkerTake` whose ``meta["frame_offset"]`` is its first frame index.
    ``units`` (``mm``, ``cm``, ``m``) says what the numbers really are,
    whatever ``POINT:UNITS`` declares: the chunks are in metres either way.
    """
    path = Path(path)
    if chunk_frames < 1:
        raise ReadError(f"{path}: chunk_frames must be at least 1, got {chunk_frames}")
    buf, size = _read_head(path)
    sec, plan = _plan(buf, path, size)
    if plan.skipped:
        warnings.warn(f"{path}: read with the tolerant C3D reader: {'; '.join(plan.skipped)}", C3DWarning, stacklevel=2)
    for s in range(0, plan.n_frames, chunk_frames):
        e = min(plan.n_frames, s + chunk_frames)
        take = _take(path, _numpy_points(path, plan, s, e), plan.raw_labels, plan.rate, plan.units, plan, sec, "numpy",
                     plan.skipped, prefix_strip, units)
        take.meta["frame_offset"] = s
        take.meta["n_frames_total"] = plan.n_frames
        yield take


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# -- writing -------------------------------------------------------------------
def _json_chunks(obj: Any) -> list[str]:
    """JSON without spaces (C3D readers strip trailing spaces) in 255-character strings."""
    from . import json_default

    text = json.dumps(obj, separators=(",", ":"), ensure_ascii=True, default=json_default)
    text = text.replace(" ", "\\u0020")
    return [text[i : i + MAX_STRING] for i in range(0, len(text), MAX_STRING)] or [""]


def _check_name(key: str, dest: Path) -> tuple[str, str]:
    if not isinstance(key, str) or key.count(":") != 1:
        raise WriteError(f"{dest}: C3D parameter key {key!r} must be 'GROUP:NAME'")
    group, name = (s.upper() for s in key.split(":"))
    if not (NAME_RE.match(group) and NAME_RE.match(name)):
        raise WriteError(f"{dest}: C3D parameter {key!r}: group and name must be 1-64 letters, digits or _")
    if group == "POINT" and name in RESERVED_POINT or group in ("ANALOG", "TRIAL"):
        raise WriteError(f"{dest}: C3D parameter {key!r} is set by the writer itself")
    return group, name


def _add_value(c: Any, group: str, name: str, value: Any, dest: Path) -> int:
    """Add one parameter (JSON-encoded when it is not a plain string or number); returns its byte size."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, bool) or value is None:
        value = json.dumps(value)
    if isinstance(value, str) and len(value) <= MAX_STRING and value == value.strip() and value.isascii() and value:
        c.add_parameter(group, name, [value])
        return len(value) + len(name) + 16
    if isinstance(value, int) and -32768 <= value <= 32767:
        c.add_parameter(group, name, int(value))
        return 2 + len(name) + 16
    if isinstance(value, float) or isinstance(value, int):
        if not np.isfinite(value):
            raise WriteError(f"{dest}: C3D parameter {group}:{name} is {value}, not a finite number")
        c.add_parameter(group, name, [float(value)])
        return 4 + len(name) + 16
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) and len(value) <= MAX_STRING:
        arr = np.asarray(value, dtype=np.float64)
        if not np.isfinite(arr).all():
            raise WriteError(f"{dest}: C3D parameter {group}:{name} holds non-finite numbers")
        c.add_parameter(group, name, arr)
        return 4 * arr.size + len(name) + 16
    chunks = _json_chunks(value)
    size = 0
    for k in range(0, len(chunks), JSON_CHUNKS_PER_PARAM):
        part = k // JSON_CHUNKS_PER_PARAM + 1
        pname = name if part == 1 else f"{name}{part}"
        c.add_parameter(group, pname, chunks[k : k + JSON_CHUNKS_PER_PARAM], JSON_DESC if part == 1 else f"{JSON_DESC} {part}")
        size += sum(MAX_STRING for _ in chunks[k : k + JSON_CHUNKS_PER_PARAM]) + len(pname) + 24
    return size


def _check_take(take: MarkerTake, dest: Path) -> np.ndarray:
    if not isinstance(take, MarkerTake):
        raise WriteError(f"{dest}: expected a MarkerTake, got {type(take).__name__}")
    pos = np.asarray(take.positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise WriteError(f"{dest}: marker positions must be (n_frames, n_markers, 3), got {pos.shape}")
    n, k, _ = pos.shape
    if n == 0 or k == 0:
        raise WriteError(f"{dest}: nothing to write ({n} frames, {k} markers)")
    if k > 32767:
        raise WriteError(f"{dest}: {k} markers, a C3D file holds at most 32767")
    if len(take.labels) != k:
        raise WriteError(f"{dest}: {len(take.labels)} labels for {k} markers")
    rate = float(take.rate)
    if not np.isfinite(rate) or rate <= 0:
        raise WriteError(f"{dest}: point rate must be a positive number, got {rate}")
    if np.isinf(pos).any():
        raise WriteError(f"{dest}: marker positions hold infinite values")
    if np.nanmax(np.abs(pos), initial=0.0) > 1e6:
        raise WriteError(f"{dest}: marker positions beyond 1000 km: not metres?")
    labels = take.labels
    bad = [s for s in labels if not s or s != s.strip() or not s.isascii() or len(s) > MAX_STRING]
    if bad:
        raise WriteError(f"{dest}: C3D labels must be non-empty ASCII without surrounding spaces, at most {MAX_STRING} characters: {bad[:3]}")
    dup = sorted({s for s in labels if labels.count(s) > 1}) if len(set(labels)) != len(labels) else []
    if dup:
        raise WriteError(f"{dest}: duplicate marker labels {dup[:5]}")
    return pos


def write_markers(take: MarkerTake, path: str | Path, *, parameters: dict[str, Any] | None = None,
                  inputs: tuple[str | Path, ...] = ()) -> Path:
    """Write a :class:`MarkerTake` as a C3D file (ezc3d, float storage, millimetres).

    Parameters
    ----------
    take : MarkerTake
        Metres; NaN samples are written as missing (zero coordinates, residual −1).
    path : destination; written atomically, never over one of ``inputs``.
    parameters : dict, optional
        Extra parameters ``{"GROUP:NAME": value}``: strings, numbers and lists
        of numbers are stored as such, anything else (dicts, long strings) as
        JSON split in 255-character strings (``NAME``, ``NAME2``... when long).
        ``take.meta["layout"]`` and ``take.meta["simulation"]`` are written as
        ``MOCAPTOOLS:LAYOUT`` and ``MOCAPTOOLS:SETTINGS``; ``take.meta["parameters"]``
        (what :func:`read_markers` found) is written back.

    Takes longer than 65,535 frames also get ``TRIAL:ACTUAL_START_FIELD`` /
    ``ACTUAL_END_FIELD`` and ``POINT:LONG_FRAMES`` (read by this module and
    the ``c3d`` package; ezc3d 1.7 reads only the first 65,535 frames).
    """
    import ezc3d

    dest = Path(path)
    pos = _check_take(take, dest)
    n, k, _ = pos.shape
    extra: dict[str, Any] = dict(take.meta.get("parameters", {}) or {})
    if take.meta.get("layout"):
        extra[f"{GROUP}:LAYOUT"] = str(take.meta["layout"])
    if take.meta.get("simulation") is not None:
        extra[f"{GROUP}:SETTINGS"] = take.meta["simulation"]
    extra.update(parameters or {})
    named = [(*_check_name(key, dest), value) for key, value in extra.items()]

    c = ezc3d.c3d()
    point = c["parameters"]["POINT"]
    point["RATE"]["value"] = np.array([float(take.rate)])
    point["UNITS"]["value"] = ["mm"]
    point["LABELS"]["value"] = list(take.labels[:MAX_STRING])
    for j, s in enumerate(range(MAX_STRING, k, MAX_STRING), start=2):
        c.add_parameter("POINT", f"LABELS{j}", list(take.labels[s : s + MAX_STRING]))
    missing = np.isnan(pos).any(-1)
    data = np.ones((4, k, n))
    data[:3] = np.where(missing[..., None], 0.0, pos * 1000.0).transpose(2, 1, 0)
    c["data"]["points"] = data
    c["data"]["meta_points"] = {"residuals": np.where(missing, -1.0, 0.0).T[None]}
    size = (max(len(s) for s in take.labels) + 8) * k + 2048
    c.add_parameter("MANUFACTURER", "SOFTWARE", ["mocaptools"])
    for group, name, value in named:
        size += _add_value(c, group, name, value, dest)
    if n > EZC3D_MAX_FRAMES:
        c.add_parameter("TRIAL", "ACTUAL_START_FIELD", 1)
        c.add_parameter("TRIAL", "ACTUAL_END_FIELD", 1)
        c["parameters"]["TRIAL"]["ACTUAL_START_FIELD"]["value"] = np.array([1, 0])
        lo, hi = n & 0xFFFF, n >> 16
        c["parameters"]["TRIAL"]["ACTUAL_END_FIELD"]["value"] = np.array([lo - 65536 if lo > 32767 else lo, hi])
        c.add_parameter("POINT", "LONG_FRAMES", [float(n)])
    if size > MAX_PARAMETER_BYTES:
        raise WriteError(f"{dest}: C3D parameters too large (about {size} bytes; a file holds {MAX_PARAMETER_BYTES})")
    with atomic_path(dest, inputs=inputs) as tmp:
        target = tmp.with_name(tmp.name + ".c3d")
        try:
            c.write(str(target))
            os.replace(target, tmp)
        except (OSError, RuntimeError, ValueError, TypeError) as exc:
            raise WriteError(f"{dest}: ezc3d could not write the file ({_one_line(exc)})") from None
        finally:
            target.unlink(missing_ok=True)
    return dest


FORMAT = Format("c3d", (".c3d",), readers={"markers": read_markers}, writers={"markers": write_markers})
