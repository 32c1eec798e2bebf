"""Weight curves as JSON: exact, self-describing, and easy to read from any language.

::

    {"format": "mocaptools.curves", "version": 1, "fps": 60.0,
     "shape_names": ["eyeBlink_L", ...], "weights": [[0.1, ...], ...],
     "timecode": ["00:00:00:00.000", ...] | null,
     "channels": {"HeadYaw": [...]}, "meta": {...}}

Floats are written with ``repr`` (Python's ``json``), so weights, channels
and the rate read back bit for bit. A non-finite channel value is written as
``null`` and read back as NaN. Other mocaptools JSON files (layouts, mappings)
carry another ``"format"`` and are refused with a message saying what they are.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..curves import Curves
from ..errors import MocapError, ReadError, WriteError
from . import Format, atomic_path, json_default
from ..untrusted import loads_json, read_file

FORMAT_NAME = "mocaptools.curves"
VERSION = 1


def read_curves(path: str | Path, *, fps: float | None = None) -> Curves:
    """Read curves written by :func:`write_curves`; ``fps`` overrides the stored rate."""
    path = Path(path)
    doc = loads_json(read_file(path, "weight curves"), path, "weight curves")
    if not isinstance(doc, dict):
        raise ReadError(f"{path}: expected a JSON object, found {type(doc).__name__}")
    kind = doc.get("format")
    if kind != FORMAT_NAME:
        what = f"a {kind!r} file" if isinstance(kind, str) else "a JSON file without a 'format' key"
        raise ReadError(f"{path}: {what}, not weight curves (format {FORMAT_NAME!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ReadError(f"{path}: 'version' must be a positive integer, got {version!r}")
    if version > VERSION:
        raise ReadError(f"{path}: curves file version {version} is newer than this mocaptools reads ({VERSION})")
    rate = doc.get("fps")
    if not _is_number(rate) or not _finite(rate) or rate <= 0:
        raise ReadError(f"{path}: 'fps' must be a positive number, got {rate!r}")
    names = doc.get("shape_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ReadError(f"{path}: 'shape_names' must be a list of strings")
    weights = _matrix(path, doc.get("weights"), len(names))
    n = weights.shape[0]
    timecode = doc.get("timecode")
    if timecode is not None:
        if not isinstance(timecode, list) or not all(isinstance(t, str) for t in timecode):
            raise ReadError(f"{path}: 'timecode' must be null or a list of strings")
        if len(timecode) != n:
            raise ReadError(f"{path}: {len(timecode)} timecodes for {n} frames")
    raw_channels = doc.get("channels", {})
    if not isinstance(raw_channels, dict):
        raise ReadError(f"{path}: 'channels' must be an object of name → list of numbers")
    channels = {}
    for name, values in raw_channels.items():
        if not isinstance(values, list) or not all(v is None or (_is_number(v) and _finite(v)) for v in values):
            raise ReadError(f"{path}: channel {name!r} must be a list of finite numbers or nulls")
        if len(values) != n:
            raise ReadError(f"{path}: channel {name!r} has {len(values)} values for {n} frames")
        channels[name] = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise ReadError(f"{path}: 'meta' must be an object")
    meta = dict(meta)
    if "source" in meta and meta["source"] != str(path):
        meta["origin"] = meta["source"]
    meta["source"] = str(path)
    try:
        return Curves(weights, names, rate if fps is None else fps, timecode, channels, meta)
    except MocapError as exc:
        raise ReadError(f"{path}: {exc}") from None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _matrix(path: Path, rows: Any, width: int) -> np.ndarray:
    if not isinstance(rows, list):
        raise ReadError(f"{path}: 'weights' must be a list of frames (lists of numbers)")
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != width:
            got = f"{len(row)} values" if isinstance(row, list) else type(row).__name__
            raise ReadError(f"{path}: weights of frame {i} must be a list of {width} numbers, got {got}")
        for j, v in enumerate(row):
            if not _is_number(v):
                raise ReadError(f"{path}: weight {j} of frame {i} is {v!r}, not a number")
    try:
        out = np.array(rows, dtype=np.float64).reshape(len(rows), width)
    except OverflowError:
        raise ReadError(f"{path}: a weight is too large for a float") from None
    bad = np.argwhere(~np.isfinite(out))
    if bad.size:
        i, j = bad[0]
        raise ReadError(f"{path}: weight {j} of frame {i} is not a finite number")
    return out


def write_curves(
    curves: Curves,
    path: str | Path,
    *,
    rig: Any = None,
    mapping: Mapping[str, Sequence[str]] | None = None,
    inputs: tuple[str | Path, ...] = (),
) -> Path:
    """Write curves as a ``mocaptools.curves`` JSON file (atomically).

    With a ``rig``, the curves are first expressed in the rig's shape set
    (``curves.conform(rig.shape_names, mapping)``), as the CSV writer does.
    """
    path = Path(path)
    if rig is not None:
        curves = curves.conform(rig.shape_names, mapping, source=str(path))
    doc = {
        "format": FORMAT_NAME,
        "version": VERSION,
        "fps": curves.fps,
        "shape_names": list(curves.shape_names),
        "weights": curves.weights.tolist(),
        "timecode": None if curves.timecode is None else list(curves.timecode),
        "channels": {k: [v if math.isfinite(v) else None for v in c.tolist()] for k, c in curves.channels.items()},
        "meta": dict(curves.meta),
    }
    try:
        text = json.dumps(doc, default=json_default, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise WriteError(f"{path}: curves metadata cannot be written as JSON ({exc})") from None
    with atomic_path(path, inputs=inputs) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return path


FORMAT = Format("json", (".json",), readers={"curves": read_curves}, writers={"curves": write_curves})
