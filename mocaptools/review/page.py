"""The review page: one self-contained HTML file (viewer code, glTF and markers embedded; no network when viewed).

The template (``template.html``), the viewer (``viewer.js``, a module) and
the decoder of the embedded data (``decode.js``, run while the page is
parsed) are package data; three.js is vendored in ``vendor/three`` (see its README). Modules go
in as ``data:`` URLs behind an import map; binary data (the glb, lighter
(:func:`viewer_glb`), and the markers as int16 steps) base64-encoded in
non-executed script elements, decoded while the page is parsed.
"""

from __future__ import annotations

import base64
import html
import json
import re
import struct
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import WriteError
from .data import Review

THREE_VERSION = "0.182.0"
#: Import-map name → (vendored file, relative imports in it pointed at import-map names).
MODULES: dict[str, tuple[str, dict[str, str]]] = {
    "three/core": ("three.core.min.js", {}),
    "three": ("three.module.min.js", {'"./three.core.min.js"': '"three/core"'}),
    "three/addons/utils/BufferGeometryUtils.js": ("BufferGeometryUtils.js", {}),
    "three/addons/loaders/GLTFLoader.js": ("GLTFLoader.js",
                                           {"'../utils/BufferGeometryUtils.js'": "'three/addons/utils/BufferGeometryUtils.js'"}),
    "three/addons/controls/OrbitControls.js": ("OrbitControls.js", {}),
}


def _resource(*parts: str) -> str:
    return files("mocaptools.review").joinpath(*parts).read_text(encoding="utf-8")


def _module_source(file: str, rewrites: dict[str, str]) -> str:
    text = _resource("vendor", "three", file)
    for old, new in rewrites.items():
        if old not in text:
            raise WriteError(f"vendored {file}: expected import {old} not found (three.js {THREE_VERSION} files changed?)")
        text = text.replace(old, new)
    return text


def _data_url(text: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(text.encode("utf-8")).decode("ascii")


def import_map() -> str:
    """The import map of the vendored three.js modules, as ``data:`` URLs."""
    imports = {name: _data_url(_module_source(f, rw)) for name, (f, rw) in MODULES.items()}
    return json.dumps({"imports": imports})


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")


def _json_script(value: Any) -> str:
    """JSON safe inside a script element (no ``</script``, no HTML comment openers)."""
    text = json.dumps(value, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _finite_or_none(x: np.ndarray) -> list[float | None]:
    out: list[float | None] = np.round(x.astype(np.float64), 4).tolist()
    for i in np.flatnonzero(~np.isfinite(x)).tolist():
        out[i] = None
    return out


#: Marker positions are stored as int16 steps of this many metres (10 µm, far below any capture's noise) from each marker's median.
MARKER_STEP_M = 1e-5
_MISSING = -32768


def quantise_markers(markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Markers (n, K, 3) → int16 steps (K, 3, n), marker by marker, and the offsets (K, 3).

    Missing samples, and samples more than 327 mm from the marker's median, become −32768 (drawn as missing).
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers never seen
        offset = np.nan_to_num(np.nanmedian(markers, axis=0))
    q = np.round((markers - offset) / MARKER_STEP_M)
    q = np.where(np.isfinite(q) & (np.abs(q) <= 32767), q, _MISSING).astype("<i2")
    return np.ascontiguousarray(q.transpose(1, 2, 0)), offset


#: Animation extras the page does not read: the head rotation channels and timecodes (a fifth of a solved glb).
UNUSED_ANIMATION_EXTRAS = ("channels", "timecode")
_FLOAT, _USHORT, _JSON, _BIN = 5126, 5123, 0x4E4F534A, 0x004E4942


def _glb_chunks(glb: bytes) -> tuple[dict[str, Any], bytes]:
    magic, version, _ = struct.unpack_from("<4sII", glb, 0)
    length, kind = struct.unpack_from("<II", glb, 12)
    if magic != b"glTF" or version != 2 or kind != _JSON:
        raise WriteError("the solved animation is not a glTF 2.0 binary (.glb)")
    doc = json.loads(glb[20 : 20 + length])
    rest = glb[20 + length :]
    binary = b""
    if len(rest) >= 8:
        n, kind = struct.unpack_from("<II", rest, 0)
        if kind == _BIN:
            binary = rest[8 : 8 + n]
    return doc, binary


def _weight_accessors(doc: dict[str, Any]) -> set[int]:
    """Float scalar outputs of morph-weight channels in [0, 1] that own their bufferView (safe to store as uint16)."""
    accessors, views = doc.get("accessors", []), [a.get("bufferView") for a in doc.get("accessors", [])]
    out = set()
    for anim in doc.get("animations", []):
        for ch in anim.get("channels", []):
            if ch.get("target", {}).get("path") != "weights":
                continue
            i = anim["samplers"][ch["sampler"]]["output"]
            a = accessors[i]
            if (a.get("componentType") == _FLOAT and a.get("type") == "SCALAR" and not a.get("sparse")
                    and views.count(a.get("bufferView")) == 1 and min(a.get("min", [-1])) >= 0
                    and max(a.get("max", [2])) <= 1):
                out.add(i)
    return out


def viewer_glb(glb: bytes) -> bytes:
    """The glb the page embeds: the solved one, lighter, drawing the same.

    The animation extras the viewer does not read are left out, and the
    weight keys (in [0, 1]) are stored as normalised unsigned shorts (core
    glTF 2.0; steps of 1/65535, a fraction of a micrometre on the face):
    half the bytes, and they compress. Mesh, morph targets and key times
    are copied unchanged.
    """
    doc, binary = _glb_chunks(glb)
    for anim in doc.get("animations", []):
        extras = anim.get("extras")
        if isinstance(extras, dict):
            for key in UNUSED_ANIMATION_EXTRAS:
                extras.pop(key, None)
    if binary and len(doc.get("buffers", [])) == 1 and "uri" not in doc["buffers"][0]:
        quantise = {doc["accessors"][i]["bufferView"]: i for i in _weight_accessors(doc)}
        parts, size = [], 0
        for v, view in enumerate(doc.get("bufferViews", [])):
            raw = binary[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
            if v in quantise:
                acc = doc["accessors"][quantise[v]]
                start = acc.get("byteOffset", 0)
                values = np.frombuffer(raw, "<f4", count=acc["count"], offset=start)
                raw = np.round(np.clip(values, 0.0, 1.0) * 65535).astype("<u2").tobytes()
                acc.update(componentType=_USHORT, normalized=True, byteOffset=0)
                acc["min"], acc["max"] = [round(x * 65535) / 65535 for x in acc["min"]], [round(x * 65535) / 65535 for x in acc["max"]]
                view.pop("byteStride", None)
            view["byteOffset"], view["byteLength"] = size, len(raw)
            parts.append(raw + b"\0" * (-len(raw) % 4))
            size += len(parts[-1])
        binary = b"".join(parts)
        doc["buffers"][0]["byteLength"] = len(binary)
    text = json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    out = struct.pack("<II", len(text), _JSON) + text
    if binary:
        out += struct.pack("<II", len(binary), _BIN) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(out)) + out


#: Base64 characters per script element (a multiple of 4, so each decodes alone): Chromium reads many
#: text nodes of a quarter of a megabyte faster than one of tens of megabytes (about twice, headless).
CHUNK_CHARS = 1 << 18


def embed_binary(raw: bytes, name: str) -> str:
    """``raw`` base64-encoded in non-executed script elements of class ``name``, in order.

    Not gzipped: the browser's ``DecompressionStream`` costs more time than
    the extra bytes take to read (measured by ``benchmarks/bench_review.py``).
    """
    text = _b64(raw)
    return "".join(f'<script type="application/octet-stream" class="{name}">{text[i : i + CHUNK_CHARS]}</script>'
                   for i in range(0, max(len(text), 1), CHUNK_CHARS))


def payload(review: Review, offset: np.ndarray | None = None) -> dict[str, Any]:
    """The page's JSON (everything but the glTF and the marker positions)."""
    virtual = None
    if review.virtual is not None:
        x0, D = review.virtual
        virtual = {"neutral": np.round(x0, 7).ravel().tolist(), "deltas": np.round(D, 7).ravel().tolist()}
    return {
        "title": review.title, "rate": review.rate, "frames": review.n_frames, "labels": review.labels,
        "virtual": virtual, "beside": review.beside,
        "residual": None if review.residual_mm is None else _finite_or_none(review.residual_mm),
        "ranges": review.ranges, "threshold": review.threshold_mm, "summary": review.summary,
        "three": THREE_VERSION,
        "markers": {"step": MARKER_STEP_M, "missing": _MISSING,
                    "offset": [] if offset is None else np.round(offset, 7).ravel().tolist()},
    }


def render(review: Review, glb: bytes) -> str:
    """The page's HTML."""
    q, offset = quantise_markers(review.markers)
    fill = {
        "TITLE": html.escape(f"{review.title} — mocaptools review"),
        "IMPORTMAP": import_map(),
        "DATA": _json_script(payload(review, offset)),
        "GLB": embed_binary(viewer_glb(glb), "review-glb"),
        "MARKERS": embed_binary(q.tobytes(), "review-markers"),
        "VIEWER": _resource("viewer.js"),
        "DECODER": _resource("decode.js"),
        "LICENCE": html.escape(_resource("vendor", "three", "LICENSE")),
    }
    template = _resource("template.html")
    found = re.findall(r"\{\{(\w+)\}\}", template)
    if sorted(found) != sorted(fill):
        raise WriteError(f"review template: placeholders {sorted(found)}, expected each of {sorted(fill)} once")
    for key in ("VIEWER", "DECODER"):
        if "</script" in fill[key].lower():
            raise WriteError(f"review {key.lower()}: the script must not contain '</script'")
    return re.sub(r"\{\{(\w+)\}\}", lambda m: fill[m.group(1)], template)


def write_page(review: Review, glb_path: Path, out: Path, *, inputs: tuple = ()) -> Path:
    """Write the page atomically (never over one of ``inputs``)."""
    from ..io import atomic_path

    text = render(review, Path(glb_path).read_bytes())
    with atomic_path(out, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out
