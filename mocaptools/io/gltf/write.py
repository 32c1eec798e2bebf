"""Writing glTF: rigs as morph targets, curves as weight animations, curves written onto the rig's own document."""

from __future__ import annotations

import base64
import binascii
import json
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import unquote, unquote_to_bytes

import numpy as np
import pygltflib

from ...curves import Curves
from ...errors import ReadError, WriteError
from ...rig import Rig
from ...files import atomic_path
from .container import _ANNOTATION_KEYS, _ARRAY_BUFFER, _CHUNK_BIN, _CHUNK_JSON, _ELEMENT_ARRAY_BUFFER, _GLB_MAGIC, _Source, _malformed, _open, _samples_text
from .read import _json_safe, _mesh_instance, _n_targets, _target_names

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
    names ride in the animation's ``extras`` so CSV → glTF → CSV loses nothing (the channels as base64 of
    their float64 bytes: exact, and quick for long takes).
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
        anim_extras["channels"] = {k: _samples_text(v) for k, v in curves.channels.items()}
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
    from ...names import shape_matrix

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
