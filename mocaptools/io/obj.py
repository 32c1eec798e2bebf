"""A rig from a folder of OBJ files: one neutral plus one OBJ per blendshape.

This is how ICT-FaceKit and many sculpting tools ship a face: the neutral
(``generic_neutral_mesh.obj``) and one full mesh per shape (``eyeBlink_L.obj``),
all with the same vertices in the same order. The shape name is the file
stem, the shape's delta is its mesh minus the neutral. Only ``v`` positions
and the neutral's ``f`` faces are read (``vt``/``vn``/groups/materials are
ignored); polygons are fan-triangulated; ``f 1/2/3`` forms and negative
(relative) indices are understood. Parsing is a split per line and one numpy
conversion per file, so ICT's 53 shapes import in about a second.
"""

from __future__ import annotations

import fnmatch
import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ReadError
from ..rig import Rig

Landmarks = Mapping[str, Sequence[int]] | Sequence[int] | str | Path | None


def read_obj_folder(
    folder: str | Path,
    *,
    vertices: slice | tuple[int, int] | None = None,
    neutral: str | None = None,
    landmarks: Landmarks = None,
    scale: float = 1.0,
    shapes: Sequence[str] | str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Rig:
    """Read a blendshape rig from a folder of OBJ files with one topology.

    Parameters
    ----------
    folder : path
    vertices : slice or (start, stop), optional
        Keep only this half-open vertex range (ICT: ``(0, 11248)`` is the skin
        without eyes, teeth and mouth interior); triangles entirely inside are
        kept and renumbered.
    neutral : str, optional
        File name or stem of the neutral; by default the one OBJ whose stem
        contains "neutral".
    landmarks : dict, list of ids, or path to a JSON file, optional
        Landmark vertex ids in the files' numbering (before ``vertices``). A
        plain list is the ``"multipie68"`` set; a JSON file holds
        ``{"multipie68": [...]}`` (other keys that are not id lists are skipped).
    scale : float, default=1.0
        Metres per OBJ unit: 0.01 for ICT-FaceKit's centimetres.
    shapes : list of stems or a glob pattern, optional
        Which shape files to read (default: every other ``.obj`` in the folder).
    progress : callable(done, total), optional
        Called after each file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ReadError(f"{folder}: no such folder")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ReadError(f"{folder}: scale must be a positive number of metres per OBJ unit, got {scale!r}")
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".obj"), key=lambda p: p.name)
    if not files:
        raise ReadError(f"{folder}: no .obj files in the folder")
    neutral_path = _find_neutral(folder, files, neutral)
    shape_paths = _select_shapes(folder, [p for p in files if p != neutral_path], shapes)
    total = len(shape_paths) + 1

    base, triangles = _parse_obj(neutral_path, faces=True)
    P = base.shape[0]
    if P == 0:
        raise ReadError(f"{neutral_path}: no vertices")
    start, stop = _vertex_range(neutral_path, vertices, P)
    if progress is not None:
        progress(1, total)
    deltas = np.empty((len(shape_paths), stop - start, 3), dtype=np.float32)
    for k, path in enumerate(shape_paths):
        pos, _ = _parse_obj(path, faces=False)
        if pos.shape[0] != P:
            raise ReadError(f"{path}: {pos.shape[0]} vertices, the neutral has {P}")
        deltas[k] = (pos[start:stop] - base[start:stop]) * scale
        if progress is not None:
            progress(k + 2, total)

    keep = ((triangles >= start) & (triangles < stop)).all(axis=1)
    tri = triangles[keep] - start
    marks = _landmarks(folder, landmarks, P, start, stop)
    meta: dict[str, Any] = {
        "source": str(folder),
        "format": "obj-folder",
        "neutral_file": neutral_path.name,
        "scale": float(scale),
        "vertex_range": [start, stop],
    }
    return Rig(base[start:stop] * scale, tri, deltas, [p.stem for p in shape_paths], marks, {}, folder.name, meta)


def _find_neutral(folder: Path, files: list[Path], neutral: str | None) -> Path:
    if neutral is not None:
        for p in files:
            if neutral in (p.name, p.stem):
                return p
        raise ReadError(f"{folder}: no neutral OBJ named {neutral!r}")
    found = [p for p in files if "neutral" in p.stem.lower()]
    if not found:
        raise ReadError(f"{folder}: no neutral OBJ (no file name contains 'neutral'; name it with neutral=...)")
    if len(found) > 1:
        names = ", ".join(p.name for p in found[:4])
        raise ReadError(f"{folder}: several OBJ files look like the neutral ({names}); choose one with neutral=...")
    return found[0]


def _select_shapes(folder: Path, candidates: list[Path], shapes: Sequence[str] | str | None) -> list[Path]:
    if shapes is None:
        return candidates
    if isinstance(shapes, str):
        chosen = [p for p in candidates if fnmatch.fnmatchcase(p.stem, shapes)]
        if not chosen:
            raise ReadError(f"{folder}: no shape OBJ matches {shapes!r}")
        return chosen
    by_stem = {p.stem: p for p in candidates}
    missing = [s for s in shapes if s not in by_stem]
    if missing:
        raise ReadError(f"{folder}: no shape OBJ for {missing[:3]}")
    return [by_stem[s] for s in shapes]


def _vertex_range(path: Path, vertices: slice | tuple[int, int] | None, P: int) -> tuple[int, int]:
    if vertices is None:
        return 0, P
    if isinstance(vertices, slice):
        if vertices.step not in (None, 1):
            raise ReadError(f"{path}: the vertex range must be contiguous (slice step {vertices.step})")
        start = 0 if vertices.start is None else vertices.start
        stop = P if vertices.stop is None else vertices.stop
    else:
        try:
            start, stop = (int(v) for v in vertices)
        except (TypeError, ValueError):
            raise ReadError(f"{path}: vertex range must be (start, stop), got {vertices!r}") from None
    if not 0 <= start < stop <= P:
        raise ReadError(f"{path}: vertex range [{start}, {stop}) is outside the mesh's {P} vertices")
    return int(start), int(stop)


def _landmarks(folder: Path, landmarks: Landmarks, P: int, start: int, stop: int) -> dict[str, np.ndarray]:
    if landmarks is None:
        return {}
    if isinstance(landmarks, (str, Path)):
        src = Path(landmarks)
        try:
            raw = json.loads(src.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ReadError(f"{src}: not a readable landmark JSON file ({exc})") from None
        if isinstance(raw, list):
            raw = {"multipie68": raw}
        if not isinstance(raw, dict):
            raise ReadError(f"{src}: a landmark file holds {{name: [vertex ids]}}")
        sets = {k: v for k, v in raw.items() if isinstance(v, list) and all(isinstance(i, int) for i in v)}
        where = src
    elif isinstance(landmarks, Mapping):
        sets, where = dict(landmarks), folder
    else:
        sets, where = {"multipie68": landmarks}, folder
    out = {}
    for name, ids in sets.items():
        arr = np.asarray(ids, dtype=np.int64).ravel()
        if arr.size and (arr.min() < 0 or arr.max() >= P):
            raise ReadError(f"{where}: landmark set {name!r} has vertex ids outside [0, {P})")
        if arr.size and (arr.min() < start or arr.max() >= stop):
            raise ReadError(f"{where}: landmark set {name!r} has vertices outside the kept range [{start}, {stop})")
        out[str(name)] = arr - start
    return out


def _parse_obj(path: Path, *, faces: bool) -> tuple[np.ndarray, np.ndarray]:
    """Vertex positions (P, 3) and, if asked, fan-triangulated faces (T, 3) of one OBJ."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ReadError(f"{path}: cannot read ({exc.strerror or exc})") from None
    lines = data.split(b"\n")
    if not faces:
        fast = _fast_positions(lines)
        if fast is not None:
            return fast, np.zeros((0, 3), dtype=np.int64)
    v_at = [i for i, ln in enumerate(lines) if ln[:2] in (b"v ", b"v\t")]
    tokens = [lines[i].split() for i in v_at]
    short = [i for i, t in zip(v_at, tokens) if len(t) < 4]
    if short:
        raise ReadError(f"{path}: line {short[0] + 1}: a vertex needs x y z")
    try:
        pos = np.array([t[1:4] for t in tokens], dtype=np.float64).reshape(len(tokens), 3)
    except ValueError:
        raise ReadError(f"{path}: line {_bad_float_line(tokens, v_at) + 1}: vertex coordinates are not numbers") from None
    if not np.isfinite(pos).all():
        i = int(np.flatnonzero(~np.isfinite(pos).all(1))[0])
        raise ReadError(f"{path}: line {v_at[i] + 1}: vertex coordinates are not finite")
    if not faces:
        return pos, np.zeros((0, 3), dtype=np.int64)
    return pos, _faces(path, lines, np.asarray(v_at), pos.shape[0])


def _fast_positions(lines: list[bytes]) -> np.ndarray | None:
    """Positions when every ``v`` line is exactly ``v x y z`` and finite, else None (slow path)."""
    payload = [ln[2:] for ln in lines if ln[:2] in (b"v ", b"v\t")]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            flat = np.fromstring(b" ".join(payload), sep=" ")
    except ValueError:
        return None
    if flat.size != 3 * len(payload) or not np.isfinite(flat).all():
        return None
    return flat.reshape(-1, 3)


def _bad_float_line(tokens: list[list[bytes]], v_at: list[int]) -> int:
    for i, t in zip(v_at, tokens):
        try:
            [float(x) for x in t[1:4]]
        except ValueError:
            return i
    return v_at[0]


def _faces(path: Path, lines: list[bytes], v_at: np.ndarray, P: int) -> np.ndarray:
    f_at = [i for i, ln in enumerate(lines) if ln[:2] in (b"f ", b"f\t")]
    if not f_at:
        return np.zeros((0, 3), dtype=np.int64)
    corners: list[int] = []
    sizes = np.empty(len(f_at), dtype=np.int64)
    for k, i in enumerate(f_at):
        refs = lines[i].split()[1:]
        if len(refs) < 3:
            raise ReadError(f"{path}: line {i + 1}: a face needs at least 3 vertices")
        try:
            corners.extend(int(r.split(b"/", 1)[0]) for r in refs)
        except ValueError:
            raise ReadError(f"{path}: line {i + 1}: face vertex indices are not integers") from None
        sizes[k] = len(refs)
    idx = np.asarray(corners, dtype=np.int64)
    # Negative indices count back from the vertices defined before the face line.
    defined = np.repeat(np.searchsorted(v_at, np.asarray(f_at)), sizes)
    idx = np.where(idx < 0, defined + idx, idx - 1)
    bad = (idx < 0) | (idx >= P)
    if bad.any():
        face = int(np.searchsorted(np.cumsum(sizes), int(np.flatnonzero(bad)[0]), side="right"))
        raise ReadError(f"{path}: line {f_at[face] + 1}: face refers to a vertex outside 1..{P}")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    n_tri = sizes - 2
    first = np.repeat(starts, n_tri)
    offset = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    return np.stack([idx[first], idx[first + offset], idx[first + offset + 1]], axis=1)
