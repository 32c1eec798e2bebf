"""The review page: one self-contained HTML file (viewer code, glTF and markers embedded; no network when viewed).

The template (``template.html``) and the viewer (``viewer.js``) are package
data; three.js is vendored in ``vendor/three`` (see its README). Modules go
in as ``data:`` URLs behind an import map; binary data (the glTF as it
is, the markers as int16 steps) gzipped and base64-encoded in non-executed
script elements, decoded by the page (``DecompressionStream``).
"""

from __future__ import annotations

import base64
import gzip
import html
import json
import re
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
    """Markers (n, K, 3) → int16 steps (K, 3, n), marker-major so gzip finds the smooth runs, and the offsets (K, 3).

    Missing samples, and samples more than 327 mm from the marker's median, become −32768 (drawn as missing).
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers never seen
        offset = np.nan_to_num(np.nanmedian(markers, axis=0))
    q = np.round((markers - offset) / MARKER_STEP_M)
    q = np.where(np.isfinite(q) & (np.abs(q) <= 32767), q, _MISSING).astype("<i2")
    return np.ascontiguousarray(q.transpose(1, 2, 0)), offset


def _gzip_b64(raw: bytes) -> str:
    return _b64(gzip.compress(raw, compresslevel=6, mtime=0))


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
        "GLB": _gzip_b64(glb),
        "MARKERS": _gzip_b64(q.tobytes()),
        "VIEWER": _resource("viewer.js"),
        "LICENCE": html.escape(_resource("vendor", "three", "LICENSE")),
    }
    template = _resource("template.html")
    found = re.findall(r"\{\{(\w+)\}\}", template)
    if sorted(found) != sorted(fill):
        raise WriteError(f"review template: placeholders {sorted(found)}, expected each of {sorted(fill)} once")
    if "</script" in fill["VIEWER"].lower():
        raise WriteError("review viewer: the script must not contain '</script'")
    return re.sub(r"\{\{(\w+)\}\}", lambda m: fill[m.group(1)], template)


def write_page(review: Review, glb_path: Path, out: Path, *, inputs: tuple = ()) -> Path:
    """Write the page atomically (never over one of ``inputs``)."""
    from ..io import atomic_path

    text = render(review, Path(glb_path).read_bytes())
    with atomic_path(out, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out
