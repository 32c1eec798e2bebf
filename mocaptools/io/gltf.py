"""glTF 2.0 (``.glb`` / ``.gltf``): blendshape rigs as morph targets, curves as animations.

A face rig is a mesh whose primitives carry morph targets (POSITION deltas),
named in ``mesh.extras.targetNames`` (the convention Blender, three.js and
Babylon.js share). Weight curves travel as an animation channel with path
``weights``: the file then plays in Blender, Unreal, Unity or three.js.

Reading parses the container directly (GLB chunks, data URIs, external
``.bin``) and decodes accessors with :func:`numpy.frombuffer`-style views, so
a 7.5 MB ICT rig loads in tens of milliseconds and every malformed file gives
one line naming the problem. It handles what real exports contain: several
meshes (the face is the one whose targets move the most surface, or ``mesh=``), several
primitives, node transforms, interleaved/strided views, sparse accessors,
normalized integers and ``KHR_mesh_quantization``. Writing builds the
document with :mod:`pygltflib`'s schema classes.
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib

from ..curves import Curves
from ..errors import ReadError, WriteError
from ..rig import Rig
from . import Format, atomic_path
from ..untrusted import parse_json, read_file, read_uri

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


# ---------------------------------------------------------------------------
# nodes


def _quat_matrix(q: Any) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _local_matrix(node: dict[str, Any]) -> np.ndarray:
    """A node's local 4x4 transform: ``matrix`` (column-major) or T·R·S."""
    m = np.eye(4)
    if node.get("matrix") is not None:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    if node.get("scale") is not None:
        m[:3, :3] = np.diag(np.asarray(node["scale"], dtype=np.float64))
    if node.get("rotation") is not None:
        m[:3, :3] = _quat_matrix(node["rotation"]) @ m[:3, :3]
    if node.get("translation") is not None:
        m[:3, 3] = np.asarray(node["translation"], dtype=np.float64)
    return m


def _mesh_instance(src: _Source, mesh_index: int) -> tuple[int | None, np.ndarray]:
    """(node, world matrix) of the first node showing ``mesh_index``.

    Depth-first over the default scene in file order; a node outside every
    scene is used (with its parent chain) only when the scene has none.
    """
    nodes = src.items("nodes")
    parents: dict[int, int] = {}
    for i, node in enumerate(nodes):
        for c in node.get("children", []) if isinstance(node, dict) else []:
            parents.setdefault(c, i)
    scenes = src.items("scenes")
    scene_index = src.doc.get("scene", 0)
    if scenes and isinstance(scene_index, int) and 0 <= scene_index < len(scenes):
        roots = list(scenes[scene_index].get("nodes", []))
    else:
        roots = [i for i in range(len(nodes)) if i not in parents]
    seen: set[int] = set()
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        i, parent = stack.pop()
        if i in seen:
            continue
        seen.add(i)
        node = src.item("nodes", i)
        world = parent @ _local_matrix(node)
        if node.get("mesh") == mesh_index:
            return i, world
        stack.extend((c, world) for c in reversed(node.get("children", [])))
    for i, node in enumerate(nodes):
        if isinstance(node, dict) and node.get("mesh") == mesh_index:
            world, j, chain = _local_matrix(node), i, {i}
            while j in parents and parents[j] not in chain:
                j = parents[j]
                chain.add(j)
                world = _local_matrix(src.item("nodes", j)) @ world
            return i, world
    return None, np.eye(4)


# ---------------------------------------------------------------------------
# meshes


def _n_targets(mesh: dict[str, Any]) -> int:
    prims = mesh.get("primitives") or []
    return max((len(p.get("targets") or []) for p in prims if isinstance(p, dict)), default=0)


def _target_names(src: _Source, mesh_index: int) -> list[str]:
    """Names of a mesh's morph targets: ``mesh.extras.targetNames``, a primitive's, or ``target_<i>``."""
    mesh = src.item("meshes", mesh_index)
    n = _n_targets(mesh)
    candidates = [(mesh.get("extras") or {}).get("targetNames")]
    candidates += [(p.get("extras") or {}).get("targetNames") for p in mesh.get("primitives", [])]
    for names in candidates:
        if isinstance(names, list) and names:
            if len(names) != n:
                raise src.error(f"mesh {_mesh_label(mesh, mesh_index)} lists {len(names)} targetNames "
                                f"for {n} morph targets")
            names = [str(s) for s in names]
            dupes = sorted({s for s in names if names.count(s) > 1})
            if dupes:
                raise src.error(f"mesh {_mesh_label(mesh, mesh_index)} has duplicate target names {dupes}")
            return names
    return [f"target_{i}" for i in range(n)]


def _mesh_label(mesh: dict[str, Any], index: int) -> str:
    return repr(mesh["name"]) if mesh.get("name") else f"#{index}"


#: Mesh names that are never the face when their motion ties with another mesh's.
_ACCESSORY = ("eye", "teeth", "tooth", "tongue", "lash", "brow", "hair", "beard")


def _choose_mesh(src: _Source, name: str | None) -> int:
    """The face mesh: the one named ``name`` (or ``#index``), else the one whose targets move the most surface."""
    meshes = src.items("meshes")
    if not meshes:
        raise src.error("has no mesh: not a blendshape rig")
    counts = [_n_targets(m) if isinstance(m, dict) else 0 for m in meshes]
    if name is not None:
        node_meshes = {n.get("name"): n.get("mesh") for n in src.items("nodes") if isinstance(n, dict)}
        hits = [i for i, m in enumerate(meshes) if isinstance(m, dict) and m.get("name") == name]
        if not hits and isinstance(node_meshes.get(name), int):
            hits = [node_meshes[name]]
        if not hits and name.startswith("#") and name[1:].isdigit() and int(name[1:]) < len(meshes):
            hits = [int(name[1:])]
        if not hits:
            listing = ", ".join(f"{_mesh_label(m, i)} ({counts[i]} morph targets)" for i, m in enumerate(meshes))
            raise src.error(f"no mesh named {name!r} (meshes: {listing})")
        if counts[hits[0]] == 0:
            raise src.error(f"mesh {name!r} has no morph targets: not a blendshape rig")
        return hits[0]
    candidates = [i for i, c in enumerate(counts) if c]
    if not candidates:
        raise src.error("has no morph targets: not a blendshape rig")
    if len(candidates) == 1:
        return candidates[0]
    scores = {i: _moving_surface(src, i) for i in candidates}
    top = max(scores.values())
    tied = [i for i in candidates if scores[i] >= 0.99 * top]

    def rank(i: int) -> tuple:
        label = str(meshes[i].get("name") or "").lower()
        return (not any(a in label for a in _ACCESSORY), scores[i], -i)

    return max(tied, key=rank)


def _moving_surface(src: _Source, mesh_index: int) -> float:
    """How much surface a mesh's targets move: the sum over targets and vertices of the displacement (world units).

    Vertex count × motion: the face beats the eyes (few vertices, few
    targets move them) and the teeth (one or two targets move them); a mesh
    that cannot be read scores 0.
    """
    try:
        _, _, deltas = _geometry(src, mesh_index)
    except ReadError:
        return 0.0
    _, world = _mesh_instance(src, mesh_index)
    moved = deltas.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T
    return float(np.sqrt(np.einsum("pc,pc->p", moved, moved)).sum())


def _geometry(src: _Source, mesh_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (P, 3), triangles (T, 3) and deltas (L, P, 3) of a mesh, primitives concatenated.

    Primitives sharing the same POSITION and target accessors (one vertex
    buffer, several materials) share their vertices instead of duplicating them.
    """
    mesh = src.item("meshes", mesh_index)
    label = _mesh_label(mesh, mesh_index)
    prims = mesh.get("primitives") or []
    n_targets = _n_targets(mesh)
    groups: dict[tuple, int] = {}
    layout: list[tuple[dict[str, Any], int]] = []
    for j, prim in enumerate(prims):
        mode = prim.get("mode", 4)
        if mode != 4:
            raise src.error(f"mesh {label} primitive {j} has mode {mode} ({MODES.get(mode, 'unknown')}); "
                            "only TRIANGLES (4) are supported")
        attributes = prim.get("attributes") or {}
        if "POSITION" not in attributes:
            raise src.error(f"mesh {label} primitive {j} has no POSITION attribute")
        targets = prim.get("targets") or []
        if len(targets) != n_targets:
            raise src.error(f"mesh {label} primitive {j} has {len(targets)} morph targets, "
                            f"another has {n_targets}")
        for k, t in enumerate(targets):
            if not isinstance(t, dict) or "POSITION" not in t:
                raise src.error(f"mesh {label} morph target {k} has no POSITION deltas")
        key = (attributes["POSITION"], tuple(t["POSITION"] for t in targets))
        groups.setdefault(key, len(groups))
        layout.append((prim, groups[key]))
    sizes = [_check_accessor_extent(src, key[0], f"mesh {label} POSITION") for key in groups]
    for (_, target_ids) in groups:
        for k, t_id in enumerate(target_ids):
            _check_accessor_extent(src, t_id, f"mesh {label} target {k} POSITION")
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    P = int(offsets[-1])
    positions = np.empty((P, 3), dtype=np.float64)
    deltas = np.empty((n_targets, P, 3), dtype=np.float32)
    for (pos_id, target_ids), g in groups.items():
        a, b = offsets[g], offsets[g + 1]
        positions[a:b] = _vec3(src, pos_id, f"mesh {label} POSITION", b - a)
        for k, t_id in enumerate(target_ids):
            deltas[k, a:b] = _vec3(src, t_id, f"mesh {label} target {k} POSITION", b - a)
    triangles = []
    for prim, g in layout:
        n = sizes[g]
        if prim.get("indices") is None:
            if n % 3:
                raise src.error(f"mesh {label}: {n} non-indexed vertices is not a whole number of triangles")
            ids = np.arange(n, dtype=np.int64)
        else:
            ids = _accessor(src, prim["indices"], f"mesh {label} indices", integer=True).ravel()
            if ids.size % 3:
                raise src.error(f"mesh {label}: {ids.size} indices is not a whole number of triangles")
            if ids.size and (ids.max() >= n or ids.min() < 0):
                raise src.error(f"mesh {label} has triangle indices up to {int(ids.max())} for {n} vertices")
        triangles.append(ids.reshape(-1, 3) + offsets[g])
    tri = np.concatenate(triangles) if triangles else np.empty((0, 3), dtype=np.int64)
    return positions, tri, deltas


def _vec3(src: _Source, index: Any, what: str, count: int) -> np.ndarray:
    values = _accessor(src, index, what)
    if values.shape != (count, 3):
        raise src.error(f"accessor {index} ({what}) is {values.shape[0]}×{values.shape[1]}, expected {count}×3")
    return values


# ---------------------------------------------------------------------------
# landmarks and regions


def _id_list(src_name: str, key: str, value: Any, n_vertices: int) -> np.ndarray:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ReadError(f"{src_name}: {key} is not a list of vertex ids")
    ids = np.asarray(value, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_vertices):
        raise ReadError(f"{src_name}: {key} has vertex ids outside [0, {n_vertices})")
    return ids


def _annotations(where: str, extras: Mapping[str, Any], n_vertices: int,
                 dropped: list[str] | None = None) -> tuple[dict, dict]:
    """Landmark sets and regions from a glTF ``extras`` object or a sidecar JSON.

    ``landmarks: {name: ids}``, ``regions: {name: ids}``, and ICT's
    ``<region>_vertices: [start, stop)`` half-open ranges. With a ``dropped``
    list, sets whose ids do not fit ``n_vertices`` are skipped and named
    there instead of raising (top-level extras of a multi-mesh file may
    describe another mesh than the one read).
    """
    landmarks: dict[str, np.ndarray] = {}
    regions: dict[str, np.ndarray] = {}
    entries: list[tuple[dict, str, str, Any]] = []
    for kind, out in (("landmarks", landmarks), ("regions", regions)):
        sets = extras.get(kind)
        if sets is None:
            continue
        if not isinstance(sets, dict):
            raise ReadError(f"{where}: extras.{kind} must map names to vertex ids")
        entries += [(out, str(name), f"{kind}[{name!r}]", ids) for name, ids in sets.items()]
    for key, value in extras.items():
        if key.endswith("_vertices") and isinstance(value, list):
            name = key[: -len("_vertices")]
            if len(value) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
                start, stop = value
                if not 0 <= start <= stop:
                    raise ReadError(f"{where}: {key} [{start}, {stop}) is not a half-open vertex range")
                value = list(range(start, stop))
            entries.append((regions, name, key, value))
    for out, name, key, ids in entries:
        try:
            out.setdefault(name, _id_list(where, key, ids, n_vertices))
        except ReadError:
            if dropped is None:
                raise
            dropped.append(key)
    return landmarks, regions


def _sidecar(path: Path, n_vertices: int) -> tuple[dict, dict]:
    """Landmarks from a JSON file ``{"multipie68": [...]}`` (or ``{"landmarks": {...}, "regions": {...}}``)."""
    try:
        data = parse_json(read_file(path, "a landmark file"))
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, nesting and overflow
        raise ReadError(f"{path}: not a landmark JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise ReadError(f"{path}: a landmark file must be a JSON object {{name: [vertex ids]}}")
    if isinstance(data.get("landmarks"), dict) or isinstance(data.get("regions"), dict):
        return _annotations(str(path), data, n_vertices)
    sets = {k: v for k, v in data.items() if isinstance(v, list)}
    return _annotations(str(path), {"landmarks": sets}, n_vertices)


def _json_safe(value: Any) -> Any:
    """``value`` if JSON can carry it exactly (numbers finite), else None."""
    if isinstance(value, (str, bool)) or value is None:
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":  # one vectorised pass: NaN/inf become None
            return np.where(np.isfinite(value), value, None).tolist() if not np.isfinite(value).all() else value.tolist()
        return _json_safe(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    return str(value)


# ---------------------------------------------------------------------------
# rig reader


def read_rig(path: str | Path, *, mesh: str | None = None, landmarks: str | Path | None = None) -> Rig:
    """Read a blendshape rig from a ``.glb``/``.gltf`` file.

    Parameters
    ----------
    path : path of the glTF file.
    mesh : str, optional
        Name of the face mesh (or of its node, or ``#index``). Default: the
        mesh whose targets move the most surface (vertex count × motion; a
        real avatar also has teeth, eyes, a tongue sharing the targets), a
        tie never going to an eye, teeth or tongue mesh.
    landmarks : path, optional
        Sidecar JSON ``{"multipie68": [vertex ids]}``. Default:
        ``<stem>.landmarks.json`` next to the file when it exists. Its sets
        override those in the file's ``extras``.

    Positions are taken to world space with the node's world matrix (the
    deltas with its linear part), as Blender and three.js show them.
    """
    src = _open(path)
    with _malformed(src.path):
        return _read_rig(src, mesh, landmarks)


def _read_rig(src: _Source, mesh: str | None, landmarks: str | Path | None) -> Rig:
    path = src.path
    mi = _choose_mesh(src, mesh)
    mesh_obj = src.item("meshes", mi)
    names = _target_names(src, mi)
    positions, triangles, deltas = _geometry(src, mi)
    node, world = _mesh_instance(src, mi)
    if node is not None and src.item("nodes", node).get("skin") is not None:
        world = np.eye(4)  # a skinned mesh ignores its node's transform; its bind pose is as stored
    if not np.array_equal(world, np.eye(4)):
        A, t = world[:3, :3], world[:3, 3]
        positions = positions @ A.T + t
        deltas = (deltas.reshape(-1, 3).astype(np.float64) @ A.T).astype(np.float32).reshape(deltas.shape)
        if np.linalg.det(A) < 0:
            triangles = triangles[:, [0, 2, 1]]
    extras = src.doc.get("extras") if isinstance(src.doc.get("extras"), dict) else {}
    mesh_extras = {k: v for k, v in (mesh_obj.get("extras") or {}).items() if k != "targetNames"}
    n = positions.shape[0]
    dropped: list[str] = []
    lm, rg = _annotations(str(path), extras, n, dropped if len(src.items("meshes")) > 1 else None)
    lm2, rg2 = _annotations(str(path), mesh_extras, n)
    lm.update(lm2)
    rg.update(rg2)
    sidecar = Path(landmarks) if landmarks is not None else path.with_name(f"{path.stem}.landmarks.json")
    used_sidecar = None
    if landmarks is not None or sidecar.is_file():
        lm3, rg3 = _sidecar(sidecar, n)
        lm.update(lm3)
        rg.update(rg3)
        used_sidecar = str(sidecar)
    kept = {k: _json_safe(v) for k, v in extras.items() if k not in _ANNOTATION_KEYS and not k.endswith("_vertices")}
    node_name = src.item("nodes", node).get("name") if node is not None else None
    name = str(extras.get("actor") or mesh_obj.get("name") or node_name or path.stem)
    meta: dict[str, Any] = {
        "source": str(path),
        "format": "gltf",
        "mesh": mesh_obj.get("name") or f"#{mi}",
        "mesh_index": mi,
        "node": node_name,
        "extras": kept,
        "generator": (src.doc.get("asset") or {}).get("generator"),
    }
    for key in ("actor", "units"):
        if key in kept:
            meta[key] = kept[key]
    if not np.array_equal(world, np.eye(4)):
        meta["world_matrix"] = world.tolist()
    if used_sidecar:
        meta["landmarks_file"] = used_sidecar
    if dropped:
        meta["dropped_sets"] = dropped
    return Rig(positions, triangles, deltas, names, lm, rg, name, meta)


# ---------------------------------------------------------------------------
# writer


class _Blob:
    """The binary buffer being written: 4-byte aligned bufferViews and their accessors."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[pygltflib.BufferView] = []
        self.accessors: list[pygltflib.Accessor] = []

    def add(self, array: np.ndarray, kind: str, *, target: int | None = None, bounds: bool = True) -> int:
        """Append ``array`` (float32 or uint32, 1-D or (n, k)) as a new accessor; return its index."""
        data = np.ascontiguousarray(array)
        raw = data.tobytes()
        self.views.append(pygltflib.BufferView(buffer=0, byteOffset=self.size, byteLength=len(raw), target=target))
        self.raw(raw)
        ctype = pygltflib.FLOAT if data.dtype == np.float32 else pygltflib.UNSIGNED_INT
        count = data.shape[0] if kind != "SCALAR" else data.size
        acc = pygltflib.Accessor(bufferView=len(self.views) - 1, byteOffset=0, componentType=ctype,
                                 count=int(count), type=kind)
        if bounds and data.size:
            flat = data.reshape(count, -1)
            acc.min = [v.item() for v in flat.min(0)]
            acc.max = [v.item() for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def raw(self, data: bytes) -> None:
        """Append bytes (padded to 4) that a bufferView will point at."""
        self.parts.append(data)
        pad = -len(data) % 4
        if pad:
            self.parts.append(b"\0" * pad)
        self.size += len(data) + pad

    def data(self) -> bytes:
        return b"".join(self.parts)


def _rig_document(rig: Rig, blob: _Blob) -> pygltflib.GLTF2:
    """The glTF document of a rig: one node, one mesh, one morph target per shape."""
    if rig.n_triangles == 0:
        raise WriteError(f"rig {rig.name!r} has no triangles: glTF needs a triangle mesh")
    pos = blob.add(rig.neutral.astype(np.float32), "VEC3", target=_ARRAY_BUFFER)
    ind = blob.add(rig.triangles.astype(np.uint32).ravel(), "SCALAR", target=_ELEMENT_ARRAY_BUFFER, bounds=False)
    targets = [{"POSITION": blob.add(rig.deltas[k], "VEC3", target=_ARRAY_BUFFER)} for k in range(rig.n_shapes)]
    prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=pos), indices=ind,
                               mode=pygltflib.TRIANGLES, targets=targets or None)
    mesh = pygltflib.Mesh(name="face", primitives=[prim], weights=[0.0] * rig.n_shapes or None,
                          extras={"targetNames": list(rig.shape_names)})
    return pygltflib.GLTF2(
        asset=pygltflib.Asset(version="2.0", generator="mocaptools"),
        scene=0,
        scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(name=rig.name or "face", mesh=0)],
        meshes=[mesh],
        accessors=blob.accessors,
        bufferViews=blob.views,
    )


def _rig_extras(rig: Rig) -> dict[str, Any]:
    """Top-level extras: provenance carried over, the rig's name, landmarks and regions as lists."""
    carried = rig.meta.get("extras")
    carried = _json_safe(carried) if isinstance(carried, Mapping) else {}
    extras = {k: v for k, v in carried.items() if k not in _ANNOTATION_KEYS and not k.endswith("_vertices")}
    extras.setdefault("units", "metres")
    if rig.name:
        extras["actor"] = rig.name
    else:
        extras.pop("actor", None)
    extras["landmarks"] = {k: v.tolist() for k, v in rig.landmarks.items()}
    extras["regions"] = {k: v.tolist() for k, v in rig.regions.items()}
    return extras


def _save(gltf: pygltflib.GLTF2, blob: _Blob, extras: dict[str, Any], path: Path,
          animation_extras: dict[str, Any] | None = None, inputs: tuple = ()) -> Path:
    """Write a document and its buffer as ``.glb`` (binary) or ``.gltf`` (JSON, data-URI buffer)."""
    gltf.buffers = [pygltflib.Buffer(byteLength=blob.size)]
    doc = json.loads(gltf.to_json())
    doc["extras"] = extras
    if animation_extras is not None:
        doc["animations"][0]["extras"] = animation_extras
    return _write_document(doc, blob, path, inputs)


def _write_document(doc: dict[str, Any], blob: _Blob, path: Path, inputs: tuple = ()) -> Path:
    """Write a JSON document whose one buffer is ``blob``: ``.glb`` (binary), or ``.gltf`` with a data URI."""
    binary = path.suffix.lower() != ".gltf"
    buffer: dict[str, Any] = {"byteLength": blob.size}
    if not binary:
        buffer["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob.data()).decode("ascii")
    doc["buffers"] = [buffer]
    try:
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode("utf-8")
    except ValueError as exc:
        raise WriteError(f"{path}: cannot encode the glTF JSON ({exc})") from None
    with atomic_path(path, inputs=inputs) as tmp:
        with open(tmp, "wb") as f:
            if binary:
                text += b" " * (-len(text) % 4)
                total = 12 + 8 + len(text) + (8 + blob.size if blob.size else 0)
                f.write(struct.pack("<4sII", _GLB_MAGIC, 2, total))
                f.write(struct.pack("<II", len(text), _CHUNK_JSON))
                f.write(text)
                if blob.size:
                    f.write(struct.pack("<II", blob.size, _CHUNK_BIN))
                    for part in blob.parts:
                        f.write(part)
            else:
                f.write(text)
    return path


def write_rig(rig: Rig, path: str | Path) -> Path:
    """Write a rig as glTF 2.0: ``.glb`` (binary) or ``.gltf`` (JSON with an embedded buffer).

    One mesh with float32 POSITION, uint32 indices, one float32 morph target
    per shape (named in ``mesh.extras.targetNames``, default weights 0), and
    landmarks/regions in the top-level ``extras``.
    """
    path = Path(path)
    blob = _Blob()
    gltf = _rig_document(rig, blob)
    source = rig.meta.get("source")
    return _save(gltf, blob, _rig_extras(rig), path, inputs=(source,) if source else ())


# ---------------------------------------------------------------------------
# curves


def write_curves(curves: Curves, path: str | Path, *, rig: Rig | None = None,
                 mapping: Mapping[str, Any] | None = None) -> Path:
    """Write weight curves as a glTF animation of the rig's morph-target weights.

    The rig is written too (the file must play in Blender), with one
    animation ``"weights"``, LINEAR, keys at ``i / fps``. A rig read from a
    glTF file comes back whole: a copy of that file (every node, mesh, skin,
    material, texture, extension) with the animation driving every mesh
    that carries the solved shape names (see :func:`_write_onto`); any other
    rig is written as one mesh with one channel. fps, timecode, the Live Link channels and the original shape
    names ride in the animation's ``extras`` so CSV → glTF → CSV loses nothing.
    """
    path = Path(path)
    if rig is None:
        raise WriteError(f"{path}: writing curves to glTF needs the rig they animate (pass --rig)")
    if curves.n_frames == 0:
        raise WriteError(f"{path}: no frames to write")
    source = str(curves.meta.get("source", "curves"))
    conformed = curves.conform(rig.shape_names, mapping, source=source)
    anim_extras: dict[str, Any] = {"fps": curves.fps, "frames": curves.n_frames}
    if curves.shape_names != rig.shape_names:
        anim_extras["source_shape_names"] = list(curves.shape_names)
    if curves.timecode is not None:
        anim_extras["timecode"] = [str(t) for t in curves.timecode]
    if curves.channels:
        anim_extras["channels"] = {k: _json_safe(v) for k, v in curves.channels.items()}
    meta = {k: v for k, v in _json_safe(curves.meta).items() if k not in ("unmatched_shapes", "undriven_shapes")}
    if meta:
        anim_extras["meta"] = meta
    inputs = tuple(p for p in (curves.meta.get("source"), rig.meta.get("source")) if p)
    own = _rig_source(rig)
    if own is not None:
        return _write_onto(own, rig, conformed, path, anim_extras, inputs)
    blob = _Blob()
    gltf = _rig_document(rig, blob)
    times = (np.arange(curves.n_frames) / curves.fps).astype(np.float32)
    t_in = blob.add(times, "SCALAR")
    t_out = blob.add(conformed.weights.astype(np.float32).ravel(), "SCALAR")
    gltf.animations = [pygltflib.Animation(
        name="weights",
        samplers=[pygltflib.AnimationSampler(input=t_in, output=t_out, interpolation="LINEAR")],
        channels=[pygltflib.AnimationChannel(
            sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights"))],
    )]
    return _save(gltf, blob, _rig_extras(rig), path, anim_extras, inputs)


# ---------------------------------------------------------------------------
# writing onto a copy of the rig's own file (the whole avatar comes back)

_IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
                ".ktx2": "image/ktx2"}


def _image_bytes(src: _Source, index: int, uri: str) -> tuple[bytes, str]:
    """(bytes, MIME type) of an image given by a data URI or a file inside the glTF's folder."""
    if uri.startswith("data:"):
        header, _, payload = uri.partition(",")
        try:
            raw = base64.b64decode(payload, validate=True) if header.endswith(";base64") else unquote_to_bytes(payload)
        except (binascii.Error, ValueError) as exc:
            raise src.error(f"image {index} has a bad data URI ({exc})") from None
        return raw, header[5:].split(";")[0] or "image/png"
    folder = src.path.parent.resolve()
    file = (folder / unquote(uri)).resolve()
    if folder not in file.parents:
        raise src.error(f"image {index} uri {uri!r} points outside the glTF's folder")
    try:
        raw = file.read_bytes()
    except OSError:
        raise src.error(f"image {index} file {uri!r} not found next to the glTF") from None
    return raw, _IMAGE_TYPES.get(file.suffix.lower(), "image/png")


def _copy_document(src: _Source) -> tuple[dict[str, Any], _Blob]:
    """A deep copy of the document with every buffer and image folded into one blob (its buffer 0).

    Nodes, meshes, skins, materials, textures, extensions and extras are
    kept as they are; :func:`_append_accessor` adds data.
    """
    doc = json.loads(json.dumps(src.doc))
    blob = _Blob()
    offsets = []
    for i in range(len(src.items("buffers"))):
        offsets.append(blob.size)
        blob.raw(bytes(src.buffer(i)))
    views = doc.setdefault("bufferViews", [])
    for bv in views:
        bv["byteOffset"] = offsets[int(bv.get("buffer", 0))] + int(bv.get("byteOffset", 0))
        bv["buffer"] = 0
    for i, image in enumerate(doc.get("images") or []):
        if isinstance(image, dict) and isinstance(image.get("uri"), str):
            raw, mime = _image_bytes(src, i, image.pop("uri"))
            views.append({"buffer": 0, "byteOffset": blob.size, "byteLength": len(raw)})
            blob.raw(raw)
            image["bufferView"] = len(views) - 1
            image.setdefault("mimeType", mime)
    doc.setdefault("accessors", [])
    return doc, blob


def _append_accessor(doc: dict[str, Any], blob: _Blob, array: np.ndarray, kind: str, *, bounds: bool = False) -> int:
    """Append a float32 array as a new bufferView + accessor of ``doc``; return the accessor index."""
    data = np.ascontiguousarray(array, dtype=np.float32)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": blob.size, "byteLength": data.nbytes})
    blob.raw(data.tobytes())
    count = data.size if kind == "SCALAR" else data.shape[0]
    acc: dict[str, Any] = {"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": int(count),
                           "type": kind}
    if bounds and data.size:
        flat = data.reshape(count, -1)
        acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
    doc["accessors"].append(acc)
    return len(doc["accessors"]) - 1


def _rig_source(rig: Rig) -> _Source | None:
    """The glTF file a rig was read from, when it still holds the rig's mesh (else None)."""
    source, mi = rig.meta.get("source"), rig.meta.get("mesh_index")
    if rig.meta.get("format") != "gltf" or not source or not isinstance(mi, int) or not Path(source).is_file():
        return None
    try:
        src = _open(source)
        with _malformed(src.path):
            if mi < len(src.items("meshes")) and _target_names(src, mi) == list(rig.shape_names):
                return src
    except ReadError:
        return None
    return None


def _head_joint(src: _Source, node: int | None) -> int | None:
    """The joint named like a head in the skin of ``node`` (None when not skinned or none is)."""
    if node is None or src.item("nodes", node).get("skin") is None:
        return None
    joints = src.item("skins", src.item("nodes", node)["skin"]).get("joints") or []
    names = {j: str(src.item("nodes", j).get("name") or "").lower() for j in joints}
    exact = [j for j, n in names.items() if n == "head" or n.endswith((":head", "_head", " head", ".head"))]
    return exact[0] if exact else None


def _head_rotations(src: _Source, joint: int, channels: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Joint rotations (n, 4) xyzw: its rest rotation turned by the solved head yaw/pitch/roll."""
    from scipy.spatial.transform import Rotation

    try:
        angles = np.stack([np.asarray(channels[k], dtype=np.float64) for k in ("HeadYaw", "HeadPitch", "HeadRoll")], 1)
    except KeyError:
        return None
    rest = Rotation.from_quat(src.item("nodes", joint).get("rotation") or [0.0, 0.0, 0.0, 1.0])
    return (rest * Rotation.from_euler("YXZ", np.nan_to_num(angles))).as_quat()


def _write_onto(src: _Source, rig: Rig, conformed: Curves, path: Path, anim_extras: dict[str, Any],
                inputs: tuple) -> Path:
    """The rig's own file with one more animation: weights of every mesh carrying the solved names.

    The face mesh gets the curves as they are; every other mesh with morph
    targets (eyes, teeth, tongue) gets them through the name normaliser,
    targets no curve drives staying at 0; a mesh none of whose targets is
    driven is left still. When the face is skinned to a joint named like a
    head and the curves carry ``HeadYaw``/``HeadPitch``/``HeadRoll``, that
    joint turns with them. Earlier animations of the same morph weights are
    replaced (they would fight this one in a player).
    """
    from ..names import shape_matrix

    face = int(rig.meta["mesh_index"])
    doc, blob = _copy_document(src)
    times = np.arange(conformed.n_frames, dtype=np.float64) / conformed.fps
    t_in = _append_accessor(doc, blob, times, "SCALAR", bounds=True)
    order = [face] + [i for i in range(len(src.items("meshes"))) if i != face]
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []
    nodes = src.items("nodes")
    for mi in order:
        shown = [j for j, n in enumerate(nodes) if isinstance(n, dict) and n.get("mesh") == mi]
        if not shown or not _n_targets(src.item("meshes", mi)):
            continue
        names = _target_names(src, mi)
        if mi == face:
            W = conformed.weights
        else:
            M, _, _ = shape_matrix(conformed.shape_names, names)
            if not M.any():
                continue
            W = conformed.weights @ M
        out = _append_accessor(doc, blob, W.ravel(), "SCALAR")
        samplers.append({"input": t_in, "output": out, "interpolation": "LINEAR"})
        channels += [{"sampler": len(samplers) - 1, "target": {"node": j, "path": "weights"}} for j in shown]
    face_node, _ = _mesh_instance(src, face)
    joint = _head_joint(src, face_node)
    rotations = _head_rotations(src, joint, conformed.channels) if joint is not None else None
    if rotations is not None:
        samplers.append({"input": t_in, "output": _append_accessor(doc, blob, rotations, "VEC4"),
                         "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": joint, "path": "rotation"}})
        anim_extras["head_joint"] = src.item("nodes", joint).get("name")
    animated = {c["target"]["node"] for c in channels if c["target"]["path"] == "weights"}
    kept = [a for a in doc.get("animations") or []
            if not any((c.get("target") or {}).get("path") == "weights" and (c.get("target") or {}).get("node") in animated
                       for c in a.get("channels") or [])]
    anim_extras["node"] = face_node
    doc["animations"] = [{"name": "weights", "samplers": samplers, "channels": channels, "extras": anim_extras}] + kept
    return _write_document(doc, blob, path, inputs)


def write_annotated_rig(rig: Rig, path: str | Path) -> Path:
    """Write ``rig`` with its landmarks and regions; onto a copy of its own glTF file when it has one.

    The sets go into the face mesh's ``extras`` (they index its vertices, so
    the other meshes of an avatar cannot misread them); everything else in
    the file is kept. A rig not read from glTF is written by :func:`write_rig`.
    """
    path = Path(path)
    src = _rig_source(rig)
    if src is None:
        return write_rig(rig, path)
    doc, blob = _copy_document(src)
    mesh = doc["meshes"][int(rig.meta["mesh_index"])]
    extras = mesh.setdefault("extras", {})
    extras["landmarks"] = {k: v.tolist() for k, v in rig.landmarks.items()}
    extras["regions"] = {k: v.tolist() for k, v in rig.regions.items()}
    if rig.meta.get("landmarks_transferred"):
        extras["landmarks_transferred"] = _json_safe(rig.meta["landmarks_transferred"])
    return _write_document(doc, blob, path, (src.path,))


def _weights_channel(src: _Source, animation: str | None) -> tuple[int, dict, dict]:
    """(animation index, channel, sampler) of the morph-weight channel to read."""
    anims = src.items("animations")
    if not anims:
        raise src.error("has no animation (expected a morph-target 'weights' channel)")
    order = list(range(len(anims)))
    if animation is not None:
        order = [i for i in order if isinstance(anims[i], dict) and anims[i].get("name") == animation]
        if not order:
            names = [a.get("name") or f"#{i}" for i, a in enumerate(anims) if isinstance(a, dict)]
            raise src.error(f"no animation named {animation!r} (animations: {', '.join(map(str, names))})")
    for i in order:
        anim = src.item("animations", i)
        best = None
        face = (anim.get("extras") or {}).get("node") if isinstance(anim.get("extras"), dict) else None
        for ch in anim.get("channels", []):
            target = ch.get("target") or {}
            if target.get("path") != "weights" or target.get("node") is None:
                continue
            mesh = src.item("nodes", target["node"]).get("mesh")
            n = _n_targets(src.item("meshes", mesh)) if mesh is not None else 0
            n = math.inf if n and target["node"] == face else n  # the face node written by mocaptools
            if n and (best is None or n > best[0]):
                best = (n, ch)
        if best is not None:
            samplers = anim.get("samplers") or []
            s = best[1].get("sampler")
            if not isinstance(s, int) or not 0 <= s < len(samplers):
                raise src.error(f"animation {i} channel refers to a missing sampler {s}")
            return i, best[1], samplers[s]
    raise src.error("has no animation with a morph-target 'weights' channel")


def _fps_from_times(times: np.ndarray) -> float:
    """Frame rate from key times (float32 in the file).

    Each key spacing, divided by the median spacing, counts the frames it
    spans (so dropped frames do not bias the rate); a least-squares line
    through all keys gives the period. The result snaps to the closest
    common rate (integer, NTSC n·1000/1001 or its 29.97-style rounding) that
    the float32 noise of the times cannot tell apart, else it is rounded to 1e-6.
    """
    gaps = np.diff(times)
    step = float(np.median(gaps))
    if step <= 0 or np.any(gaps <= 0):
        raise ReadError("key times do not increase")
    frames = np.concatenate([[0.0], np.cumsum(np.maximum(np.round(gaps / step), 1.0))])
    slope = float(np.polyfit(frames, times, 1)[0]) if len(times) > 2 else float(gaps[0])
    fps = 1.0 / slope
    noise = np.finfo(np.float32).eps * float(np.abs(times).max())
    tol = fps * max(1e-7, 6 * noise * math.sqrt(12 / len(times)) / (frames[-1] * slope))
    ntsc = round(fps * 1.001) / 1.001
    candidates = [c for c in (round(fps), ntsc, round(ntsc, 2), round(ntsc, 3)) if c > 0 and abs(c - fps) <= tol]
    if candidates:
        return float(round(min(candidates, key=lambda c: abs(c - fps)), 6))
    return round(fps, 6)


def _resample(times: np.ndarray, values: np.ndarray, grid: np.ndarray, interpolation: str,
              tangents: tuple[np.ndarray, np.ndarray] | None, tol: float) -> np.ndarray:
    """Sample keyed values (N, L) at ``grid`` with the sampler's interpolation.

    A grid time within ``tol`` (the float32 noise) of a key counts as that key.
    """
    k = np.clip(np.searchsorted(times, grid + tol, side="right") - 1, 0, len(times) - 1)
    if interpolation == "STEP" or len(times) == 1:
        return values[k]
    k = np.minimum(k, len(times) - 2)
    dt = times[k + 1] - times[k]
    u = np.clip((grid - times[k]) / dt, 0.0, 1.0)[:, None]
    if interpolation == "CUBICSPLINE" and tangents is not None:
        a_in, b_out = tangents
        u2, u3 = u * u, u * u * u
        return ((2 * u3 - 3 * u2 + 1) * values[k] + (u3 - 2 * u2 + u) * dt[:, None] * b_out[k]
                + (-2 * u3 + 3 * u2) * values[k + 1] + (u3 - u2) * dt[:, None] * a_in[k + 1])
    return values[k] * (1 - u) + values[k + 1] * u


def read_curves(path: str | Path, *, animation: str | None = None) -> Curves:
    """Read morph-target weight curves from a glTF animation.

    Takes the first animation (or the one named ``animation``) with a
    ``weights`` channel; shape names come from the animated mesh's
    targetNames, fps from the animation's extras or the key spacing. Keys
    not on a regular grid are resampled at that rate with the sampler's
    interpolation (LINEAR, STEP, CUBICSPLINE).
    """
    src = _open(path)
    with _malformed(src.path):
        return _read_curves(src, animation)


def _read_curves(src: _Source, animation: str | None) -> Curves:
    path = src.path
    index, channel, sampler = _weights_channel(src, animation)
    anim = src.item("animations", index)
    node = channel["target"]["node"]
    mesh_index = src.item("nodes", node).get("mesh")
    names = _target_names(src, mesh_index)
    L = len(names)
    times = _accessor(src, sampler.get("input"), "animation input").astype(np.float64).ravel()
    values = _accessor(src, sampler.get("output"), "animation output").astype(np.float64).ravel()
    interpolation = sampler.get("interpolation", "LINEAR")
    if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
        raise src.error(f"animation {index} has unknown interpolation {interpolation!r}")
    N = times.size
    if N == 0:
        raise src.error(f"animation {index} has no keys")
    per_key = 3 * L if interpolation == "CUBICSPLINE" else L
    if values.size != N * per_key:
        raise src.error(f"animation {index} has {values.size} weight values for {N} keys × {L} targets"
                        + (" × 3 (CUBICSPLINE)" if interpolation == "CUBICSPLINE" else ""))
    tangents = None
    if interpolation == "CUBICSPLINE":
        cubic = values.reshape(N, 3, L)
        W, tangents = cubic[:, 1], (cubic[:, 0], cubic[:, 2])
    else:
        W = values.reshape(N, L)
    if N > 1 and np.any(np.diff(times) <= 0):
        raise src.error(f"animation {index} key times do not increase")
    extras = anim.get("extras") if isinstance(anim.get("extras"), dict) else {}
    fps = extras.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
        if N < 2:
            raise src.error(f"animation {index} has a single key and no fps in its extras: frame rate unknown")
        try:
            fps = _fps_from_times(times)
        except ReadError as exc:
            raise src.error(str(exc)) from None
    fps = float(fps)
    t0 = float(times[0])
    n_frames = int(round((times[-1] - t0) * fps)) + 1
    grid = t0 + np.arange(n_frames) / fps
    tol = max(1e-3 / fps, 8 * np.finfo(np.float32).eps * max(1.0, abs(float(times[-1]))))
    regular = n_frames == N and np.all(np.abs(times - grid) <= tol)
    meta: dict[str, Any] = dict(extras.get("meta") or {})
    if "source" in meta:
        meta["derived_from"] = meta.pop("source")
    meta.update({"source": str(path), "format": "gltf", "animation": anim.get("name") or f"#{index}",
                 "mesh": src.item("meshes", mesh_index).get("name") or f"#{mesh_index}",
                 "interpolation": interpolation})
    if t0:
        meta["start_time"] = t0
    if extras.get("source_shape_names"):
        meta["source_shape_names"] = list(extras["source_shape_names"])
    timecode = extras.get("timecode")
    channels = {k: np.asarray(v, dtype=np.float64) for k, v in (extras.get("channels") or {}).items()
                if isinstance(v, list)}
    if not regular:
        W = _resample(times, W, grid, interpolation, tangents, tol)
        meta["resampled_from_keys"] = N
        timecode, channels = None, {}
    if not isinstance(timecode, list) or len(timecode) != W.shape[0]:
        timecode = None
    channels = {k: v for k, v in channels.items() if v.shape == (W.shape[0],)}
    return Curves(W, names, fps, [str(t) for t in timecode] if timecode else None, channels, meta)


# ---------------------------------------------------------------------------
# validator


def validate(path: str | Path) -> list[str]:
    """Structural problems of a glTF file (empty list when none are found).

    Checks what a reader relies on: the version, that every bufferView fits
    its buffer (4-byte aligned in a GLB) and every accessor its bufferView,
    accessor offsets aligned to the component size, POSITION min/max present
    and holding the values, index ranges, and animation samplers (input
    min/max, output count = keys × targets for weights).
    """
    path = Path(path)
    try:
        src = _open(path)
    except ReadError as exc:
        return [str(exc)]
    problems: list[str] = []
    doc = src.doc

    def checked(fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except ReadError as exc:
            problems.append(str(exc).removeprefix(f"{path}: "))
        except (TypeError, ValueError, KeyError, AttributeError, IndexError) as exc:
            problems.append(f"malformed structure ({type(exc).__name__}: {exc})")
        return None

    def check_item(check: Any, kind: str, i: int) -> None:
        check(src, i, src.item(kind, i), problems)

    if str((doc.get("asset") or {}).get("version")) != "2.0":
        problems.append(f"asset.version is {(doc.get('asset') or {}).get('version')!r}, expected '2.0'")
    for i in range(len(checked(src.items, "buffers") or [])):
        checked(src.buffer, i)
    checks = [(_check_view, "bufferViews"), (_check_accessor, "accessors"), (_check_mesh, "meshes"),
              (_check_animation, "animations"), (_check_node, "nodes")]
    for check, kind in checks:
        for i in range(len(checked(src.items, kind) or [])):
            checked(check_item, check, kind, i)
    return problems


def _check_node(src: _Source, i: int, node: dict, problems: list[str]) -> None:
    n_meshes, n_nodes = len(src.items("meshes")), len(src.items("nodes"))
    if node.get("mesh") is not None and not 0 <= node["mesh"] < n_meshes:
        problems.append(f"nodes[{i}] refers to a missing mesh {node['mesh']}")
    for c in node.get("children", []):
        if not 0 <= c < n_nodes:
            problems.append(f"nodes[{i}] has a missing child {c}")


def _check_view(src: _Source, i: int, bv: dict, problems: list[str]) -> None:
    b = bv.get("buffer")
    buffers = src.items("buffers")
    if not isinstance(b, int) or not 0 <= b < len(buffers):
        problems.append(f"bufferViews[{i}] refers to a missing buffer {b}")
        return
    start, length = int(bv.get("byteOffset", 0)), int(bv.get("byteLength", 0))
    if start + length > int(buffers[b].get("byteLength", 0)):
        problems.append(f"bufferViews[{i}] (bytes {start}..{start + length}) runs past buffer {b} "
                        f"({buffers[b].get('byteLength', 0)} bytes)")
    if src.glb and start % 4:
        problems.append(f"bufferViews[{i}] byteOffset {start} is not 4-byte aligned")
    stride = bv.get("byteStride")
    if stride is not None and (stride % 4 or not 4 <= stride <= 252):
        problems.append(f"bufferViews[{i}] byteStride {stride} is not a multiple of 4 in [4, 252]")


def _check_accessor(src: _Source, i: int, acc: dict, problems: list[str]) -> None:
    ctype, kind = acc.get("componentType"), acc.get("type")
    if ctype not in COMPONENTS or kind not in N_COMPONENTS:
        problems.append(f"accessors[{i}] has componentType {ctype} / type {kind!r}")
        return
    size = np.dtype(COMPONENTS[ctype][0]).itemsize
    n = N_COMPONENTS[kind]
    for bound in ("min", "max"):
        if bound in acc and len(acc[bound]) != n:
            problems.append(f"accessors[{i}] {bound} has {len(acc[bound])} values for type {kind}")
    if acc.get("count", 0) < 1:
        problems.append(f"accessors[{i}] count {acc.get('count')} is below 1")
    if acc.get("bufferView") is not None:
        bv = src.item("bufferViews", acc["bufferView"])
        off = int(acc.get("byteOffset", 0))
        if off % size or (off + int(bv.get("byteOffset", 0))) % size:
            problems.append(f"accessors[{i}] byteOffset {off} (+ bufferView {bv.get('byteOffset', 0)}) "
                            f"is not a multiple of its component size {size}")
        stride = bv.get("byteStride")
        if stride is not None and stride < size * n:
            problems.append(f"accessors[{i}] elements ({size * n} bytes) are wider than byteStride {stride}")
    elif acc.get("byteOffset"):
        problems.append(f"accessors[{i}] has a byteOffset but no bufferView")
    _accessor(src, i, "check")
    sparse = acc.get("sparse")
    if sparse:
        ind = sparse["indices"]
        idx = _view_array(src, ind["bufferView"], int(ind.get("byteOffset", 0)), int(sparse["count"]), 1,
                          COMPONENTS[ind["componentType"]][0], f"accessors[{i}] sparse indices").ravel()
        if idx.size > 1 and np.any(np.diff(idx.astype(np.int64)) <= 0):
            problems.append(f"accessors[{i}] sparse indices are not strictly increasing")


def _within_bounds(src: _Source, index: int, what: str, problems: list[str]) -> None:
    acc = src.item("accessors", index)
    if not acc.get("min") or not acc.get("max"):
        problems.append(f"accessors[{index}] ({what}) has no min/max (required for POSITION)")
        return
    # min/max are in the stored component type, also for normalized integers
    raw = acc.get("componentType") != 5126
    values = _accessor(src, index, what, integer=raw).astype(np.float64)
    lo, hi = np.asarray(acc["min"], dtype=np.float64), np.asarray(acc["max"], dtype=np.float64)
    tol = 1e-6 * max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
    if values.size and (np.any(values < lo - tol) or np.any(values > hi + tol)):
        problems.append(f"accessors[{index}] ({what}) has values outside its min/max "
                        f"({values.min(0).tolist()}..{values.max(0).tolist()} vs {lo.tolist()}..{hi.tolist()})")


def _check_mesh(src: _Source, mi: int, mesh: dict, problems: list[str]) -> None:
    n_targets = _n_targets(mesh)
    for j, prim in enumerate(mesh.get("primitives") or []):
        where = f"meshes[{mi}].primitives[{j}]"
        pos = (prim.get("attributes") or {}).get("POSITION")
        if pos is None:
            problems.append(f"{where} has no POSITION")
            continue
        _within_bounds(src, pos, f"{where} POSITION", problems)
        n_vertices = int(src.item("accessors", pos).get("count", 0))
        targets = prim.get("targets") or []
        if len(targets) != n_targets:
            problems.append(f"{where} has {len(targets)} targets, another primitive has {n_targets}")
        for k, t in enumerate(targets):
            if "POSITION" in t:
                _within_bounds(src, t["POSITION"], f"{where} target {k} POSITION", problems)
        if prim.get("indices") is not None:
            acc = src.item("accessors", prim["indices"])
            if acc.get("componentType") not in (5121, 5123, 5125) or acc.get("type") != "SCALAR":
                problems.append(f"{where} indices are not unsigned integer scalars")
            ids = _accessor(src, prim["indices"], f"{where} indices", integer=True)
            if ids.size and ids.max() >= n_vertices:
                problems.append(f"{where} indices reach {int(ids.max())} for {n_vertices} vertices")
            if prim.get("mode", 4) == 4 and ids.size % 3:
                problems.append(f"{where} has {ids.size} indices, not a multiple of 3")
    if mesh.get("weights") is not None and len(mesh["weights"]) != n_targets:
        problems.append(f"meshes[{mi}] has {len(mesh['weights'])} default weights for {n_targets} targets")
    names = (mesh.get("extras") or {}).get("targetNames")
    if names is not None and len(names) != n_targets:
        problems.append(f"meshes[{mi}] has {len(names)} targetNames for {n_targets} targets")


def _check_animation(src: _Source, ai: int, anim: dict, problems: list[str]) -> None:
    samplers = anim.get("samplers") or []
    for si, s in enumerate(samplers):
        acc = src.item("accessors", s.get("input"))
        if not acc.get("min") or not acc.get("max"):
            problems.append(f"animations[{ai}].samplers[{si}] input accessor {s.get('input')} has no min/max")
        times = _accessor(src, s.get("input"), "animation input").ravel()
        if times.size > 1 and np.any(np.diff(times) <= 0):
            problems.append(f"animations[{ai}].samplers[{si}] input times do not strictly increase")
    for ci, ch in enumerate(anim.get("channels") or []):
        s = ch.get("sampler")
        if not isinstance(s, int) or not 0 <= s < len(samplers):
            problems.append(f"animations[{ai}].channels[{ci}] refers to a missing sampler {s}")
            continue
        target = ch.get("target") or {}
        if target.get("path") != "weights" or target.get("node") is None:
            continue
        mesh = src.item("nodes", target["node"]).get("mesh")
        if mesh is None:
            problems.append(f"animations[{ai}].channels[{ci}] animates weights of node {target['node']}, "
                            "which has no mesh")
            continue
        n_targets = _n_targets(src.item("meshes", mesh))
        factor = 3 if samplers[s].get("interpolation") == "CUBICSPLINE" else 1
        n_in = int(src.item("accessors", samplers[s].get("input")).get("count", 0))
        n_out = int(src.item("accessors", samplers[s].get("output")).get("count", 0))
        if n_out != n_in * n_targets * factor:
            problems.append(f"animations[{ai}].channels[{ci}] output has {n_out} values, expected "
                            f"{n_in} keys × {n_targets} targets" + (" × 3" if factor == 3 else "")
                            + f" = {n_in * n_targets * factor}")


FORMAT = Format(
    "gltf",
    (".glb", ".gltf"),
    readers={"rig": read_rig, "curves": read_curves},
    writers={"rig": write_rig, "curves": write_curves},
)
