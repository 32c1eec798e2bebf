"""Marker takes as ``.npz`` arrays: the plain-numpy way to hand markers to a model.

Arrays: ``positions`` (n_frames, n_markers, 3) in metres, NaN = missing;
``labels`` (n_markers strings; default M01, M02...); ``rate`` (frames per
second; ``fps`` is accepted too). Read with ``allow_pickle=False``: a file
cannot run code. (Trained models are ``.npz`` too, with their own layout:
:mod:`mocaptools.solve.model`.)
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import ReadError
from ..markers import MarkerTake
from . import Format, atomic_path


def load_arrays(path: str | Path, what: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, without pickle; :class:`ReadError` "PATH: not WHAT (reason)" otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ReadError(f"{path}: not {what} ({exc})") from None


def read_markers(path: str | Path) -> MarkerTake:
    """A marker take from an ``.npz`` of arrays."""
    path = Path(path)
    data = load_arrays(path, "an .npz of marker arrays")
    if "positions" not in data:
        raise ReadError(f"{path}: no 'positions' array (have: {sorted(data)})")
    P = np.asarray(data["positions"], dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ReadError(f"{path}: 'positions' must be (n_frames, n_markers, 3), got {P.shape}")
    labels = [str(s) for s in data["labels"]] if "labels" in data else [f"M{i + 1:02d}" for i in range(P.shape[1])]
    if len(labels) != P.shape[1]:
        raise ReadError(f"{path}: {len(labels)} labels for {P.shape[1]} markers")
    rate_key = "rate" if "rate" in data else "fps" if "fps" in data else None
    if rate_key is None:
        raise ReadError(f"{path}: no 'rate' (frames per second)")
    rate = float(np.asarray(data[rate_key]).ravel()[0])
    if not np.isfinite(rate) or rate <= 0:
        raise ReadError(f"{path}: rate must be a positive number, got {rate}")
    return MarkerTake(P, labels, rate, {"source": str(path)})


def write_markers(take: MarkerTake, path: str | Path) -> Path:
    """Write ``positions``, ``labels`` and ``rate`` (atomically: a temporary file, then a rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, positions=take.positions, labels=np.array(take.labels, dtype=str), rate=np.float64(take.rate))
    return path


FORMAT = Format("npz", (".npz",), readers={"markers": read_markers}, writers={"markers": write_markers})
