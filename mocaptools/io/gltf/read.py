"""Reading a face rig from glTF: the scene graph, the face mesh among several, morph targets, annotations."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import ReadError
from ...rig import Rig
from ...untrusted import parse_json, read_file
from .container import MODES, _ANNOTATION_KEYS, _Source, _accessor, _check_accessor_extent, _malformed, _open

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
