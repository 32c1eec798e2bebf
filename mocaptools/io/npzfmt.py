"""Marker takes as ``.npz`` arrays: the plain-numpy way to hand markers to a model.

Arrays: ``positions`` (n_frames, n_markers, 3) in metres, NaN = missing;
``labels`` (n_markers strings; default M01, M02...); ``rate`` (frames per
second; ``fps`` is accepted too). Read with ``allow_pickle=False``: a file
cannot run code. (Trained models are ``.npz`` too, with their own layout:
:mod:`mocaptools.solve.model`.)
"""

from __future__ import annotations

import io
import zipfile
import zlib
from pathlib import Path
from typing import BinaryIO, Mapping

import numpy as np

from ..errors import ReadError
from ..markers import MarkerTake
from . import Format, atomic_path


#: A member may expand to at most this many times its compressed size (plus an allowance); a bomb does not.
MAX_RATIO = 200
#: Up to this many bytes a member may expand by any ratio: a trained model's near-diagonal matrix (a GP's
#: 500 × 500 Cholesky factor of a kernel close to the identity, 2 MB) deflates about 400×.
_ALLOWANCE = 1 << 24
#: The zip compression methods Python's zipfile reads (numpy writes stored or deflate).
_COMPRESSIONS = frozenset({zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA})


#: An array is deflated when the first :data:`_PROBE` bytes of its ``.npy`` deflate (level 1) below this fraction
#: of their size. A model's float64 matrices (an SOGP basis, a GP's training inputs) deflate by about 7 % at 25 ms
#: per MB; a triangular factor or a marker take's NaN runs deflate 2–4×.
_DEFLATE_BELOW = 0.8
_PROBE = 1 << 16
#: Every member's timestamp, so that the same arrays give the same bytes.
_EPOCH = (1980, 1, 1, 0, 0, 0)


def write_arrays(fh: BinaryIO, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``fh`` as an ``.npz`` that :func:`numpy.load` reads: each array deflated only where
    that pays (:data:`_DEFLATE_BELOW`), and no clock in the bytes."""
    with zipfile.ZipFile(fh, "w", allowZip64=True) as zf:
        for name, value in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(value), allow_pickle=False)
            raw = buf.getbuffer()
            head = raw[:_PROBE]
            deflate = len(zlib.compress(head, 1)) < _DEFLATE_BELOW * len(head)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
            zf.writestr(info, raw, compresslevel=1 if deflate else None)


def load_arrays(path: str | Path, what: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, without pickle; :class:`ReadError` "PATH: not WHAT (reason)" otherwise.

    Before anything is decompressed or allocated, each member's declared size
    is checked against its compressed bytes (no decompression bomb) and each
    array header's shape against the member's size (no count the data cannot back).
    """
    try:
        with zipfile.ZipFile(path) as zf:
            return {name.removesuffix(".npy"): _member(zf, info, path) for info in zf.infolist()
                    if (name := info.filename).endswith(".npy")}
    except FileNotFoundError:
        raise ReadError(f"{path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error, RuntimeError) as exc:
        raise ReadError(f"{path}: not {what} ({type(exc).__name__}: {exc})") from None


def _member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: str | Path) -> np.ndarray:
    """One ``.npy`` member, its compression and sizes checked before it is read."""
    if info.compress_type not in _COMPRESSIONS:
        raise ValueError(f"member {info.filename!r} uses zip compression method {info.compress_type}, "
                         f"which is not stored, deflate, bzip2 or lzma")
    if info.file_size > MAX_RATIO * info.compress_size + _ALLOWANCE:
        raise ValueError(f"member {info.filename!r} expands {info.compress_size} bytes to {info.file_size} "
                         f"(more than {MAX_RATIO}x): refused")
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"member {info.filename!r} has .npy format version {version}, not 1.0 or 2.0")
        if dtype.hasobject:
            raise ValueError(f"member {info.filename!r} holds Python objects (not read: no pickle)")
        n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if n_bytes > info.file_size:
            raise ValueError(f"member {info.filename!r} claims shape {shape} ({n_bytes} bytes) in "
                             f"{info.file_size} bytes")
        data = fh.read(n_bytes)
    if len(data) != n_bytes:
        raise ValueError(f"member {info.filename!r} is truncated")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C").copy()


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
            write_arrays(fh, {"positions": take.positions, "labels": np.array(take.labels, dtype=str),
                              "rate": np.float64(take.rate)})
    return path


FORMAT = Format("npz", (".npz",), readers={"markers": read_markers}, writers={"markers": write_markers})
