"""How good is a solve: mesh errors (paper eq. 5), weight errors, regions, heat maps, RMSE curves.

Every mesh error is computed in delta space and in float64: the vertex
error of frame n is ``(w_n − ŵ_n) · D`` with D the rig's deltas, never the
difference of two float32 meshes (which loses the small errors against the
neutral's large coordinates). Sums over frames use the Gram matrix of the
weight errors, ``G = ΔWᵀΔW`` (L × L), so the per-vertex sum
``Σ_n ‖e_np‖² = Σ_xyz d_pᵀ G d_p`` costs O(L²·P) whatever the take's length,
chunked over vertices.

Numbers:

- ``mesh_rmse``: the paper's eq. 5, ``sqrt(1/N Σ_n Σ_p ‖v − v̂‖²)``: grows
  with the number of vertices P.
- ``vertex_rms``: ``sqrt(mean over frames and vertices ‖v − v̂‖²)``, the
  number people read (mm).
- ``weight_rmse``: RMS of the weight errors over frames and shapes.
- per region (brows, eyes, nose, cheeks, mouth, jaw) and per vertex.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .curves import Curves
from .errors import SolveError
from .markers import jitter
from .io import atomic_path

REGION_NAMES = ("brows", "eyes", "nose", "cheeks", "mouth", "jaw")
#: Columns of the rig's deltas converted to float64 at a time.
COLUMN_CHUNK = 8192

# Multi-PIE 68 landmark groups (0-16 jawline from the subject's right ear, 17-26
# brows, 27-35 nose, 36-47 eyes, 48-67 lips) that seed the landmark-derived regions.
_LANDMARK_SEEDS: dict[str, list[int]] = {
    "brows": list(range(17, 27)),
    "eyes": list(range(36, 48)),
    "nose": list(range(27, 36)),
    "mouth": list(range(48, 68)),
    "jaw": list(range(3, 14)),
}
# Cheek seeds: midpoints between the jawline and the eye, nose and mouth corners.
_CHEEK_PAIRS = ((1, 41), (2, 40), (2, 31), (3, 48), (15, 46), (14, 47), (14, 35), (13, 54))


def _weights(curves_or_array, rig, what: str) -> np.ndarray:
    if isinstance(curves_or_array, Curves):
        src = str(curves_or_array.meta.get("source", what))
        return curves_or_array.conform(rig.shape_names, source=src).weights
    W = np.asarray(curves_or_array, dtype=np.float64)
    if W.ndim != 2 or W.shape[1] != rig.n_shapes:
        raise SolveError(f"{what}: weights must be (n_frames, {rig.n_shapes}) for rig {rig.name!r}, got {W.shape}")
    return W


def weight_errors(rig, truth, estimate) -> np.ndarray:
    """``W_true − W_est`` (N, L) in the rig's shape order; frame counts must agree."""
    Wt = _weights(truth, rig, "truth")
    We = _weights(estimate, rig, "estimate")
    if isinstance(truth, Curves) and isinstance(estimate, Curves) and abs(truth.fps - estimate.fps) > 1e-6:
        raise SolveError(f"truth is at {truth.fps:g} fps, the estimate at {estimate.fps:g} fps: resample one first")
    if Wt.shape[0] != We.shape[0]:
        raise SolveError(f"truth has {Wt.shape[0]} frames, the estimate {We.shape[0]}: they are not the same take")
    if not np.isfinite(We).all():
        raise SolveError("estimate contains non-finite weights")
    return Wt - We


def vertex_error_sums(rig, dW: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """``Σ_n ‖e_np‖²`` per vertex (P′,), metres², for weight errors ``dW`` (N, L)."""
    dW = np.asarray(dW, dtype=np.float64)
    G = dW.T @ dW
    D = rig.deltas if vertices is None else rig.deltas[:, np.asarray(vertices, dtype=np.int64)]
    flat = D.reshape(D.shape[0], -1)
    out = np.empty(flat.shape[1])
    for s in range(0, flat.shape[1], COLUMN_CHUNK):
        Dc = flat[:, s : s + COLUMN_CHUNK].astype(np.float64)
        out[s : s + COLUMN_CHUNK] = np.einsum("lc,lc->c", G @ Dc, Dc)
    return np.maximum(out, 0.0).reshape(-1, 3).sum(1)


#: Gram matrices of recently measured rigs: (deltas array, vertex ids) -> (the deltas, kept so their id
#: stays theirs; D Dᵀ). A study measures thousands of takes on a few rigs: each Gram is made once.
_GRAMS: dict[tuple[int, bytes | None], tuple[np.ndarray, np.ndarray]] = {}
_MAX_GRAMS = 8


def shape_gram(rig, vertices: np.ndarray | None = None) -> np.ndarray:
    """``D Dᵀ`` (L, L) of the rig's deltas over ``vertices`` (all by default), float64; cached per rig."""
    ids = None if vertices is None else np.asarray(vertices, dtype=np.int64)
    key = (id(rig.deltas), None if ids is None else ids.tobytes())
    hit = _GRAMS.get(key)
    if hit is not None and hit[0] is rig.deltas:
        return hit[1]
    D = rig.deltas if ids is None else rig.deltas[:, ids]
    flat = D.reshape(D.shape[0], -1)
    DD = np.zeros((flat.shape[0], flat.shape[0]))
    for s in range(0, flat.shape[1], COLUMN_CHUNK):
        Dc = flat[:, s : s + COLUMN_CHUNK].astype(np.float64)
        DD += Dc @ Dc.T
    if len(_GRAMS) >= _MAX_GRAMS:
        _GRAMS.pop(next(iter(_GRAMS)))
    _GRAMS[key] = (rig.deltas, DD)
    return DD


def frame_errors(rig, dW: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """Per-frame vertex RMS (N,), metres: ``sqrt(mean_p ‖e_np‖²)``."""
    DD = shape_gram(rig, vertices)
    n_vertices = rig.n_vertices if vertices is None else len(np.asarray(vertices))
    dW = np.asarray(dW, dtype=np.float64)
    per = np.einsum("nl,lm,nm->n", dW, DD, dW)
    return np.sqrt(np.maximum(per, 0.0) / n_vertices)


def per_vertex_rms(rig, truth, estimate, vertices: np.ndarray | None = None) -> np.ndarray:
    """RMS over frames of each vertex's error (P′,), metres."""
    dW = weight_errors(rig, truth, estimate)
    return np.sqrt(vertex_error_sums(rig, dW, vertices) / max(dW.shape[0], 1))


def vertex_rms(rig, truth, estimate, vertices: np.ndarray | None = None) -> float:
    """``sqrt(mean over frames and vertices ‖v − v̂‖²)``, metres."""
    return float(np.sqrt(np.mean(per_vertex_rms(rig, truth, estimate, vertices) ** 2)))


def vertex_rms_mm(rig, truth, estimate, vertices: np.ndarray | None = None) -> float:
    """:func:`vertex_rms` in millimetres (the number reports print)."""
    return vertex_rms(rig, truth, estimate, vertices) * 1000.0


def mesh_rmse(rig, truth, estimate, vertices: np.ndarray | None = None) -> float:
    """The paper's eq. 5, ``sqrt(1/N Σ_n Σ_p ‖v_n^p − v̂_n^p‖²)``, metres."""
    dW = weight_errors(rig, truth, estimate)
    return float(np.sqrt(vertex_error_sums(rig, dW, vertices).sum() / max(dW.shape[0], 1)))


def weight_rmse(truth: np.ndarray, estimate: np.ndarray) -> float:
    """RMS of weight errors over frames and shapes (arrays in the same shape order)."""
    d = np.asarray(truth, dtype=np.float64) - np.asarray(estimate, dtype=np.float64)
    return float(np.sqrt(np.mean(d * d))) if d.size else 0.0


# -- regions ---------------------------------------------------------------------------


def face_regions(rig) -> dict[str, np.ndarray]:
    """Vertex ids of brows, eyes, nose, cheeks, mouth and jaw.

    From ``rig.regions`` when the rig names them all; otherwise derived from
    the 68 Multi-PIE landmarks (ICT rigs): each face vertex joins the region
    of its nearest seed (the landmarks of brows, eyes, nose, lips, lower
    jawline, and midpoints between the jawline and the eye, nose and mouth
    corners for the cheeks) if that seed is within half the interocular
    distance; vertices further from every seed (scalp, ears, neck) belong to
    no region.
    """
    if all(name in rig.regions for name in REGION_NAMES):
        return {name: rig.regions[name] for name in REGION_NAMES}
    if "multipie68" not in rig.landmarks or len(rig.landmarks["multipie68"]) != 68:
        raise SolveError(f"rig {rig.name!r} has neither named face regions nor the 68 landmarks to derive them")
    lm = rig.neutral[rig.landmarks["multipie68"]]
    seeds, labels = [], []
    for i, name in enumerate(REGION_NAMES):
        if name == "cheeks":
            pts = np.array([(lm[a] + lm[b]) / 2 for a, b in _CHEEK_PAIRS])
        else:
            pts = lm[_LANDMARK_SEEDS[name]]
        seeds.append(pts)
        labels.append(np.full(len(pts), i))
    seeds, labels = np.vstack(seeds), np.concatenate(labels)
    candidates = rig.regions.get("face", np.arange(rig.n_vertices))
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(seeds).query(rig.neutral[candidates])
    interocular = float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))
    keep = dist <= 0.5 * interocular
    return {name: np.sort(candidates[keep & (labels[idx] == i)]) for i, name in enumerate(REGION_NAMES)}


# -- one evaluation -----------------------------------------------------------------------


@dataclass
class Evaluation:
    """Error figures of one estimate against the truth (lengths in millimetres)."""

    rig: str
    n_frames: int
    n_vertices: int
    vertex_rms_mm: float
    mesh_rmse_mm: float
    max_vertex_rms_mm: float
    weight_rmse: float
    frame_rms_mm: dict[str, float]
    regions_mm: dict[str, float]
    shapes_weight_rmse: dict[str, float]
    per_vertex_mm: np.ndarray = field(repr=False)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("per_vertex_mm")
        return d


def evaluate(rig, truth, estimate, *, vertices: np.ndarray | None = None) -> Evaluation:
    """All figures of ``estimate`` against ``truth`` (Curves or (N, L) arrays) on ``rig``.

    ``vertices`` restricts the mesh figures (default: all vertices, as in eq. 5).
    """
    dW = weight_errors(rig, truth, estimate)
    N = dW.shape[0]
    if N == 0:
        raise SolveError("truth and estimate have no frames")
    ids = np.arange(rig.n_vertices) if vertices is None else np.asarray(vertices, dtype=np.int64)
    sel_ids = None if vertices is None else ids  # all vertices: the deltas as they are, not a copy of them all
    sums = vertex_error_sums(rig, dW, sel_ids)
    pv = np.sqrt(sums / N)
    per_frame = frame_errors(rig, dW, sel_ids)
    pos = {int(v): i for i, v in enumerate(ids)} if vertices is not None else None
    regions = {}
    try:
        for name, rid in face_regions(rig).items():
            sel = rid if pos is None else np.array([pos[v] for v in rid if int(v) in pos], dtype=np.int64)
            regions[name] = float(np.sqrt(sums[sel].mean() / N) * 1000) if sel.size else float("nan")
    except SolveError:
        regions = {}
    per_shape = np.sqrt((dW * dW).mean(0))
    return Evaluation(
        rig=rig.name,
        n_frames=N,
        n_vertices=int(ids.size),
        vertex_rms_mm=float(np.sqrt(sums.sum() / (N * ids.size)) * 1000),
        mesh_rmse_mm=float(np.sqrt(sums.sum() / N) * 1000),
        max_vertex_rms_mm=float(pv.max() * 1000),
        weight_rmse=float(np.sqrt((dW * dW).mean())),
        frame_rms_mm={"mean": float(per_frame.mean() * 1000), "p95": float(np.percentile(per_frame, 95) * 1000),
                      "max": float(per_frame.max() * 1000)},
        regions_mm=regions,
        shapes_weight_rmse={n: float(e) for n, e in zip(rig.shape_names, per_shape)},
        per_vertex_mm=pv * 1000,
    )


# -- pictures --------------------------------------------------------------------------------


def heatmap(
    rig,
    per_vertex_mm: np.ndarray,
    path: str | Path,
    *,
    vertices: np.ndarray | None = None,
    title: str = "",
    vmax: float | None = None,
    markers: np.ndarray | None = None,
    cmap: str = "jet",
    dpi: int = 150,
) -> Path:
    """Front view of the face coloured by per-vertex error, with a colourbar in mm (like the paper's Fig. 5).

    ``per_vertex_mm`` has one value per rig vertex; ``vertices`` limits the
    drawing (default: the rig's "face" region, else every vertex). The mesh is
    Lambert-shaded and painted back to front; ``markers`` (K, 3) are drawn as
    dots.
    """
    return heatmap_grid(rig, [(title, per_vertex_mm, markers)], path, ncols=1, vertices=vertices, vmax=vmax,
                        cmap=cmap, dpi=dpi)


def heatmap_grid(
    rig,
    panels: Sequence[tuple[str, np.ndarray, np.ndarray | None]],
    path: str | Path,
    *,
    ncols: int = 3,
    vertices: np.ndarray | None = None,
    vmax: float | None = None,
    title: str = "",
    cmap: str = "jet",
    dpi: int = 150,
) -> Path:
    """Several heat maps of one rig side by side on one colour scale (the paper's Fig. 5 compares layouts so).

    ``panels`` are ``(title, per_vertex_mm, markers or None)``; ``vmax``
    defaults to the 99.5th percentile of all shown values.
    """
    from matplotlib import cm, colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    if not panels:
        raise SolveError("heat map grid needs at least one panel")
    errs = [np.asarray(e, dtype=np.float64) for _, e, _ in panels]
    for e in errs:
        if e.shape != (rig.n_vertices,):
            raise SolveError(f"heat map needs one value per vertex ({rig.n_vertices}), got {e.shape}")
    show = np.zeros(rig.n_vertices, dtype=bool)
    show[rig.regions.get("face", np.arange(rig.n_vertices)) if vertices is None else vertices] = True
    tri = rig.triangles[show[rig.triangles].all(1)]
    p = rig.neutral[tri]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade = 0.35 + 0.65 * np.clip(np.abs(n @ light), 0.0, 1.0)
    order = np.argsort(p[:, :, 2].mean(1))
    tri, p, shade = tri[order], p[order], shade[order]
    shown = np.concatenate([e[show] for e in errs]) if show.any() else np.zeros(0)
    top = float(vmax) if vmax is not None else float(np.percentile(shown, 99.5)) if shown.size else 1.0
    top = top if top > 0 and np.isfinite(top) else 1.0
    mapper = cm.ScalarMappable(norm=colors.Normalize(0.0, top), cmap=cmap)
    lo, hi = p[:, :, :2].reshape(-1, 2).min(0), p[:, :, :2].reshape(-1, 2).max(0)
    pad = 0.03 * float((hi - lo).max())
    ncols = max(1, min(ncols, len(panels)))
    nrows = -(-len(panels) // ncols)
    fig = Figure(figsize=(4.2 * ncols + 1.0, 6.0 * nrows + (0.4 if title else 0.0)), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = []
    for i, ((name, _, markers), err) in enumerate(zip(panels, errs)):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        rgba = mapper.to_rgba(err[tri].mean(1))
        rgba[:, :3] *= shade[:, None]
        ax.add_collection(PolyCollection(p[:, :, :2], facecolors=rgba, edgecolors=rgba, linewidths=0.2))
        if markers is not None:
            m = np.asarray(markers, dtype=np.float64).reshape(-1, 3)
            ax.scatter(m[:, 0], m[:, 1], s=12, c="white", edgecolors="black", linewidths=0.6, zorder=3)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_axis_off()
        if name:
            ax.set_title(name, fontsize=10)
        axes.append(ax)
    if title:
        fig.suptitle(title, fontsize=11)
    bar = fig.colorbar(mapper, ax=axes, fraction=0.046 / max(ncols, 1) ** 0.5, pad=0.02)
    bar.set_label("per-vertex RMS error (mm)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", facecolor="white", bbox_inches="tight")
    return path


# -- RMSE against the number of markers (Figs. 6–8) ---------------------------------------------


def marker_sweep(
    rig,
    make_layout: Callable[[int], Any],
    counts: Sequence[int],
    roms: Curves | Sequence[Curves],
    tests: Curves | Sequence[Curves],
    *,
    solver: str = "lsq",
    params: dict[str, Any] | None = None,
    label: str = "",
    jitter_mm: float = 0.0,
    seed: int = 0,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """RMSE over all test takes for layouts of increasing size (the paper's Figs. 6–8).

    For every count K: ``make_layout(K)``, train a model on the ROM, solve
    virtual markers of every test take (plus seeded Gaussian jitter, mm per
    axis) and pool the errors of all frames of all takes (§3.2). ``on_row``
    is called after each K, so long sweeps can save as they go.
    """
    from .solve.model import train_model

    tests = [tests] if isinstance(tests, Curves) else list(tests)
    rows = []
    rng = np.random.default_rng(seed)
    for k in counts:
        layout = make_layout(int(k))
        model = train_model(rig, layout, roms, solver=solver, params=params, seed=seed)
        sums = np.zeros(rig.n_vertices)
        n_frames, w_sq = 0, 0.0
        for take in tests:
            Wt = take.conform(rig.shape_names, source=str(take.meta.get("source", "test"))).weights
            P = layout.tracks(rig, Wt)
            if jitter_mm > 0:
                P = jitter(P, jitter_mm, rng)
            dW = Wt - model.predict(P)
            sums += vertex_error_sums(rig, dW)
            n_frames += dW.shape[0]
            w_sq += float((dW * dW).sum())
        row = {
            "label": label or solver,
            "solver": solver,
            "n_markers": int(len(layout)),
            "mesh_rmse_mm": float(np.sqrt(sums.sum() / n_frames) * 1000),
            "vertex_rms_mm": float(np.sqrt(sums.sum() / (n_frames * rig.n_vertices)) * 1000),
            "weight_rmse": float(np.sqrt(w_sq / (n_frames * rig.n_shapes))),
            "jitter_mm": float(jitter_mm),
            "frames": int(n_frames),
        }
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def write_curve_csv(rows: Iterable[dict[str, Any]], path: str | Path) -> Path:
    """Rows of :func:`marker_sweep` (any labels mixed) as CSV."""
    rows = list(rows)
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    return path


def plot_curves(
    rows: Iterable[dict[str, Any]],
    path: str | Path,
    *,
    metric: str = "vertex_rms_mm",
    title: str = "",
    dpi: int = 150,
) -> Path:
    """RMSE against the number of markers, one line per label (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = list(rows)
    if not rows:
        raise SolveError("no results to plot")
    fig = Figure(figsize=(6.0, 4.0), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    labels = list(dict.fromkeys(r["label"] for r in rows))
    for lab in labels:
        pts = sorted((r["n_markers"], r[metric]) for r in rows if r["label"] == lab)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3.5, label=lab)
    ax.set_xlabel("number of markers")
    names = {"vertex_rms_mm": "per-vertex RMS error (mm)", "mesh_rmse_mm": "mesh RMSE, eq. 5 (mm)", "weight_rmse": "weight RMSE"}
    ax.set_ylabel(names.get(metric, metric))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", facecolor="white")
    return path


# -- report ---------------------------------------------------------------------------------------


def write_report(
    ev: Evaluation,
    rig,
    out_dir: str | Path,
    *,
    title: str = "Evaluation",
    sources: dict[str, str] | None = None,
    markers: np.ndarray | None = None,
    inputs: Sequence[str | Path] = (),
) -> dict[str, Path]:
    """``report.md``, ``report.json`` and ``heatmap.png`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = heatmap(rig, _full_vertex_array(ev, rig), out / "heatmap.png", title=title, markers=markers)
    data = ev.to_dict() | {"sources": dict(sources or {})}
    jpath = out / "report.json"
    with atomic_path(jpath, inputs=tuple(inputs)) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    lines = [
        f"# {title}",
        "",
        *(f"- {k}: `{v}`" for k, v in (sources or {}).items()),
        f"- {ev.n_frames} frames, {ev.n_vertices} vertices of rig `{ev.rig}`",
        "",
        "| measure | value |",
        "|---|---|",
        f"| per-vertex RMS | {ev.vertex_rms_mm:.4f} mm |",
        f"| mesh RMSE (paper eq. 5) | {ev.mesh_rmse_mm:.3f} mm |",
        f"| worst vertex RMS | {ev.max_vertex_rms_mm:.4f} mm |",
        f"| per-frame RMS mean / p95 / max | {ev.frame_rms_mm['mean']:.4f} / {ev.frame_rms_mm['p95']:.4f} / {ev.frame_rms_mm['max']:.4f} mm |",
        f"| weight RMSE | {ev.weight_rmse:.5f} |",
        "",
    ]
    if ev.regions_mm:
        lines += ["| region | per-vertex RMS (mm) |", "|---|---|"]
        lines += [f"| {k} | {v:.4f} |" for k, v in ev.regions_mm.items()]
        lines.append("")
    worst = sorted(ev.shapes_weight_rmse.items(), key=lambda kv: -kv[1])[:10]
    lines += ["Largest weight errors:", "", "| shape | weight RMSE |", "|---|---|"]
    lines += [f"| {k} | {v:.5f} |" for k, v in worst]
    lines += ["", f"![per-vertex error]({png.name})", ""]
    mpath = out / "report.md"
    with atomic_path(mpath, inputs=tuple(inputs)) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return {"markdown": mpath, "json": jpath, "heatmap": png}


def _full_vertex_array(ev: Evaluation, rig) -> np.ndarray:
    if ev.per_vertex_mm.shape == (rig.n_vertices,):
        return ev.per_vertex_mm
    raise SolveError("the heat map needs an evaluation over all vertices of the rig")
