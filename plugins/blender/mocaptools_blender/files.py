"""Reading mocaptools files inside Blender, in pure Python (no numpy 2, no mocaptools).

Blender ships its own Python and numpy 1.x, so the add-on cannot import
mocaptools. The two files it reads are simple enough to parse here:

* a curves glTF (``mocaptools curves convert X.csv X.glb --rig RIG.glb``): only
  the JSON part is needed (fps and frame count ride in the animation's
  ``extras``, shape names in ``mesh.extras.targetNames``); Blender's own glTF
  importer reads the binary data;
* a placement template / layout JSON (``mocaptools template`` or
  ``Layout.save``): markers given by triangle + barycentric coordinates on the
  rig, optionally with their neutral positions in millimetres.

Coordinates in both files are the rig's: metres (mm in the template), y up,
the face looking towards +z. Blender is z up; :func:`to_blender` converts the
way Blender's glTF importer does, so template positions land on a face that
was imported from the rig's glTF.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

LAYOUT_FORMAT = "mocaptools.layout"
LAYOUT_VERSION = 1
_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A


class AddonError(ValueError):
    """A file the add-on cannot use; the message is one line naming the file."""


# ---------------------------------------------------------------------------
# glTF


def read_gltf_json(path: str | Path) -> dict[str, Any]:
    """The JSON document of a ``.glb`` or ``.gltf`` file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AddonError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if data[:4] == _GLB_MAGIC:
        if len(data) < 20:
            raise AddonError(f"{path}: truncated GLB file ({len(data)} bytes)")
        _, version, _ = struct.unpack_from("<4sII", data)
        clen, ctype = struct.unpack_from("<II", data, 12)
        if version != 2 or ctype != _CHUNK_JSON or 20 + clen > len(data):
            raise AddonError(f"{path}: not a glTF 2.0 binary file (bad GLB header)")
        text = data[20 : 20 + clen].rstrip(b"\0 ")
    else:
        text = data
    try:
        doc = json.loads(text.decode("utf-8-sig"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AddonError(f"{path}: not a glTF file ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
        raise AddonError(f"{path}: not a glTF file (no 'asset' object)")
    return doc


@dataclass
class CurvesInfo:
    """What the add-on needs to know about a curves glTF before importing it."""

    path: Path
    fps: float | None
    frames: int
    shape_names: list[str]
    animation: str
    node: str


def curves_info(path: str | Path) -> CurvesInfo:
    """fps, frame count and shape names of the morph-weight animation in a glTF file."""
    path = Path(path)
    doc = read_gltf_json(path)
    nodes = doc.get("nodes") or []
    for ai, anim in enumerate(doc.get("animations") or []):
        samplers = anim.get("samplers") or []
        for ch in anim.get("channels") or []:
            target = ch.get("target") or {}
            node = target.get("node")
            sampler = ch.get("sampler")
            if target.get("path") != "weights" or not isinstance(node, int) or not 0 <= node < len(nodes):
                continue
            if not isinstance(sampler, int) or not 0 <= sampler < len(samplers):
                raise AddonError(f"{path}: animation {ai} refers to a missing sampler {sampler}")
            accessors = doc.get("accessors") or []
            inp = samplers[sampler].get("input")
            if not isinstance(inp, int) or not 0 <= inp < len(accessors):
                raise AddonError(f"{path}: animation {ai} has a missing input accessor {inp}")
            extras = anim.get("extras") if isinstance(anim.get("extras"), dict) else {}
            frames = int(extras.get("frames", accessors[inp].get("count", 0)))
            fps = extras.get("fps")
            if fps is not None and (not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0):
                raise AddonError(f"{path}: animation extras give a bad fps {fps!r}")
            mesh_index = nodes[node].get("mesh")
            meshes = doc.get("meshes") or []
            mesh = meshes[mesh_index] if isinstance(mesh_index, int) and 0 <= mesh_index < len(meshes) else {}
            names = (mesh.get("extras") or {}).get("targetNames") or []
            return CurvesInfo(path, float(fps) if fps is not None else None, frames, [str(n) for n in names],
                              str(anim.get("name") or f"#{ai}"), str(nodes[node].get("name") or f"#{node}"))
    raise AddonError(f"{path}: no animation of morph-target weights (not a curves glTF)")


def scene_rate(fps: float) -> tuple[int, float]:
    """Blender's (render.fps, render.fps_base) for a frame rate: 29.97 → (30, 1.001)."""
    if not math.isfinite(fps) or fps <= 0:
        raise AddonError(f"bad frame rate {fps!r}")
    whole = max(1, int(round(fps)))
    return whole, whole / fps


# ---------------------------------------------------------------------------
# templates and layouts


@dataclass
class TemplateMarker:
    """One marker: where it sits on the rig and, when the file says, its neutral position (metres)."""

    name: str
    triangle: int
    bary: tuple[float, float, float]
    vertex: int | None = None
    mirror: str | None = None
    role: str = "expression"
    position: tuple[float, float, float] | None = None

    @property
    def corner(self) -> int | None:
        """The triangle corner a one-hot barycentric marker sits on (None otherwise)."""
        hot = [i for i, b in enumerate(self.bary) if abs(b - 1.0) <= 1e-9]
        rest = [b for i, b in enumerate(self.bary) if i not in hot]
        return hot[0] if len(hot) == 1 and all(abs(b) <= 1e-9 for b in rest) else None


@dataclass
class Template:
    """A layout or placement template read from JSON."""

    path: Path
    name: str
    markers: list[TemplateMarker] = field(default_factory=list)

    @property
    def has_positions(self) -> bool:
        return bool(self.markers) and all(m.position is not None for m in self.markers)


def find_template_file(path: str | Path) -> Path:
    """The layout JSON of a template folder (or ``path`` itself when it is a file)."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise AddonError(f"{path}: no such file or folder")
    found = []
    for candidate in sorted(path.glob("*.json")):
        try:
            data = json.loads(candidate.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(data, dict) and str(data.get("format", "")).startswith(LAYOUT_FORMAT) and "markers" in data:
            found.append(candidate)
    if not found:
        raise AddonError(f"{path}: no mocaptools layout JSON in this folder")
    positioned = [f for f in found if _mentions_positions(f)]
    return (positioned or found)[0]


def _mentions_positions(path: Path) -> bool:
    text = path.read_text(encoding="utf-8")
    return '"position_mm"' in text or '"positions_mm"' in text


def load_template(path: str | Path) -> Template:
    """Read a layout / template JSON (a file, or a folder holding one)."""
    path = find_template_file(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AddonError(f"{path}: not a JSON layout file ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or not str(data.get("format", "")).startswith(LAYOUT_FORMAT):
        raise AddonError(f"{path}: not a mocaptools layout file (no \"format\": \"{LAYOUT_FORMAT}\")")
    if int(data.get("version", 0)) > LAYOUT_VERSION:
        raise AddonError(f"{path}: layout format version {data.get('version')} is newer than this add-on reads "
                         f"({LAYOUT_VERSION})")
    entries = data.get("markers")
    if not isinstance(entries, list) or not entries:
        raise AddonError(f"{path}: the layout has no markers")
    table = _position_table(path, data.get("positions_mm"), len(entries))
    markers = []
    for i, m in enumerate(entries):
        try:
            name = str(m["name"])
            bary = tuple(float(b) for b in m["bary"])
            if len(bary) != 3 or abs(sum(bary) - 1.0) > 1e-6:
                raise ValueError(f"barycentric coordinates {list(bary)} do not sum to 1")
            position = _position(m, table.get(name, table.get(i)))
            markers.append(TemplateMarker(
                name, int(m["triangle"]), bary,  # type: ignore[arg-type]
                None if m.get("vertex") is None else int(m["vertex"]),
                m.get("mirror"), str(m.get("role", "expression")), position,
            ))
        except (KeyError, TypeError, ValueError) as exc:
            raise AddonError(f"{path}: bad marker entry {i} ({type(exc).__name__}: {exc})") from None
    names = [m.name for m in markers]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise AddonError(f"{path}: duplicate marker names {dup}")
    return Template(path, str(data.get("name") or path.stem), markers)


def _position_table(path: Path, value: Any, n: int) -> dict[Any, Any]:
    """Top-level ``positions_mm``: a {name: [x, y, z]} map or a list in marker order."""
    if value is None:
        return {}
    if isinstance(value, dict):
        return dict(value)
    if isinstance(value, list) and len(value) == n:
        return dict(enumerate(value))
    raise AddonError(f"{path}: 'positions_mm' must map marker names to [x, y, z] or list one per marker")


def _position(marker: dict[str, Any], fallback_mm: Any) -> tuple[float, float, float] | None:
    """A marker's neutral position in metres from ``position_mm`` / ``position_m`` (or the top-level table)."""
    if marker.get("position_m") is not None:
        scale, value = 1.0, marker["position_m"]
    elif marker.get("position_mm") is not None:
        scale, value = 1e-3, marker["position_mm"]
    elif fallback_mm is not None:
        scale, value = 1e-3, fallback_mm
    else:
        return None
    xyz = tuple(float(v) * scale for v in value)
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise ValueError(f"position {value!r} is not three finite numbers")
    return xyz  # type: ignore[return-value]


def to_blender(p: tuple[float, float, float]) -> tuple[float, float, float]:
    """Rig / glTF coordinates (y up) → Blender's (z up), as Blender's glTF importer converts them."""
    x, y, z = p
    return (x, -z, y)
