"""glTF container: GLB chunks, buffers (data URIs, external .bin), accessors decoded as numpy views."""

from __future__ import annotations

import base64
import binascii
import contextlib
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import ReadError
from ...untrusted import parse_json, read_file, read_uri


#: componentType → (little-endian numpy dtype, divisor of the normalized form).
COMPONENTS: dict[int, tuple[str, float]] = {
    5120: ("<i1", 127.0),
    5121: ("<u1", 255.0),
    5122: ("<i2", 32767.0),
    5123: ("<u2", 65535.0),
    5125: ("<u4", 4294967295.0),
    5126: ("<f4", 1.0),
}
#: accessor type → number of components.
N_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
MODES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES", 5: "TRIANGLE_STRIP",
         6: "TRIANGLE_FAN"}

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963

#: Required extensions that are safe to ignore for geometry (they only change rendering).
_RENDER_ONLY_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_", "MSFT_texture_")
_SUPPORTED_REQUIRED = {"KHR_mesh_quantization"}
_COMPRESSION_HINT = {
    "EXT_meshopt_compression": "meshopt-compressed buffers",
    "KHR_meshopt_compression": "meshopt-compressed buffers",
    "KHR_draco_mesh_compression": "Draco-compressed meshes",
}

#: Top-level extras keys that hold vertex sets (not copied into ``rig.meta``).
_ANNOTATION_KEYS = ("landmarks", "regions")


# ---------------------------------------------------------------------------
# container


@dataclass
class _Source:
    """A parsed glTF file: its JSON document and lazily decoded buffers."""

    path: Path
    doc: dict[str, Any]
    bin_chunk: memoryview | None
    glb: bool
    _buffers: dict[int, memoryview] = field(default_factory=dict)

    def error(self, message: str) -> ReadError:
        return ReadError(f"{self.path}: {message}")

    def items(self, kind: str) -> list[Any]:
        value = self.doc.get(kind, [])
        if not isinstance(value, list):
            raise self.error(f"'{kind}' must be a list, got {type(value).__name__}")
        return value

    def item(self, kind: str, index: Any) -> dict[str, Any]:
        """``doc[kind][index]`` with a clear error for dangling references."""
        items = self.items(kind)
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(items):
            raise self.error(f"refers to {kind}[{index}], but the file has {len(items)} {kind}")
        value = items[index]
        if not isinstance(value, dict):
            raise self.error(f"{kind}[{index}] is not a JSON object")
        return value

    def buffer(self, index: int) -> memoryview:
        """The bytes of ``buffers[index]`` (GLB chunk, data URI or external file)."""
        if index in self._buffers:
            return self._buffers[index]
        buf = self.item("buffers", index)
        uri = buf.get("uri")
        length = int(buf.get("byteLength", 0))
        if uri is None:
            if not self.glb or index != 0 or self.bin_chunk is None:
                raise self.error(f"buffer {index} has no data (no uri and no GLB binary chunk)")
            data: bytes | memoryview = self.bin_chunk
        elif not isinstance(uri, str):
            raise self.error(f"buffer {index} has a non-text uri")
        else:
            data = read_uri(self.path, uri, max(length, 0), f"buffer {index}")
        if len(data) < length:
            raise self.error(f"buffer {index} is too short: {len(data)} bytes, byteLength says {length}")
        view = memoryview(data)[:length] if length else memoryview(data)
        self._buffers[index] = view
        return view


def _samples_text(values: np.ndarray) -> str:
    """Per-frame samples (a curve's channel) as the base64 of their float64 little-endian bytes, for ``extras``.

    Exact (NaN and inf included) and quick: three head channels of a
    10-minute take are 2.3 MB of text written in milliseconds, where JSON's
    decimal lists took 4.9 MB and 0.27 s to write (and as long to read).
    """
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f8").tobytes()).decode("ascii")


def _samples_of(value: Any) -> np.ndarray | None:
    """The samples :func:`_samples_text` wrote, or a JSON list of numbers (files written before it: null is NaN);
    None for anything else."""
    if isinstance(value, list):
        try:
            return np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return None
    if not isinstance(value, str):
        return None
    try:
        raw = base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        return None
    return np.frombuffer(raw, dtype="<f8").astype(np.float64) if len(raw) % 8 == 0 else None


def _parse_container(path: Path, data: bytes) -> tuple[dict[str, Any], memoryview | None, bool]:
    """(JSON document, binary chunk, is GLB) of a glTF file's bytes."""
    if not data:
        raise ReadError(f"{path}: empty file, not a glTF")
    if data[:4] == _GLB_MAGIC:
        if len(data) < 20:
            raise ReadError(f"{path}: truncated GLB file ({len(data)} bytes)")
        _, version, length = struct.unpack_from("<4sII", data)
        if version != 2:
            raise ReadError(f"{path}: GLB container version {version}; only glTF 2.0 is supported")
        if length > len(data):
            raise ReadError(f"{path}: truncated GLB file: header says {length} bytes, file has {len(data)}")
        view = memoryview(data)[:length]
        chunks: list[tuple[int, memoryview]] = []
        offset = 12
        while offset < length:
            if offset + 8 > length:
                raise ReadError(f"{path}: truncated GLB file: chunk header at byte {offset} cut off")
            clen, ctype = struct.unpack_from("<II", view, offset)
            if offset + 8 + clen > length:
                raise ReadError(f"{path}: truncated GLB file: chunk at byte {offset} needs {clen} bytes, "
                                f"{length - offset - 8} left")
            chunks.append((ctype, view[offset + 8 : offset + 8 + clen]))
            offset += 8 + clen
        if not chunks or chunks[0][0] != _CHUNK_JSON:
            raise ReadError(f"{path}: bad GLB file: the first chunk is not JSON")
        text = bytes(chunks[0][1]).rstrip(b"\0")
        binary = next((c for t, c in chunks[1:] if t == _CHUNK_BIN), None)
        glb = True
    else:
        if path.suffix.lower() == ".glb":
            raise ReadError(f"{path}: not a binary glTF file (starts with {bytes(data[:4])!r}, expected b'glTF')")
        text, binary, glb = data, None, False
    try:
        doc = parse_json(text)
    except UnicodeDecodeError:
        raise ReadError(f"{path}: not a glTF file (neither GLB nor UTF-8 JSON)") from None
    except json.JSONDecodeError as exc:
        where = "bad JSON chunk" if glb else "not a glTF file: invalid JSON"
        raise ReadError(f"{path}: {where} (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:
        raise ReadError(f"{path}: bad glTF JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ReadError(f"{path}: not a glTF file (the JSON is not an object)")
    return doc, binary, glb


@contextlib.contextmanager
def _malformed(path: Path) -> Iterator[None]:
    """Turn a structural surprise deep in a hand-edited file into one ReadError line."""
    try:
        yield
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError) as exc:
        raise ReadError(f"{path}: malformed glTF ({type(exc).__name__}: {exc})") from None


def _open(path: str | Path) -> _Source:
    """Read and check a glTF file: container, version and required extensions."""
    path = Path(path)
    data = read_file(path, "a glTF")
    doc, binary, glb = _parse_container(path, data)
    asset = doc.get("asset")
    version = asset.get("version") if isinstance(asset, dict) else None
    if version is None:
        raise ReadError(f"{path}: no asset.version: not a glTF 2.0 file")
    if str(version).split(".")[0] != "2":
        raise ReadError(f"{path}: glTF version {version}; only 2.0 is supported")
    required = doc.get("extensionsRequired") or []
    unsupported = [e for e in required if e not in _SUPPORTED_REQUIRED and not str(e).startswith(_RENDER_ONLY_PREFIXES)]
    if unsupported:
        what = "; ".join(f"{e} ({_COMPRESSION_HINT[e]})" if e in _COMPRESSION_HINT else str(e) for e in unsupported)
        raise ReadError(f"{path}: requires unsupported glTF extension {what}; re-export without it")
    return _Source(path, doc, binary, glb)


# ---------------------------------------------------------------------------
# accessors


def _view_array(src: _Source, bv_index: Any, offset: int, count: int, n: int, dtype: str, what: str) -> np.ndarray:
    """A zero-copy (count, n) view of a bufferView, honouring byteStride."""
    bv = src.item("bufferViews", bv_index)
    buf = src.buffer(int(bv.get("buffer", 0)))
    start = int(bv.get("byteOffset", 0))
    length = int(bv.get("byteLength", 0))
    if start + length > len(buf):
        raise src.error(f"bufferView {bv_index} runs past the end of buffer {bv.get('buffer', 0)} "
                        f"({start + length} > {len(buf)} bytes)")
    itemsize = np.dtype(dtype).itemsize
    element = itemsize * n
    stride = int(bv.get("byteStride") or element)
    if stride < element:  # a zero or short stride would let a few bytes stand for any count
        raise src.error(f"{what}: bufferView {bv_index} byteStride {stride} is narrower than its {element}-byte elements")
    need = offset + stride * (count - 1) + element if count else 0
    if offset < 0 or need > length:
        raise src.error(f"{what} needs {need} bytes of bufferView {bv_index}, which holds {length}")
    return np.ndarray((count, n), dtype=dtype, buffer=buf, offset=start + offset, strides=(stride, itemsize))


def _accessor(src: _Source, index: Any, what: str, *, integer: bool = False) -> np.ndarray:
    """Accessor ``index`` as a (count, n_components) array.

    Floats come back as stored (float32) or dequantised to float64 (normalized
    integers per the glTF formulas; plain integers as their values, the
    KHR_mesh_quantization case). ``integer=True`` returns int64 (indices).
    Sparse accessors start from zeros when they have no bufferView.
    """
    acc = src.item("accessors", index)
    what = f"accessor {index} ({what})"
    ctype = acc.get("componentType")
    if ctype not in COMPONENTS:
        raise src.error(f"{what} has unknown componentType {ctype}")
    if acc.get("type") not in N_COMPONENTS:
        raise src.error(f"{what} has unknown type {acc.get('type')!r}")
    dtype, divisor = COMPONENTS[ctype]
    n = N_COMPONENTS[acc["type"]]
    count = _backed_count(src, acc, what, n)
    if acc.get("bufferView") is None:
        out = np.zeros((count, n), dtype=dtype)
    else:
        out = _view_array(src, acc["bufferView"], int(acc.get("byteOffset", 0)), count, n, dtype, what)
    sparse = acc.get("sparse")
    if sparse:
        k = int(sparse.get("count", 0))
        ind, val = sparse.get("indices", {}), sparse.get("values", {})
        if ind.get("componentType") not in (5121, 5123, 5125):
            raise src.error(f"{what} has sparse indices of componentType {ind.get('componentType')}")
        idx = _view_array(src, ind.get("bufferView"), int(ind.get("byteOffset", 0)), k, 1,
                          COMPONENTS[ind["componentType"]][0], f"{what} sparse indices").ravel()
        vals = _view_array(src, val.get("bufferView"), int(val.get("byteOffset", 0)), k, n, dtype,
                           f"{what} sparse values")
        if k and int(idx.max()) >= count:
            raise src.error(f"{what} has sparse indices up to {int(idx.max())}, beyond its count {count}")
        out = np.array(out)
        out[idx.astype(np.int64)] = vals
    if integer:
        return np.asarray(out, dtype=np.int64)
    if ctype == 5126:
        return out
    values = out.astype(np.float64)
    if acc.get("normalized"):
        values /= divisor
        np.maximum(values, -1.0, out=values)
    return values


def _backed_count(src: _Source, acc: dict[str, Any], what: str, n: int) -> int:
    """An accessor's count, checked against the bytes that back it before anything is allocated.

    With a bufferView the view must hold ``count`` elements; without one
    (all zeros, or sparse) the accessor may not hold more values than the
    file's buffers hold bytes (a zero morph target matches a stored POSITION).
    """
    count = acc.get("count")
    if not isinstance(count, int) or isinstance(count, bool) or count < 0:
        raise src.error(f"{what} has a bad count {count!r}")
    if acc.get("bufferView") is not None:
        return count
    backing = sum(len(src.buffer(i)) for i in range(len(src.items("buffers"))))
    if count * n > max(backing, 4096):
        raise src.error(f"{what} claims {count} elements without a bufferView, more than the file's "
                        f"{backing} bytes of buffers can describe")
    return count


def _check_accessor_extent(src: _Source, index: Any, what: str) -> int:
    """The count of accessor ``index`` once its elements are known to fit the bytes behind it."""
    acc = src.item("accessors", index)
    what = f"accessor {index} ({what})"
    ctype, kind = acc.get("componentType"), acc.get("type")
    if ctype not in COMPONENTS or kind not in N_COMPONENTS:
        raise src.error(f"{what} has componentType {ctype} / type {kind!r}")
    n = N_COMPONENTS[kind]
    count = _backed_count(src, acc, what, n)
    if acc.get("bufferView") is not None:
        _view_array(src, acc["bufferView"], int(acc.get("byteOffset", 0)), count, n, COMPONENTS[ctype][0], what)
    return count
