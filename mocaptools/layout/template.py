"""Placement templates: what a technician needs to glue a layout on a real face.

:func:`write_template` writes, into one folder,

* ``<name>.json`` — the layout, each marker with its neutral position in mm
  and its distances to the 2–3 nearest landmarks ("right eye outer corner
  (36): 18.2 mm"): how one finds the spot with a ruler;
* ``<name>.glb`` — the neutral face with a small sphere per marker (one named
  node per marker: red expression, blue stabilisation markers);
* ``<name>_front.png`` and ``<name>_side.png`` — flat-shaded views of the
  face with every marker labelled, labels in side columns with leader lines;
* ``<name>.c3d`` — one second at 100 Hz of the markers at the neutral pose,
  labelled (a static trial for the capture software's labelling step).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LayoutError, WriteError
from ..io import atomic_path, staged
from .core import STABILISATION, Layout
from .geometry import LANDMARKS, landmark_label, mirror_frame

#: Rate and duration of the static C3D trial.
STATIC_RATE = 100.0
STATIC_SECONDS = 1.0
#: Radius of the marker spheres in the glTF, metres (markers are 2–4 mm hemispheres).
SPHERE_RADIUS = 0.002
SKIN = (0.80, 0.72, 0.66)
EXPRESSION_COLOUR = (0.85, 0.10, 0.10)
STABILISATION_COLOUR = (0.10, 0.30, 0.90)


@dataclass(frozen=True)
class TemplateFiles:
    """Paths written by :func:`write_template`."""

    layout: Path
    gltf: Path
    front: Path
    side: Path
    c3d: Path

    def all(self) -> list[Path]:
        return [self.layout, self.gltf, self.front, self.side, self.c3d]


def marker_table(layout: Layout, rig, *, n_landmarks: int = 3) -> list[dict[str, Any]]:
    """Per marker: neutral position (mm) and the nearest landmarks with distances (mm)."""
    P = layout.positions(rig)
    rows = []
    if LANDMARKS in rig.landmarks:
        L = rig.neutral[rig.landmarks[LANDMARKS]]
    else:
        L = np.zeros((0, 3))
    for m, p in zip(layout.markers, P):
        row: dict[str, Any] = {"name": m.name, "position_mm": [round(float(v) * 1e3, 2) for v in p]}
        if len(L) == 68:
            d = np.linalg.norm(L - p, axis=1) * 1e3
            near = np.argsort(d, kind="stable")[:n_landmarks]
            row["nearest_landmarks"] = [
                {"landmark": int(i), "name": landmark_label(int(i)), "distance_mm": round(float(d[i]), 1)} for i in near
            ]
        rows.append(row)
    return rows


def template_dict(layout: Layout, rig) -> dict[str, Any]:
    """The layout JSON (loadable by :meth:`Layout.load`) with the per-marker placement aids."""
    data = layout.to_dict()
    table = {r["name"]: r for r in marker_table(layout, rig)}
    for entry in data["markers"]:
        row = table[entry["name"]]
        entry["position_mm"] = row["position_mm"]
        if "nearest_landmarks" in row:
            entry["nearest_landmarks"] = row["nearest_landmarks"]
            entry["how_to_find"] = "; ".join(f"{n['name']}: {n['distance_mm']:.1f} mm" for n in row["nearest_landmarks"])
    data["template"] = {"rig": rig.name, "rig_file": str(rig.meta.get("source", "")), "units": "mm, neutral pose"}
    return data


def write_template(layout: Layout, rig, out_dir: str | Path, *, name: str | None = None,
                   inputs: tuple[str | Path, ...] = ()) -> TemplateFiles:
    """Write the JSON, glTF, two PNG sheets and the static C3D of ``layout`` on ``rig``."""
    layout.check(rig)
    if not len(layout):
        raise LayoutError(f"layout {layout.name!r} has no markers")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise WriteError(f"{out}: exists and is not a folder")
    stem = _safe(name or layout.name or "layout")
    files = TemplateFiles(out / f"{stem}.json", out / f"{stem}.glb", out / f"{stem}_front.png",
                          out / f"{stem}_side.png", out / f"{stem}.c3d")
    with staged(list(files.all()), inputs) as tmp:  # all five files appear together, or none does
        tmp[files.layout].write_text(json.dumps(template_dict(layout, rig), indent=1) + "\n", encoding="utf-8")
        write_gltf(layout, rig, tmp[files.gltf])
        write_sheet(layout, rig, tmp[files.front], view="front")
        write_sheet(layout, rig, tmp[files.side], view="side")
        write_static_c3d(layout, rig, tmp[files.c3d])
    return files


def _safe(stem: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in stem) or "layout"


# -- static C3D -------------------------------------------------------------------------

def static_take(layout: Layout, rig, *, seconds: float = STATIC_SECONDS, rate: float = STATIC_RATE):
    """The markers at the neutral pose for ``seconds`` at ``rate`` (a :class:`MarkerTake`, metres)."""
    from ..markers import MarkerTake

    n = max(1, int(round(seconds * rate)))
    P = layout.positions(rig)
    meta = {"layout": layout.name, "source": f"mocaptools template of {layout.name!r} on {rig.name!r}"}
    return MarkerTake(np.repeat(P[None], n, axis=0), layout.labels, rate, meta)


def write_static_c3d(layout: Layout, rig, path: str | Path, *, inputs: tuple[str | Path, ...] = ()) -> Path:
    """One second at 100 Hz of the neutral marker positions, in mm, with the marker labels."""
    from ..io.c3d import write_markers

    return write_markers(static_take(layout, rig), path, inputs=inputs)


# -- glTF -------------------------------------------------------------------------------

def write_gltf(layout: Layout, rig, path: str | Path, *, inputs: tuple[str | Path, ...] = ()) -> Path:
    """The neutral face plus one named sphere node per marker, as a binary glTF."""
    import pygltflib as g
    import trimesh

    path = Path(path)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=SPHERE_RADIUS)
    blob = bytearray()
    views: list[g.BufferView] = []
    accessors: list[g.Accessor] = []

    def add(array: np.ndarray, target: int, kind: str) -> int:
        data = np.ascontiguousarray(array)
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=data.nbytes, target=target))
        blob.extend(data.tobytes())
        if kind == "VEC3":
            acc = g.Accessor(bufferView=len(views) - 1, componentType=g.FLOAT, count=len(data), type=g.VEC3,
                             min=data.min(0).tolist(), max=data.max(0).tolist())
        else:
            acc = g.Accessor(bufferView=len(views) - 1, componentType=g.UNSIGNED_INT, count=data.size, type=g.SCALAR)
        accessors.append(acc)
        return len(accessors) - 1

    face_pos = add(rig.neutral.astype(np.float32), g.ARRAY_BUFFER, "VEC3")
    face_idx = add(rig.triangles.astype(np.uint32).ravel(), g.ELEMENT_ARRAY_BUFFER, "SCALAR")
    sph_pos = add(np.asarray(sphere.vertices, dtype=np.float32), g.ARRAY_BUFFER, "VEC3")
    sph_idx = add(np.asarray(sphere.faces, dtype=np.uint32).ravel(), g.ELEMENT_ARRAY_BUFFER, "SCALAR")

    def material(name: str, rgb: tuple[float, float, float]) -> g.Material:
        return g.Material(name=name, pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[*rgb, 1.0], metallicFactor=0.0, roughnessFactor=0.8), doubleSided=True)

    materials = [material("skin", SKIN), material("expression", EXPRESSION_COLOUR),
                 material("stabilisation", STABILISATION_COLOUR)]
    meshes = [
        g.Mesh(name="face", primitives=[g.Primitive(attributes=g.Attributes(POSITION=face_pos), indices=face_idx, material=0)]),
        g.Mesh(name="marker_expression", primitives=[g.Primitive(attributes=g.Attributes(POSITION=sph_pos), indices=sph_idx, material=1)]),
        g.Mesh(name="marker_stabilisation", primitives=[g.Primitive(attributes=g.Attributes(POSITION=sph_pos), indices=sph_idx, material=2)]),
    ]
    P = layout.positions(rig)
    nodes = [g.Node(name="face", mesh=0)]
    for m, p in zip(layout.markers, P):
        nodes.append(g.Node(name=m.name, mesh=2 if m.role == STABILISATION else 1, translation=[float(v) for v in p],
                            extras={"role": m.role, "mirror": m.mirror or "", "note": m.note}))
    doc = g.GLTF2(
        asset=g.Asset(generator="mocaptools template", version="2.0"),
        scene=0,
        scenes=[g.Scene(name=layout.name or "layout", nodes=list(range(len(nodes))))],
        nodes=nodes, meshes=meshes, materials=materials, accessors=accessors, bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
        extras={"layout": layout.name, "rig": rig.name, "units": "metres"},
    )
    doc.set_binary_blob(bytes(blob))
    with atomic_path(path, inputs=inputs) as tmp:
        doc.save_binary(str(tmp))
    return path


# -- PNG sheets -------------------------------------------------------------------------

def _view(rig, view: str) -> tuple[np.ndarray, np.ndarray]:
    """(image axes (2, 3), viewing direction (3,)) for the front or the subject's-right side view."""
    frame = mirror_frame(rig)
    if view == "front":
        axes = np.stack([frame.left, frame.up])
    elif view == "side":
        axes = np.stack([frame.forward, frame.up])
    else:
        raise LayoutError(f"view must be 'front' or 'side', got {view!r}")
    looking = -np.cross(axes[0], axes[1])
    return axes, looking


def _spread(y: np.ndarray, gap: float, lo: float, hi: float) -> np.ndarray:
    """Label heights near ``y`` (sorted ascending) at least ``gap`` apart, inside [lo, hi]."""
    out = y.astype(np.float64).copy()
    for _ in range(200):
        moved = False
        for i in range(1, out.size):
            if out[i] - out[i - 1] < gap:
                mid = 0.5 * (out[i] + out[i - 1])
                out[i - 1], out[i] = mid - gap / 2, mid + gap / 2
                moved = True
        if out.size:
            shift = max(0.0, lo - out[0]) - max(0.0, out[-1] - hi)
            out += shift
            moved = moved or shift != 0
        if not moved:
            break
    return out


def write_sheet(layout: Layout, rig, path: str | Path, *, view: str = "front", dpi: int = 150,
                inputs: tuple[str | Path, ...] = ()) -> Path:
    """A shaded view of the face with every (visible) marker labelled, as a PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Rectangle

    path = Path(path)
    axes, looking = _view(rig, view)
    V, T = rig.neutral, rig.triangles
    tri = V[T]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    facing = normal @ -looking > 0
    frame = mirror_frame(rig)
    light = -looking + 0.5 * frame.up + (0.35 * frame.left if view == "front" else -0.3 * frame.left)
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.clip(normal @ light, 0.0, 1.0)
    depth = tri.mean(1) @ looking
    P = layout.positions(rig)
    Q = P @ axes.T * 1e3
    shown = np.ones(len(P), dtype=bool)
    if view == "side":
        shown = frame.side(P) <= 2e-3
    if LANDMARKS in rig.landmarks:
        box_pts = np.vstack([rig.neutral[rig.landmarks[LANDMARKS]] @ axes.T * 1e3, Q])
    else:
        box_pts = Q
    lo, hi = box_pts.min(0), box_pts.max(0)
    pad = 0.22 * (hi - lo).max()
    x0, x1, y0, y1 = lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad
    if view == "side":
        x0 -= 0.3 * (hi - lo)[0]  # show the ear: it helps to orient the sheet

    corners = tri @ axes.T * 1e3
    inside = ((corners[..., 0].max(1) > x0) & (corners[..., 0].min(1) < x1)
              & (corners[..., 1].max(1) > y0) & (corners[..., 1].min(1) < y1))
    keep = np.flatnonzero(facing & inside)
    order = keep[np.argsort(-depth[keep], kind="stable")]
    xy = tri[order] @ axes.T * 1e3
    colours = np.clip(np.outer(shade[order], SKIN), 0, 1)

    fig_h = 11.0
    width_mm = (x1 - x0) * 1.9
    fig, ax = plt.subplots(figsize=(max(7.0, fig_h * width_mm / (y1 - y0)), fig_h))
    skin = PolyCollection(xy, facecolors=colours, edgecolors=colours, linewidths=0.2)
    ax.add_collection(skin)
    skin.set_clip_path(Rectangle((x0, y0), x1 - x0, y1 - y0, transform=ax.transData))
    span = x1 - x0
    col_left, col_right = x0 - 0.45 * span, x1 + 0.45 * span
    ax.set_xlim(col_left - 0.05 * span, col_right + 0.05 * span)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.axis("off")

    idx = np.flatnonzero(shown)
    centre = 0.5 * (x0 + x1) if view == "side" else (frame.plane_point @ axes.T * 1e3)[0]
    left_side = Q[idx, 0] < centre
    mid = np.abs(Q[idx, 0] - centre) < 1.0
    # midline markers alternate between the columns to balance them
    for k, i in enumerate(np.flatnonzero(mid)):
        left_side[i] = k % 2 == 0
    gap = (y1 - y0) / max(34.0, 1.2 * max(left_side.sum(), (~left_side).sum()))
    fontsize = float(np.clip(gap / (y1 - y0) * fig_h * 72 * 0.62, 6.0, 10.0))
    for side_mask, x_label, ha in ((left_side, col_left, "right"), (~left_side, col_right, "left")):
        sel = idx[side_mask]
        if not sel.size:
            continue
        sel = sel[np.argsort(Q[sel, 1], kind="stable")]
        ys = _spread(Q[sel, 1], gap, y0 + gap, y1 - gap)
        for i, y_label in zip(sel, ys):
            m = layout.markers[i]
            colour = STABILISATION_COLOUR if m.role == STABILISATION else EXPRESSION_COLOUR
            elbow = x0 if ha == "right" else x1
            ax.plot([Q[i, 0], elbow, x_label], [Q[i, 1], y_label, y_label], color=colour, lw=0.6, alpha=0.75)
            ax.text(x_label + (-0.01 if ha == "right" else 0.01) * span, y_label, m.name, ha=ha, va="center",
                    fontsize=fontsize, color=colour, bbox={"fc": "white", "ec": "none", "alpha": 0.85, "pad": 0.6})
    for i in idx:
        stab = layout.markers[i].role == STABILISATION
        ax.plot(Q[i, 0], Q[i, 1], "o", ms=5.0, mfc=STABILISATION_COLOUR if stab else EXPRESSION_COLOUR,
                mec="white", mew=0.8, zorder=5)
    bar_y = y0 + 0.4 * gap
    ax.plot([x0, x0 + 10.0], [bar_y, bar_y], color="black", lw=2)
    ax.text(x0 + 5.0, bar_y + 0.3 * gap, "10 mm", ha="center", va="bottom", fontsize=8)
    n_stab = int(layout.stabilisation.sum())
    hidden = int((~shown).sum())
    title = f"{layout.name or 'layout'} on {rig.name or 'rig'} — {view} view — {len(layout)} markers"
    if n_stab:
        title += f" (red: expression; blue: {n_stab} head stabilisation)"
    if hidden:
        title += f"\n{hidden} markers on the far side are not drawn (mirror of those shown)"
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path, inputs=inputs) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)
    return path


__all__ = ["TemplateFiles", "marker_table", "static_take", "template_dict", "write_gltf", "write_sheet",
           "write_static_c3d", "write_template"]
