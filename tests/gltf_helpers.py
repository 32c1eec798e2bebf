"""Build glTF files by hand for the glTF reader tests (pygltflib document, raw container).

The reader must cope with files other tools write, so these helpers do not
use mocaptools' writer: they lay out buffers, strides, sparse accessors and
quantised components explicitly, and can corrupt a file on purpose.
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib

from mocaptools.rig import Rig

CTYPE = {np.dtype("int8"): 5120, np.dtype("uint8"): 5121, np.dtype("int16"): 5122,
         np.dtype("uint16"): 5123, np.dtype("uint32"): 5125, np.dtype("float32"): 5126}
KIND = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}


def grid_rig(seed: int = 0, n_shapes: int = 3, name: str = "tiny") -> Rig:
    """A 3×3 vertex grid (8 triangles) with random deltas: the smallest useful face."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-0.05, 0.05, 3), np.linspace(-0.05, 0.05, 3))
    neutral = np.stack([x.ravel(), y.ravel(), 0.01 * rng.standard_normal(9)], axis=1)
    tris = []
    for r in range(2):
        for c in range(2):
            a, b, d, e = 3 * r + c, 3 * r + c + 1, 3 * (r + 1) + c, 3 * (r + 1) + c + 1
            tris += [(a, b, e), (a, e, d)]
    deltas = 0.005 * rng.standard_normal((n_shapes, 9, 3))
    names = [f"shape{k}_L" if k % 2 else f"shape{k}" for k in range(n_shapes)]
    return Rig(neutral, np.array(tris), deltas, names, {"corners": [0, 2, 6, 8]}, {"top": [6, 7, 8]}, name,
               {"source": "generated"})


class Builder:
    """A glTF document under construction plus its binary buffer."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="tests"))

    def view(self, data: bytes, *, stride: int | None = None) -> int:
        """Append bytes (4-byte aligned) as a bufferView; return its index."""
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.gltf.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob),
                                                          byteLength=len(data), byteStride=stride))
        self.blob += data
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, *, normalized: bool = False, bounds: bool = False,
                 view: int | None = None, offset: int = 0, count: int | None = None) -> int:
        """An accessor over ``array`` (its own bufferView unless ``view`` is given)."""
        array = np.asarray(array)
        if array.ndim == 1:
            array = array[:, None]
        if view is None:
            view = self.view(np.ascontiguousarray(array).tobytes())
        acc = pygltflib.Accessor(bufferView=view, byteOffset=offset, componentType=CTYPE[array.dtype],
                                 normalized=normalized or None, count=count or array.shape[0],
                                 type=KIND[array.shape[1]])
        if bounds:  # in the stored component type, also when normalized (glTF 2.0.1 §3.6.2.5)
            acc.min, acc.max = array.min(0).tolist(), array.max(0).tolist()
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def sparse(self, count: int, indices: np.ndarray, values: np.ndarray, *, normalized: bool = False,
               bounds: tuple[list[float], list[float]] | None = None, base: np.ndarray | None = None) -> int:
        """A sparse VEC3 accessor: ``values`` at ``indices`` over zeros (no bufferView) or over ``base``.

        A ``base`` is stored 12 bytes into its bufferView (accessor byteOffset 12).
        """
        iv = self.view(np.ascontiguousarray(indices).tobytes())
        vv = self.view(np.ascontiguousarray(values).tobytes())
        acc = pygltflib.Accessor(
            componentType=CTYPE[values.dtype], normalized=normalized or None, count=count, type="VEC3",
            sparse=pygltflib.Sparse(
                count=len(indices),
                indices=pygltflib.AccessorSparseIndices(bufferView=iv, componentType=CTYPE[indices.dtype]),
                values=pygltflib.AccessorSparseValues(bufferView=vv),
            ),
        )
        acc.bufferView = acc.byteOffset = None
        if base is not None:
            acc.bufferView = self.view(b"\xff" * 12 + np.ascontiguousarray(base, dtype=values.dtype).tobytes())
            acc.byteOffset = 12
        if bounds:
            acc.min, acc.max = bounds
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def document(self, *, data_uri: bool = False) -> dict[str, Any]:
        buffer = pygltflib.Buffer(byteLength=len(self.blob))
        if data_uri:
            buffer.uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(self.blob)).decode()
        self.gltf.buffers = [buffer]
        return json.loads(self.gltf.to_json())

    def save(self, path: Path, *, patch: Callable[[dict], None] | None = None) -> Path:
        """Write ``.glb`` or ``.gltf`` (data-URI buffer); ``patch`` may edit the JSON first."""
        path = Path(path)
        doc = self.document(data_uri=path.suffix == ".gltf")
        if patch is not None:
            patch(doc)
        if path.suffix == ".gltf":
            path.write_text(json.dumps(doc))
        else:
            path.write_bytes(glb_bytes(doc, bytes(self.blob)))
        return path


def glb_bytes(doc: dict[str, Any], blob: bytes) -> bytes:
    """A GLB container around a JSON document and a binary chunk."""
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob = blob + b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if blob:
        body += struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def read_glb(path: Path) -> tuple[dict[str, Any], bytes]:
    """(JSON document, binary chunk) of a GLB file."""
    data = Path(path).read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    blob = data[28 + jlen :] if len(data) > 20 + jlen else b""
    return doc, blob


def patch_glb(path: Path, patch: Callable[[dict], None], out: Path | None = None) -> Path:
    """Rewrite a GLB's JSON with ``patch`` (to corrupt or vary a file on purpose)."""
    doc, blob = read_glb(path)
    patch(doc)
    out = Path(out or path)
    out.write_bytes(glb_bytes(doc, blob))
    return out


def quaternion(axis: tuple[float, float, float], degrees: float) -> list[float]:
    """Unit quaternion [x, y, z, w] of a rotation about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a /= np.linalg.norm(a)
    h = np.radians(degrees) / 2
    return [*(a * np.sin(h)).tolist(), float(np.cos(h))]


#: Node transforms of :func:`avatar`: a parent with non-uniform scale, children with their own.
PARENT_TRS = {"translation": [0.1, -0.2, 0.3], "rotation": quaternion((1, 2, 3), 40), "scale": [1.5, 0.5, 2.0]}
TEETH_TRS = {"translation": [0.0, -0.03, 0.02], "rotation": quaternion((1, 0, 0), 10), "scale": [1.0, 1.0, 1.0]}
FACE_TRS = {"translation": [0.01, 0.02, -0.03], "rotation": quaternion((0, 1, 0), -25), "scale": [1.0, 1.0, 1.0]}
#: Extent of the quantised face: node scale that turns normalized shorts into metres.
QUANT_EXTENT = 0.08
FACE_NAMES = ["jawOpen", "smile_L", "smile_R"]


def trs_matrix(trs: dict[str, list[float]]) -> np.ndarray:
    """T·R·S as a 4×4 matrix, written independently of the reader (scipy's quaternions)."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(trs["rotation"]).as_matrix() @ np.diag(trs["scale"])
    m[:3, 3] = trs["translation"]
    return m


def avatar(path: Path, *, quantized: bool = False, seed: int = 1) -> dict[str, Any]:
    """A two-mesh avatar: "teeth" (1 target) then "face" (3 sparse targets, 2 primitives).

    Scene: parent node (TRS) → [teeth node (TRS), face node (matrix), a second
    face instance]. The face's first primitive is indexed and interleaved; the
    second is non-indexed. ``quantized``: face positions and target values are
    normalized int16 (KHR_mesh_quantization) with the face node scaled by
    :data:`QUANT_EXTENT`. Returns the local (dequantised, pre-node) geometry
    and the node matrices the test needs to predict world coordinates.
    """
    rng = np.random.default_rng(seed)
    b = Builder()
    # teeth: 3 vertices, dense float target, names in the primitive's extras
    teeth_pos = rng.uniform(-0.02, 0.02, (3, 3)).astype(np.float32)
    teeth_delta = rng.uniform(-0.003, 0.003, (3, 3)).astype(np.float32)
    t_pos = b.accessor(teeth_pos, bounds=True)
    t_ind = b.accessor(np.array([0, 1, 2], dtype=np.uint16))
    t_tgt = b.accessor(teeth_delta, bounds=True)
    teeth = pygltflib.Mesh(name="teeth", primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=t_pos), indices=t_ind, targets=[{"POSITION": t_tgt}],
        extras={"targetNames": ["teethOpen"]})])
    # face: primitive A (5 vertices, 3 triangles, indexed), primitive B (3 vertices, non-indexed)
    sizes = (5, 3)
    local_pos, local_deltas, prims = [], [], []
    for j, n in enumerate(sizes):
        if quantized:
            raw = rng.integers(-32767, 32768, (n, 3)).astype(np.int16)
            raw[0, 0] = -32768  # the spec's clamp: max(c / 32767, -1)
            pos = np.maximum(raw / 32767.0, -1.0)
            packed = np.zeros((n, 4), dtype=np.int16)
            packed[:, :3] = raw
            view = b.view(packed.tobytes(), stride=8)
            p_acc = b.accessor(raw, normalized=True, view=view, bounds=True)
            attributes = pygltflib.Attributes(POSITION=p_acc)
        else:
            pos = rng.uniform(-0.05, 0.05, (n, 3)).astype(np.float32)
            normals = np.tile(np.array([0, 0, 1], dtype=np.float32), (n, 1))
            view = b.view(np.hstack([pos, normals]).tobytes(), stride=24)
            p_acc = b.accessor(pos, bounds=True, view=view)
            n_acc = b.accessor(normals, view=view, offset=12)
            attributes = pygltflib.Attributes(POSITION=p_acc, NORMAL=n_acc)
        dense = np.zeros((3, n, 3))
        dense_raw = np.zeros((3, n, 3), dtype=np.int16 if quantized else np.float32)
        targets = []
        for k in range(3):
            idx = np.array([k % n, (k + 1) % n], dtype=np.uint8)
            idx.sort()
            if quantized:
                vals_raw = rng.integers(-400, 400, (2, 3)).astype(np.int16)
                vals = vals_raw / 32767.0
                acc = b.sparse(n, idx, vals_raw, normalized=True)
            else:
                vals_raw = rng.uniform(-0.004, 0.004, (2, 3)).astype(np.float32)
                vals = vals_raw.astype(np.float64)
                acc = b.sparse(n, idx, vals_raw)
            dense[k, idx] = vals
            dense_raw[k, idx] = vals_raw
            b.gltf.accessors[acc].min = dense_raw[k].min(0).tolist()
            b.gltf.accessors[acc].max = dense_raw[k].max(0).tolist()
            targets.append({"POSITION": acc})
        indices = b.accessor(np.array([0, 1, 2, 0, 2, 3, 0, 3, 4], dtype=np.uint16)) if j == 0 else None
        prims.append(pygltflib.Primitive(attributes=attributes, indices=indices, targets=targets))
        local_pos.append(np.asarray(pos, dtype=np.float64))
        local_deltas.append(dense)
    face = pygltflib.Mesh(name="face", primitives=prims, weights=[0.0] * 3, extras={"targetNames": FACE_NAMES})
    face_trs = dict(FACE_TRS, scale=[QUANT_EXTENT] * 3) if quantized else FACE_TRS
    face_matrix = trs_matrix(face_trs)
    b.gltf.meshes = [teeth, face]
    b.gltf.nodes = [
        pygltflib.Node(name="avatar", children=[1, 2, 3], **PARENT_TRS),
        pygltflib.Node(name="teeth_node", mesh=0, **TEETH_TRS),
        pygltflib.Node(name="face_node", mesh=1, matrix=face_matrix.T.ravel().tolist()),
        pygltflib.Node(name="face_copy", mesh=1, translation=[1.0, 0.0, 0.0]),
        pygltflib.Node(name="camera_rig"),
    ]
    b.gltf.scenes = [pygltflib.Scene(nodes=[4, 0])]
    b.gltf.scene = 0
    if quantized:
        b.gltf.extensionsUsed = ["KHR_mesh_quantization"]
        b.gltf.extensionsRequired = ["KHR_mesh_quantization"]
    b.gltf.extras = {"landmarks": {"corners": [0, 4, 7]}, "face_vertices": [0, 5], "actor": "avatar_test"}
    b.save(path)
    return {
        "face_positions": np.concatenate(local_pos),
        "face_deltas": np.concatenate(local_deltas, axis=1),
        "face_triangles": np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [5, 6, 7]]),
        "face_world": trs_matrix(PARENT_TRS) @ face_matrix,
        "teeth_positions": teeth_pos.astype(np.float64),
        "teeth_deltas": teeth_delta[None].astype(np.float64),
        "teeth_world": trs_matrix(PARENT_TRS) @ trs_matrix(TEETH_TRS),
    }


def static_mesh(path: Path, *, mode: int = 4, target: dict | None = None, **doc_changes: Any) -> Path:
    """One triangle, no morph targets (or one ``target`` dict), for the error tests."""
    b = Builder()
    pos = b.accessor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32), bounds=True)
    prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=pos), mode=mode)
    if target is not None:
        normal = b.accessor(np.zeros((3, 3), dtype=np.float32))
        prim.targets = [{k: (normal if v == "accessor" else v) for k, v in target.items()}]
    b.gltf.meshes = [pygltflib.Mesh(name="static", primitives=[prim])]
    b.gltf.nodes = [pygltflib.Node(mesh=0)]
    b.gltf.scenes = [pygltflib.Scene(nodes=[0])]

    def patch(doc: dict) -> None:
        doc.update(doc_changes)

    return b.save(path, patch=patch)
