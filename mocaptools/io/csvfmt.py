"""CSV weight curves: Epic Live Link Face exports, and a plain table of our own.

Live Link Face (``flavour="livelink"``)
    Header ``Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,...,RightEyeRoll``
    (``BlendshapeCount`` is accepted too), one row per frame. The 52 ARKit
    columns must all be there, once each (other spellings of the same shape,
    such as ``eyeBlink_L``, are recognised by :func:`mocaptools.names.key`);
    names are kept as spelt in the file. The head and eye rotation columns go
    to ``curves.channels`` under their column names, the timecodes to
    ``curves.timecode`` as strings.

    The frame rate comes from the timecodes ``HH:MM:SS:FF.fff``: ``FF`` counts
    frames of a timecode base (60 on an iPhone, whatever the capture rate) and
    ``.fff`` is a sub-frame. The base is measured where the seconds roll over
    (``...:59.x`` → ``...:01.x`` is a base of 60 with a step of 2); the step is
    the median distance between rows in base frames, so dropped frames do not
    matter; the rate is ``base / round(step)`` — the nominal rate: a 59.94 Hz
    take (step 1.001) is a 60 fps file, and so a 29.97 fps curve written here
    reads back as 30 fps (use the table or JSON to keep such a rate exactly).
    A step not near an integer (24 fps on a base of 60) gives ``base / mean
    step`` to 3 decimals. Without any seconds rollover the base
    is taken as 60; a single row gives 60 fps. Pass ``fps=`` to override.

Table (``flavour="table"``)
    Header ``frame,time[,timecode],<shape names...>[,channel:<name>...]``.
    ``frame`` holds consecutive integers, ``time`` is ``frame / fps`` in
    seconds. The rate read back is ``(last frame - first frame) / (last time -
    first time)``, snapped to 6 decimals when it is that close (it then is the
    written rate exactly); a one-row table is 30 fps unless ``fps=`` says
    otherwise. Numbers are written with ``repr`` so weights round-trip exactly;
    spreadsheets open the file as it is.
"""

from __future__ import annotations

import csv
import difflib
import io
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..curves import Curves
from ..errors import MocapError, ReadError, WriteError
from ..names import ARKIT_52, key, shape_matrix
from . import Format, atomic_path

#: Head and eye rotation columns of a Live Link Face CSV, in file order.
LIVELINK_CHANNELS: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)
#: ``BlendShapeCount`` value Live Link Face writes (52 shapes + 9 rotations).
LIVELINK_COUNT = 61
#: Timecode base assumed when a take holds no seconds rollover (iPhone Live Link).
LIVELINK_TIMEBASE = 60
_STANDARD_TIMEBASES = (24, 25, 30, 48, 50, 60, 72, 90, 96, 100, 120, 144, 240)
_TIMECODE = re.compile(r"^(\d+):(\d{1,2}):(\d{1,2})[:;](\d+)(?:\.(\d+))?$")
_CHANNEL_PREFIX = "channel:"
_TABLE_RESERVED = ("frame", "time", "timecode")
_TABLE_DEFAULT_FPS = 30.0


# -- reading ------------------------------------------------------------------
def read_curves(path: str | Path, *, fps: float | None = None) -> Curves:
    """Read a Live Link Face CSV or a mocaptools table CSV (told apart by the first column)."""
    path = Path(path)
    rows = _rows(path)
    first = rows[0][1][0].strip().lower()
    if first not in ("timecode", "frame"):
        raise ReadError(
            f"{path}: not a Live Link Face CSV (first column 'Timecode') nor a mocaptools table "
            f"(first column 'frame'); the first column is {rows[0][1][0]!r}"
        )
    try:
        return _read_livelink(path, rows, fps) if first == "timecode" else _read_table(path, rows, fps)
    except ReadError:
        raise
    except MocapError as exc:
        raise ReadError(f"{path}: {exc}") from None


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    """Non-blank CSV rows with their 1-based line numbers; the header first."""
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise ReadError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise ReadError(f"{path}: not a text CSV file (not UTF-8)") from None
    except OSError as exc:
        raise ReadError(f"{path}: cannot read ({exc.strerror or exc})") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    rows = []
    try:
        for r in reader:
            if r and any(c.strip() for c in r):
                rows.append((reader.line_num, r))
    except csv.Error as exc:
        raise ReadError(f"{path}: line {reader.line_num}: not CSV ({exc})") from None
    if not rows:
        raise ReadError(f"{path}: empty file")
    if len(rows) == 1:
        raise ReadError(f"{path}: header only, no frames")
    width = len(rows[0][1])
    for line, r in rows[1:]:
        if len(r) != width:
            raise ReadError(f"{path}: line {line} has {len(r)} fields, the header has {width}")
    return rows


def _numbers(path: Path, rows: list[tuple[int, list[str]]], cols: Sequence[int], names: Sequence[str]) -> np.ndarray:
    """The given columns of the data rows as a finite float array (n_rows, len(cols))."""
    data = [[r[c] for c in cols] for _, r in rows[1:]]
    try:
        arr = np.array(data, dtype=np.float64).reshape(len(data), len(cols))
    except ValueError:
        for (line, _), values in zip(rows[1:], data):
            for name, v in zip(names, values):
                try:
                    float(v)
                except ValueError:
                    raise ReadError(f"{path}: line {line}, column {name!r}: {v.strip()!r} is not a number") from None
        raise ReadError(f"{path}: values are not numbers") from None
    bad = ~np.isfinite(arr)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ReadError(f"{path}: line {rows[i + 1][0]}, column {names[j]!r}: {data[i][j].strip()!r} is not a finite number")
    return arr


def _read_livelink(path: Path, rows: list[tuple[int, list[str]]], fps: float | None) -> Curves:
    header = [c.strip() for c in rows[0][1]]
    arkit = {key(n): i for i, n in enumerate(ARKIT_52)}
    channels_lower = {c.lower(): c for c in LIVELINK_CHANNELS}
    known = ["Timecode", "BlendShapeCount", *ARKIT_52, *LIVELINK_CHANNELS]
    shape_cols: list[int] = []
    seen: dict[int, str] = {}
    chan_cols: dict[str, int] = {}
    count_col: int | None = None
    for c, name in enumerate(header[1:], start=1):
        low = name.lower()
        if low == "blendshapecount":
            if count_col is not None:
                raise ReadError(f"{path}: column {name!r} appears twice")
            count_col = c
        elif key(name) in arkit:
            idx = arkit[key(name)]
            if idx in seen:
                raise ReadError(f"{path}: columns {seen[idx]!r} and {name!r} are the same ARKit shape")
            seen[idx] = name
            shape_cols.append(c)
        elif low in channels_lower:
            if name in chan_cols:
                raise ReadError(f"{path}: column {name!r} appears twice")
            chan_cols[name] = c
        else:
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ReadError(f"{path}: unknown column {name!r}{hint}")
    missing = [n for i, n in enumerate(ARKIT_52) if i not in seen]
    if missing:
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        plural = "s" if len(missing) > 1 else ""
        raise ReadError(f"{path}: missing column{plural} {', '.join(repr(m) for m in missing[:3])}{more}")
    num_cols = shape_cols + list(chan_cols.values()) + ([count_col] if count_col is not None else [])
    num_names = [header[c] for c in num_cols]
    values = _numbers(path, rows, num_cols, num_names)
    weights = values[:, : len(shape_cols)]
    channels = {n: values[:, len(shape_cols) + k].copy() for k, n in enumerate(chan_cols)}
    timecode = [r[0].strip() for _, r in rows[1:]]
    seconds, sub = _parse_timecodes(path, timecode, [line for line, _ in rows[1:]])
    rate, dropped = _livelink_rate(seconds, sub)
    meta: dict[str, Any] = {"source": str(path), "format": "livelink", "dropped_frames": dropped}
    if fps is not None:
        meta["timecode_fps"] = rate
        rate = fps
    return Curves(weights, [header[c] for c in shape_cols], rate, timecode, channels, meta)


def _parse_timecodes(path: Path, timecode: Sequence[str], lines: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Whole seconds and frames-within-the-second (FF plus the sub-frame) of each timecode."""
    seconds = np.empty(len(timecode), dtype=np.int64)
    frames = np.empty(len(timecode), dtype=np.float64)
    for i, tc in enumerate(timecode):
        m = _TIMECODE.match(tc)
        if m is None:
            raise ReadError(f"{path}: line {lines[i]}: timecode {tc!r} is not HH:MM:SS:FF.fff")
        h, mi, s, ff, frac = m.groups()
        seconds[i] = int(h) * 3600 + int(mi) * 60 + int(s)
        frames[i] = int(ff) + (float("0." + frac) if frac else 0.0)
    return seconds, frames


def _livelink_rate(seconds: np.ndarray, frames: np.ndarray) -> tuple[float, int]:
    """Nominal frame rate and number of dropped frames from Live Link timecodes."""
    ff_max = int(np.floor(frames.max()))
    base = _timebase(seconds, frames, ff_max)
    t = seconds * float(base) + frames
    d = np.diff(t)
    d = d[d > 0]
    if d.size == 0:
        return float(LIVELINK_TIMEBASE), 0
    step = float(np.median(d))
    k = round(step)
    if k >= 1 and abs(step - k) <= 0.1:
        rate = base / k
    else:
        regular = d[(d > 0.5 * step) & (d < 1.5 * step)]
        rate = round(base / float(regular.mean()), 3)
    big = d[d > 1.5 * step]
    dropped = int(np.rint(big / step).sum() - big.size) if big.size else 0
    return float(rate), dropped


def _timebase(seconds: np.ndarray, frames: np.ndarray, ff_max: int) -> int:
    """Frames per timecode second, measured across seconds rollovers."""
    ds = np.diff(seconds)
    df = np.diff(frames)
    within = df[(ds == 0) & (df > 0)]
    roll = ds == 1
    if within.size and roll.any():
        step = float(np.median(within))
        estimate = int(round(float(np.median(frames[:-1][roll] - frames[1:][roll])) + step))
        if estimate > ff_max:
            return estimate
    if not (ds != 0).any() and ff_max < LIVELINK_TIMEBASE:
        return LIVELINK_TIMEBASE
    for b in _STANDARD_TIMEBASES:
        if b > ff_max:
            return b
    return ff_max + 1


def _read_table(path: Path, rows: list[tuple[int, list[str]]], fps: float | None) -> Curves:
    header = rows[0][1]
    if len(header) < 2 or header[1].strip().lower() != "time":
        raise ReadError(f"{path}: a mocaptools table starts with the columns 'frame,time'")
    has_tc = len(header) > 2 and header[2].strip().lower() == "timecode"
    start = 3 if has_tc else 2
    shape_cols: list[int] = []
    chan_cols: dict[str, int] = {}
    names: set[str] = set()
    for c in range(start, len(header)):
        name = header[c]
        if name.startswith(_CHANNEL_PREFIX):
            target, what = name[len(_CHANNEL_PREFIX):], "channel"
        else:
            target, what = name, "shape"
        if (what, target) in names:
            raise ReadError(f"{path}: {what} column {name!r} appears twice")
        names.add((what, target))
        if what == "channel":
            chan_cols[target] = c
        else:
            shape_cols.append(c)
    cols = [0, 1, *shape_cols, *chan_cols.values()]
    values = _numbers(path, rows, cols, [header[c] for c in cols])
    frame, time = values[:, 0], values[:, 1]
    lines = [line for line, _ in rows[1:]]
    if not np.array_equal(frame, np.round(frame)):
        i = int(np.flatnonzero(frame != np.round(frame))[0])
        raise ReadError(f"{path}: line {lines[i]}: frame {float(frame[i])!r} is not a whole number")
    gaps = np.flatnonzero(np.diff(frame) != 1)
    if gaps.size:
        i = int(gaps[0]) + 1
        raise ReadError(f"{path}: line {lines[i]}: frame {int(frame[i])} after {int(frame[i - 1])}, frames must be consecutive")
    back = np.flatnonzero(np.diff(time) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ReadError(f"{path}: line {lines[i]}: time {float(time[i])!r} does not increase")
    if fps is None:
        if len(frame) > 1:
            fps = (frame[-1] - frame[0]) / (time[-1] - time[0])
            snapped = round(fps, 6)
            if abs(snapped - fps) <= 1e-12 * fps:
                fps = snapped
        else:
            fps = _TABLE_DEFAULT_FPS
    n = len(shape_cols)
    weights = values[:, 2 : 2 + n]
    channels = {name: values[:, 2 + n + k].copy() for k, name in enumerate(chan_cols)}
    timecode = [r[2] for _, r in rows[1:]] if has_tc else None
    meta = {"source": str(path), "format": "table", "first_frame": int(frame[0])}
    return Curves(weights, [header[c] for c in shape_cols], float(fps), timecode, channels, meta)


# -- writing ------------------------------------------------------------------
def write_curves(
    curves: Curves,
    path: str | Path,
    *,
    flavour: str = "auto",
    rig: Any = None,
    mapping: Mapping[str, Sequence[str]] | None = None,
    inputs: tuple[str | Path, ...] = (),
) -> Path:
    """Write curves as a Live Link Face CSV or a table CSV.

    Parameters
    ----------
    flavour : {"auto", "livelink", "table"}
        ``"auto"`` writes Live Link when at least half of the shapes have an
        ARKit name, else a table.
    rig : Rig, optional
        Write the curves in the rig's shape set (``curves.conform(rig.shape_names,
        mapping)``) before choosing the flavour; ``mapping`` then maps to the
        rig's names, otherwise to the ARKit names of a Live Link file.
    mapping : dict, optional
        Source shape name → target names (see :func:`mocaptools.names.read_mapping`).
    inputs : paths never to overwrite.

    Shapes without an ARKit name are left out of a Live Link file; ARKit
    shapes the curves do not drive (``TongueOut`` for an ICT rig) and absent
    head/eye channels are written as 0.
    """
    path = Path(path)
    if flavour not in ("auto", "livelink", "table"):
        raise WriteError(f"{path}: unknown CSV flavour {flavour!r} (use 'auto', 'livelink' or 'table')")
    if curves.n_frames == 0:
        raise WriteError(f"{path}: no frames to write")
    if rig is not None:
        curves = curves.conform(rig.shape_names, mapping, source=str(path))
        mapping = None
    if flavour == "auto":
        _, unmatched, _ = shape_matrix(curves.shape_names, ARKIT_52, mapping)
        flavour = "livelink" if curves.n_shapes and len(unmatched) <= curves.n_shapes / 2 else "table"
    text = _livelink_text(curves, path, mapping) if flavour == "livelink" else _table_text(curves, path)
    with atomic_path(path, inputs=inputs) as tmp:
        tmp.write_bytes(text.encode("utf-8"))
    return path


def _livelink_text(curves: Curves, path: Path, mapping: Mapping[str, Sequence[str]] | None) -> str:
    arkit = curves.conform(list(ARKIT_52), mapping, min_matched=0.0, source=str(path))
    if arkit is not curves and len(arkit.meta.get("undriven_shapes", ())) == len(ARKIT_52):
        raise WriteError(
            f"{path}: none of the shapes {curves.shape_names[:3]} has an ARKit name; "
            "write flavour='table' or pass a mapping"
        )
    n = curves.n_frames
    lower = {k.lower(): v for k, v in curves.channels.items()}
    chans = np.stack([lower.get(c.lower(), np.zeros(n)) for c in LIVELINK_CHANNELS], axis=1) if n else np.zeros((0, 9))
    if not np.isfinite(chans).all():
        raise WriteError(f"{path}: head/eye channels hold non-finite values")
    tc = curves.timecode
    if tc is None or not all(_TIMECODE.match(t) for t in tc):
        tc = livelink_timecodes(n, curves.fps)
    out = io.StringIO()
    out.write(",".join(["Timecode", "BlendShapeCount", *ARKIT_52, *LIVELINK_CHANNELS]) + "\n")
    values = np.concatenate([arkit.weights, chans], axis=1)
    fmt = ",".join(["%.10f"] * values.shape[1])
    for t, row in zip(tc, values.tolist()):
        out.write(f"{t},{LIVELINK_COUNT},{fmt % tuple(row)}\n")
    return out.getvalue()


def livelink_timecodes(n_frames: int, fps: float, start: int = 0) -> list[str]:
    """Live Link style timecodes ``HH:MM:SS:FF.fff`` for frames ``start..start+n_frames-1``.

    The timecode base is 60 when the rate divides it (30 fps steps by 2, as
    an iPhone does), else the rate itself for whole rates (24, 25, 120...),
    else 60 with a sub-frame part.
    """
    r = round(fps)
    if abs(fps - r) < 1e-6 and r >= 1:
        base = LIVELINK_TIMEBASE if LIVELINK_TIMEBASE % r == 0 else r
    else:
        base = LIVELINK_TIMEBASE if fps <= LIVELINK_TIMEBASE else math.ceil(fps)
    out = []
    for i in range(start, start + n_frames):
        u = i * base / fps
        whole = math.floor(u + 1e-9)
        ms = round((u - whole) * 1000)
        if ms >= 1000:
            whole, ms = whole + 1, 0
        secs, ff = divmod(whole, base)
        h, rem = divmod(secs, 3600)
        m, s = divmod(rem, 60)
        out.append(f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{max(ms, 0):03d}")
    return out


def _table_text(curves: Curves, path: Path) -> str:
    if len(set(curves.shape_names)) != len(curves.shape_names):
        raise WriteError(f"{path}: duplicate shape names")
    for name in [*curves.shape_names, *curves.channels, *(curves.timecode or ())]:
        if "\r" in name:
            raise WriteError(f"{path}: name or timecode {name!r} holds a carriage return")
    for name in curves.shape_names:
        if name.strip().lower() in _TABLE_RESERVED or name.startswith(_CHANNEL_PREFIX):
            raise WriteError(f"{path}: shape name {name!r} clashes with a table column; rename the shape")
    for name, v in curves.channels.items():
        if not np.isfinite(v).all():
            raise WriteError(f"{path}: channel {name!r} holds non-finite values")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    has_tc = curves.timecode is not None
    w.writerow(["frame", "time", *(["timecode"] if has_tc else []), *curves.shape_names,
                *(_CHANNEL_PREFIX + c for c in curves.channels)])
    chans = list(curves.channels.values())
    for i, row in enumerate(curves.weights.tolist()):
        cells = [str(i), repr(i / curves.fps)]
        if has_tc:
            cells.append(curves.timecode[i])
        cells.extend(repr(v) for v in row)
        cells.extend(repr(float(c[i])) for c in chans)
        w.writerow(cells)
    return out.getvalue()


FORMAT = Format("csv", (".csv",), readers={"curves": read_curves}, writers={"curves": write_curves})
