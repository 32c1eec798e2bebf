"""A structural glTF validator for the tests: what mocaptools' reader relies on, checked on the files it writes.

It lived in ``mocaptools/io/gltf.py`` although only tests call it; it reads
the container with the reader's own helpers (:mod:`mocaptools.io.gltf.container`).
Khronos' validator (``tests/test_io_gltf.py``, when installed) is the
conformance check; this one runs everywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mocaptools.errors import ReadError
from mocaptools.io.gltf.container import COMPONENTS, N_COMPONENTS, _accessor, _open, _Source, _view_array
from mocaptools.io.gltf.read import _n_targets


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
