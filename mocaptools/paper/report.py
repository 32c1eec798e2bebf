"""The paper report: the figures (PNG), ``results.csv``, ``findings.csv`` and ``report.md``."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .inputs import (
    BLOCK_SECONDS, Inputs, MAN_SETS, NEGLIGIBLE_MM, N_BOOTSTRAP, PaperSettings, SAME_RATIO, STAR_SETS, base_config,
    load_rig, take_name,
)
from ..study.inputs import load_take
from .plan import Plan
from .findings import Finding, PAPER_FINDINGS, _Cells, _kmeans_id, _mm


# -- plots ---------------------------------------------------------------------------------------------

YLABEL = "vertex RMS (mm)"
_STAR_SHORT = {"mpeg4-53": "MPEG4 53", "facerobot35-like": "FaceRobot 35", "signcom41-like": "SignCom 41",
               "sign3d60-like": "Sign3D 60"}


def _figure(nrows: int, ncols: int, w: float, h: float):
    """A figure of nrows × ncols panels of w × h inches, with fixed margins (tight_layout is slow on log axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    W, H = w * ncols, h * nrows + 0.8
    fig = Figure(figsize=(W, H), dpi=110)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.75 / W, right=1 - 0.15 / W, bottom=0.55 / H, top=1 - 1.0 / H,
                        wspace=0.85 / w, hspace=0.95 / h)
    axes = np.array([[fig.add_subplot(nrows, ncols, r * ncols + k + 1) for k in range(ncols)] for r in range(nrows)])
    return fig, axes


def _floor(values: Sequence[float]) -> np.ndarray:
    """Errors for drawing: negligible ones (< NEGLIGIBLE_MM, e.g. exact solves up to rounding) drawn at NEGLIGIBLE_MM."""
    v = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(v), np.maximum(v, NEGLIGIBLE_MM), np.nan)


def _scale(ax, values: Sequence[float]) -> None:
    """Log y axis when the values span more than a factor of 20; a dotted line marks the negligible-error floor."""
    v = _floor(values)
    v = v[np.isfinite(v)]
    exact = bool(v.size) and v.min() <= NEGLIGIBLE_MM
    if exact or (v.size and v.max() / v.min() > 20):
        from matplotlib.ticker import FuncFormatter, LogLocator

        ax.set_yscale("log")
        ax.minorticks_off()
        ax.yaxis.set_major_locator(LogLocator(numticks=6))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))  # plain labels: mathtext is slow
        if v.size and v.max() / v.min() < 10:
            ax.set_ylim(v.min() / 3, v.max() * 3)
    else:
        ax.set_ylim(bottom=0)
    if exact:
        ax.axhline(NEGLIGIBLE_MM, color="0.4", linestyle=":", linewidth=1.0)
    ax.grid(True, alpha=0.3)


def _save(fig, axes, path: Path, title: str, *, floor_note: bool) -> Path:
    """One legend for the figure (under the title), then write the PNG atomically."""
    from ..io import atomic_path

    H = fig.get_size_inches()[1]
    handles, labels = [], []
    for ax in axes.ravel():
        for hd, lb in zip(*ax.get_legend_handles_labels()):
            if lb not in labels:
                handles.append(hd)
                labels.append(lb)
    if floor_note:
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="0.4", linestyle=":"))
        labels.append(f"negligible error (< {NEGLIGIBLE_MM:g} mm, drawn at the line)")
    fig.suptitle(title, fontsize=11, y=1 - 0.12 / H, va="top")
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 5), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.42 / H))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", facecolor="white")
    return path


def _grid(n: int, ncols: int = 3) -> tuple[int, int]:
    ncols = max(1, min(ncols, n))
    return (n + ncols - 1) // ncols, ncols


def _hide_unused(axes, n: int) -> None:
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)


def _exact_any(values: Sequence[float]) -> bool:
    v = np.asarray(values, dtype=np.float64)
    return bool((v[np.isfinite(v)] <= NEGLIGIBLE_MM).any())


def _counts_axis(ax, ticks: Sequence[int]) -> None:
    ax.set_xticks(sorted(set(int(t) for t in ticks)))
    ax.set_xlabel("number of markers")


def plot_fig4(c: _Cells, actors: list[str], solvers: Sequence[str], j: float, path: Path) -> Path:
    """Grouped bars: vertex RMS of each STAR set on each actor, one panel per solver."""
    nr, nc = _grid(len(solvers))
    fig, axes = _figure(nr, nc, 4.4, 3.0)
    x = np.arange(len(actors))
    width = 0.8 / len(STAR_SETS)
    everything: list[float] = []
    for ax, s in zip(axes.ravel(), solvers):
        vals = []
        for i, name in enumerate(STAR_SETS):
            e = [c.rms(a, f"{name}@{a}", s, j) for a in actors]
            vals += e
            ax.bar(x + (i - (len(STAR_SETS) - 1) / 2) * width, np.nan_to_num(_floor(e), nan=0.0), width,
                   label=_STAR_SHORT[name])
        ax.set_xticks(x, [f"actor {a}" for a in actors])
        ax.set_ylabel(YLABEL)
        ax.set_title(s, fontsize=10)
        _scale(ax, vals)
        everything += vals
    _hide_unused(axes, len(solvers))
    return _save(fig, axes, path, f"Fig. 4 — STAR sets, trained and tested on the same actor; marker jitter {j:g} mm",
                 floor_note=_exact_any(everything))


def plot_fig6(c: _Cells, actors: list[str], solvers: Sequence[str], j: float, path: Path) -> Path:
    """Vertex RMS against the number of markers of the MAN sets, one line per actor, one panel per solver."""
    from ..layout import empirical

    names = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    ks = [empirical.definition(n).n_markers for n in names]
    nr, nc = _grid(len(solvers))
    fig, axes = _figure(nr, nc, 4.4, 3.0)
    everything: list[float] = []
    for ax, s in zip(axes.ravel(), solvers):
        vals = []
        for a in actors:
            e = [c.rms(a, f"{n}@{a}", s, j) for n in names]
            vals += e
            ax.plot(ks, _floor(e), marker="o", ms=4, label=f"actor {a}")
        _counts_axis(ax, ks)
        ax.set_xlabel("number of markers (MAN set)")
        ax.set_ylabel(YLABEL)
        ax.set_title(s, fontsize=10)
        _scale(ax, vals)
        everything += vals
    _hide_unused(axes, len(solvers))
    return _save(fig, axes, path, f"Fig. 6 — MAN sets 15/30/46/62, same actor in training and test; marker jitter "
                 f"{j:g} mm", floor_note=_exact_any(everything))


def plot_fig7(c: _Cells, plan: Plan, counts: Sequence[int], solvers: Sequence[str], j: float, path: Path) -> Path:
    """K-means trained on one actor (blue) vs on the combined actors (red), evaluated on A and B."""
    actors = list(dict.fromkeys(cp.actor for cp in plan.figure("fig7")))
    fig, axes = _figure(len(solvers), len(actors), 4.6, 2.8)
    comb = "+".join(plan.combined)
    everything: list[float] = []
    for r, s in enumerate(solvers):
        for k, a in enumerate(actors):
            ax = axes[r, k]
            one = [c.rms(a, _kmeans_id(n, (a,)), s, j) for n in counts]
            three = [c.rms(a, _kmeans_id(n, plan.combined), s, j) for n in counts]
            ax.plot(counts, _floor(one), "o-", color="tab:blue", ms=4, label="K-means on the tested actor alone")
            ax.plot(counts, _floor(three), "s--", color="tab:red", ms=4,
                    label=f"K-means on {comb} combined ({len(plan.combined)} actors)")
            _counts_axis(ax, counts)
            ax.set_ylabel(YLABEL)
            ax.set_title(f"{s}: K-means_{a} vs K-means_{comb}, tested on {a}", fontsize=9)
            _scale(ax, one + three)
            everything += one + three
    return _save(fig, axes, path, f"Fig. 7 — K-means from one actor vs from {comb} combined; marker jitter {j:g} mm",
                 floor_note=_exact_any(everything))


def plot_fig8(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], solvers: Sequence[str], j: float,
              path: Path) -> Path:
    """Per solver (rows) and actor (columns): the K-means curve, the MAN curve and the STAR points."""
    from ..layout import empirical

    man = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    fig, axes = _figure(len(solvers), len(actors), 3.6, 2.7)
    comb = "+".join(plan.combined)
    everything: list[float] = []
    k_man = [empirical.definition(n).n_markers for n in man]
    k_star = [empirical.definition(n).n_markers for n in STAR_SETS]
    for r, s in enumerate(solvers):
        for k, a in enumerate(actors):
            ax = axes[r, k]
            km = [c.rms(a, _kmeans_id(n, plan.combined), s, j) for n in counts]
            me = [c.rms(a, f"{n}@{a}", s, j) for n in man]
            st = [c.rms(a, f"{n}@{a}", s, j) for n in STAR_SETS]
            ax.plot(counts, _floor(km), "o-", color="tab:red", ms=4, label=f"K-means from {comb}")
            ax.plot(k_man, _floor(me), "^-", color="tab:green", ms=5, label="MAN 15/30/46/62")
            ax.plot(k_star, _floor(st), "s", color="tab:purple", ms=6, linestyle="none",
                    label="STAR (MPEG4 53, FaceRobot 35, SignCom 41, Sign3D 60)")
            ax.set_xlabel("number of markers")
            ax.set_ylabel(YLABEL)
            ax.set_title(f"{s}: actor {a}", fontsize=10)
            _scale(ax, km + me + st)
            everything += km + me + st
    return _save(fig, axes, path, f"Fig. 8 — STAR vs MAN vs K-means from {comb}, on every actor; marker jitter "
                 f"{j:g} mm", floor_note=_exact_any(everything))


# -- report ---------------------------------------------------------------------------------------------


def fig5_layouts(plan: Plan, actor: str, counts: Sequence[int]) -> list[str]:
    """Layout ids of the heat maps: every STAR and MAN set on ``actor`` and the K-means set nearest 30
    markers (trained on ``actor`` itself when Fig. 7 has it, else on the combined actors)."""
    from ..layout import empirical

    ids = [f"{n}@{actor}" for n in sorted(STAR_SETS + MAN_SETS, key=lambda n: (n in MAN_SETS, empirical.definition(n).n_markers))]
    k = min(counts, key=lambda k: (abs(k - 30), k))
    own, comb = _kmeans_id(k, (actor,)), _kmeans_id(k, plan.combined)
    ids.append(own if own in plan.layouts else comb)
    return [i for i in ids if i in plan.layouts]


def plot_fig5(root: Path, c: _Cells, plan: Plan, rig, layouts: dict[str, Any], actor: str, counts: Sequence[int],
              solver: str, j: float, path: Path) -> Path | None:
    """Per-vertex error heat maps of the layouts on one actor, one solver and jitter, one colour scale (Fig. 5);
    None when no cell kept its per-vertex errors."""
    from ..evaluate import heatmap_grid

    panels = []
    for lid in fig5_layouts(plan, actor, counts):
        r = c.get(actor, lid, solver, j)
        pv = r.get("_per_vertex_mm") if r else None
        if pv is None:
            continue
        lp = plan.layouts[lid]
        markers = layouts[lid].positions(rig)
        panels.append((f"{lp.label} ({lp.n_markers}): {_mm(r['metrics']['vertex_rms_mm'])} mm", pv, markers))
    if not panels:
        return None
    return heatmap_grid(rig, panels, path, ncols=3,
                        title=f"Per-vertex RMS error on actor {actor}, {solver}, jitter {j:g} mm (one colour scale)")


def _jtag(j: float) -> str:
    return f"j{j:g}"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    out = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return out + [""]


def _spread(values: Sequence[float]) -> str:
    v = [x for x in values if np.isfinite(x)]
    if not v:
        return "—"
    if len(v) == 1 or max(v) < NEGLIGIBLE_MM:
        return _mm(max(v))
    return f"{_mm(float(np.mean(v)))} ({_mm(min(v))}–{_mm(max(v))})"


def result_rows(plan: Plan, done: dict[tuple[str, str, str, float], dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat row per (figure, cell): every number of the run."""
    rows = []
    for fig in ("fig4", "fig6", "fig7", "fig8"):
        for cp in plan.figure(fig):
            r = done.get(cp.key, {})
            m = r.get("metrics", {})
            row = {"figure": fig, "actor": cp.actor, "rig": r.get("rig", ""), "layout": cp.layout.label,
                   "layout_id": cp.layout.id, "group": cp.layout.group, "trained_on": "+".join(cp.layout.trained_on),
                   "n_markers": r.get("n_markers", cp.layout.n_markers), "solver": cp.solver, "jitter_mm": cp.jitter_mm,
                   "train_jitter_mm": r.get("train_jitter_mm", ""), "vertex_rms_mm": m.get("vertex_rms_mm", ""),
                   "mesh_rmse_mm": m.get("mesh_rmse_mm", ""), "max_vertex_rms_mm": m.get("max_vertex_rms_mm", ""),
                   "frame_rms_p95_mm": m.get("frame_rms_p95_mm", ""), "weight_rmse": m.get("weight_rmse", "")}
            row |= {f"{k}_mm": v for k, v in m.get("regions_mm", {}).items()}
            row |= {f"take:{t['name']}_mm": t["vertex_rms_mm"] for t in r.get("takes", [])}
            row |= {"n_frames": r.get("n_frames", ""), "train_s": r.get("seconds", {}).get("train", ""),
                    "solve_s": r.get("seconds", {}).get("solve", ""), "error": r.get("error", "")}
            rows.append(row)
    return rows


#: The figures a report draws, set while its drawing processes fork (they inherit them: nothing is pickled).
_DRAW: list[tuple[Any, tuple]] = []


def _draw(i: int) -> Any:
    fn, args = _DRAW[i]
    return fn(*args)


def _draw_all(tasks: list[tuple[Any, tuple]], jobs: int) -> list[Any]:
    """``fn(*args)`` of every task, in order, on up to ``jobs`` forked processes (Linux; here otherwise): a report's
    15 figures take 15 s to draw on one core, most of it in matplotlib."""
    import multiprocessing
    import sys
    from concurrent.futures import ProcessPoolExecutor

    global _DRAW
    if jobs < 2 or len(tasks) < 2 or not sys.platform.startswith("linux") or multiprocessing.current_process().daemon:
        return [fn(*args) for fn, args in tasks]
    _DRAW = tasks
    try:
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=multiprocessing.get_context("fork")) as pool:
            return list(pool.map(_draw, range(len(tasks))))
    finally:
        _DRAW = []


def write_paper_report(root: Path, inputs: Inputs, settings: PaperSettings, plan: Plan,
                       done: dict[tuple[str, str, str, float], dict[str, Any]], findings: list[Finding],
                       manifest: dict[str, Any], layouts: dict[str, Any]) -> Path:
    """``results.csv``, ``findings.csv``, the figures and ``report.md``; returns the report's path.

    ``layouts`` (by id) draws the markers on the heat maps."""
    from ..evaluate import write_curve_csv
    from ..io import atomic_path
    from ..layout import empirical

    c = _Cells(done, settings.seed)
    actors = [a.label for a in inputs.actors]
    solvers, jitters, counts = settings.solvers, settings.jitters_mm, settings.marker_counts
    write_curve_csv(result_rows(plan, done), root / "results.csv")
    write_curve_csv([{"finding": f.key, "solver": f.solver, "jitter_mm": f.jitter_mm, "verdict": f.verdict,
                      "numbers": f.numbers, "details": " | ".join(f.details)} for f in findings], root / "findings.csv")
    pngs: dict[str, list[tuple[float, str]]] = defaultdict(list)
    heat_maps: list[tuple[float, str, str]] = []
    heat_rig = load_rig(inputs.actors[0], settings)
    heat_solvers = {j: _best_solver(c, actors, solvers, j) for j in jitters}
    figures: list[tuple[str, float, Any, tuple]] = []  # the heat maps first: they take longest
    figures += [("fig5", j, plot_fig5, (root, c, plan, heat_rig, layouts, actors[0], counts, heat_solvers[j], j,
                                        root / f"fig5_heatmaps_{_jtag(j)}.png")) for j in jitters]
    for j in jitters:
        figures.append(("fig4", j, plot_fig4, (c, actors, solvers, j, root / f"fig4_star_{_jtag(j)}.png")))
        figures.append(("fig6", j, plot_fig6, (c, actors, solvers, j, root / f"fig6_man_{_jtag(j)}.png")))
        if plan.figure("fig7"):
            figures.append(("fig7", j, plot_fig7, (c, plan, counts, solvers, j,
                                                   root / f"fig7_kmeans_training_{_jtag(j)}.png")))
        figures.append(("fig8", j, plot_fig8, (c, plan, actors, counts, solvers, j,
                                               root / f"fig8_comparison_{_jtag(j)}.png")))
    drawn = _draw_all([(fn, args) for _, _, fn, args in figures], settings.jobs)
    for (fig, j, _, _), png in zip(figures, drawn):  # each figure's pictures in the order of the jitter levels
        if fig == "fig5":
            if png is not None:
                heat_maps.append((j, heat_solvers[j], png.name))
        else:
            pngs[fig].append((j, png.name))

    comb = "+".join(plan.combined)
    errors = [r["error"] for r in done.values() if "error" in r]
    runs = manifest.get("runs", [])
    by_solver: dict[str, float] = defaultdict(float)
    for r in done.values():
        by_solver[r["solver"]] += float(r.get("seconds", {}).get("train", 0)) + float(r.get("seconds", {}).get("solve", 0))
    cell_s = sum(by_solver.values())
    L = []
    L += ["# Reverdy et al. 2015, \"Optimal Marker Set for Motion Capture of Dynamical Facial Expressions\": "
          "Figs. 4 to 8 reproduced", ""]
    L += ["## Setup", ""]
    for a in inputs.actors:
        rig = load_rig(a, settings)
        L.append(f"- actor {a.label}: `{a.rig.path or a.rig_name}` ({rig.n_vertices} vertices, {rig.n_shapes} shapes); "
                 f"ROM: {f'`{a.rom.path}`' if a.rom.path else a.rom_name}")
    first = load_rig(inputs.actors[0], settings)
    cfg = base_config(inputs, settings)
    takes = [load_take(cfg, t, first) for t in inputs.takes]
    for t, cv in zip(inputs.takes, takes):
        L.append(f"- test take: {f'`{t.path}`' if t.path else take_name(t)}, {cv.n_frames} frames at {cv.fps:g} fps "
                 "(conformed to each rig)")
    L += [f"- solvers: {', '.join(solvers)}" + "".join(f"; {s} with {p}" for s, p in settings.solver_params.items()),
          f"- marker jitter (Gaussian, per axis): {', '.join(f'{j:g}' for j in jitters)} mm; learned solvers (sogp, gp, "
          "ridge) are trained on ROM markers with the same jitter, rig-aware ones (lsq, prior) use the rig's own "
          "marker basis; the jitter is the study's noise model `jitter` (one noise condition per level)",
          f"- K-means marker counts: {', '.join(map(str, counts))}; combined actors: {comb}; seed {settings.seed}",
          f"- cells: {len(plan.cells)} (actor × layout × solver × jitter); this run computed "
          f"{runs[-1]['computed'] if runs else 0} and reused {runs[-1]['reused'] if runs else 0} in "
          f"{runs[-1]['seconds'] if runs else 0:.0f} s wall time ({settings.jobs} worker(s))"
          + (f"; {len(runs)} runs in this folder took {sum(r['seconds'] for r in runs):.0f} s in all" if len(runs) > 1
             else "") + f"; simulating + solving time summed over all cells: {cell_s:.0f} s ("
          + ", ".join(f"{k} {v:.0f} s" for k, v in sorted(by_solver.items(), key=lambda kv: -kv[1])) + ")",
          "- error: per-vertex RMS over all vertices of the mesh and all frames of all test takes (the ROM is never a "
          "test frame), in mm; the paper's eq. 5 (which grows with the number of vertices) is `mesh_rmse_mm` in "
          "`results.csv`, with per-region errors, per-take errors, weight RMSE and timings.",
          f"- \"significant\": a difference larger than {100 * SAME_RATIO:.0f} % whose 95 % paired block-bootstrap "
          f"interval ({BLOCK_SECONDS:g} s blocks of test frames, {N_BOOTSTRAP} resamples) excludes 1; errors below "
          f"{NEGLIGIBLE_MM:g} mm are negligible and all equal (tables print them as <{NEGLIGIBLE_MM:g}).", ""]
    for note in plan.notes:
        L += [f"> **Note.** {note}", ""]
    if errors:
        L += [f"> **{len(errors)} cell(s) failed** (shown as —; computed again on the next run):", ">"]
        L += [f"> - {n} × {why} (e.g. {first})" for why, (n, first) in _failure_kinds(done).items()]
        L.append("")

    L += ["## Paper findings vs ours", ""]
    L += _findings_section(findings, solvers, jitters, _noise_free_note(done))

    L += ["## Fig. 4 — STAR sets", ""]
    L += [f"![Fig. 4, jitter {j:g} mm]({p})" for j, p in pngs["fig4"]] + [""]
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["STAR set", *solvers], [[name, *[_spread([c.rms(a, f"{name}@{a}", s, j) for a in actors])
                                                      for s in solvers]] for name in STAR_SETS])
    jmax, sbest = jitters[-1], _best_solver(c, actors, solvers, jitters[-1])
    regions = _region_rows(c, actors, sbest, jmax)
    if regions:
        names = list(regions[0][1])
        L += [f"Per-region vertex RMS (mm) of the STAR sets with {sbest} at {jmax:g} mm (mean over actors): errors "
              "are distributed differently over the face (the paper's Fig. 5 remark)", ""]
        L += _table(["STAR set", *names], [[n, *[_mm(v[k]) for k in names]] for n, v in regions])

    L += ["## Fig. 5 — where the error is", ""]
    if heat_maps:
        L += [f"Per-vertex RMS error on actor {actors[0]} for the STAR and MAN sets and K-means, with the best solver "
              "of each jitter level (lowest mean error over the STAR sets), all panels of a figure on one colour "
              "scale; white dots are the markers.", ""]
        L += [f"![Fig. 5, {s}, jitter {j:g} mm]({p})" for j, s, p in heat_maps] + [""]
    else:
        L += ["No cell of the first actor kept its per-vertex errors (they are kept from this version on); "
              "rerun to draw the heat maps.", ""]

    L += ["## Fig. 6 — MAN sets", ""]
    L += [f"![Fig. 6, jitter {j:g} mm]({p})" for j, p in pngs["fig6"]] + [""]
    man = sorted(MAN_SETS, key=lambda n: empirical.definition(n).n_markers)
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["MAN set", *solvers], [[name, *[_spread([c.rms(a, f"{name}@{a}", s, j) for a in actors])
                                                     for s in solvers]] for name in man])

    L += ["## Fig. 7 — K-means trained on one actor vs on several combined", ""]
    if plan.figure("fig7"):
        L += [f"![Fig. 7, jitter {j:g} mm]({p})" for j, p in pngs["fig7"]] + [""]
        f7 = list(dict.fromkeys(cp.actor for cp in plan.figure("fig7")))
        for j in jitters:
            for a in f7:
                L += [f"Vertex RMS (mm) on actor {a}, jitter {j:g} mm: K-means_{a} / K-means_{comb}", ""]
                L += _table(["markers", *solvers],
                            [[k, *[f"{_mm(c.rms(a, _kmeans_id(k, (a,)), s, j))} / "
                                   f"{_mm(c.rms(a, _kmeans_id(k, plan.combined), s, j))}" for s in solvers]]
                             for k in counts])
    else:
        L += [n for n in plan.notes if n.startswith("Fig. 7")] + [""]

    L += [f"## Fig. 8 — STAR vs MAN vs K-means (from {comb}) on every actor", ""]
    L += [f"![Fig. 8, jitter {j:g} mm]({p})" for j, p in pngs["fig8"]] + [""]
    sets = sorted([(empirical.definition(n).n_markers, n, f"{n}@{{a}}") for n in STAR_SETS + MAN_SETS]
                  + [(k, f"K-means{k}_{comb}", _kmeans_id(k, plan.combined)) for k in counts])
    for j in jitters:
        L += [f"Vertex RMS (mm), jitter {j:g} mm: mean over actors (min–max)", ""]
        L += _table(["layout", "markers", *solvers],
                    [[label, k, *[_spread([c.rms(a, lid.format(a=a), s, j) for a in actors]) for s in solvers]]
                     for k, label, lid in sets])
    L += ["## Files", "",
          "- `results.csv`: every cell of every figure (all metrics, regions, takes, timings); `findings.csv`: the "
          "verdicts above; `cells/` and `cache/`: the study engine's cells (one per test take, reused on a rerun), "
          "layouts and models; `paper.json`: settings and runs.", ""]
    path = root / "report.md"
    with atomic_path(path, inputs=tuple(p for p in [*(a.rig.path for a in inputs.actors),
                                                    *(t.path for t in inputs.takes)] if p)) as tmp:
        tmp.write_text("\n".join(L), encoding="utf-8")
    return path


def _failure_kinds(done: dict[tuple[str, str, str, float], dict[str, Any]]) -> dict[str, tuple[int, str]]:
    """Failed cells grouped by solver and reason: {reason: (count, first cell)}."""
    out: dict[str, tuple[int, str]] = {}
    for r in done.values():
        if "error" not in r:
            continue
        where, _, why = r["error"].partition(": ")
        key = f"{r['solver']}: {why}"
        n, first = out.get(key, (0, where))
        out[key] = (n + 1, first)
    return out


def _best_solver(c: _Cells, actors: list[str], solvers: Sequence[str], j: float) -> str:
    def mean(s: str) -> float:
        v = [c.rms(a, f"{n}@{a}", s, j) for a in actors for n in STAR_SETS]
        v = [x for x in v if np.isfinite(x)]
        return float(np.mean(v)) if v else np.inf

    return min(solvers, key=mean)


def _region_rows(c: _Cells, actors: list[str], s: str, j: float) -> list[tuple[str, dict[str, float]]]:
    rows = []
    for name in STAR_SETS:
        per = defaultdict(list)
        for a in actors:
            r = c.get(a, f"{name}@{a}", s, j)
            for k, v in (r["metrics"].get("regions_mm", {}) if r else {}).items():
                per[k].append(v)
        if per:
            rows.append((name, {k: float(np.nanmean(v)) for k, v in per.items()}))
    return rows


_VERDICT = {"agrees": "agrees", "partly": "partly", "differs": "**differs**", "n/a": "n/a"}


def _noise_free_note(done: dict[tuple[str, str, str, float], dict[str, Any]]) -> str:
    """How many noise-free cells are negligible (exact solves on a linear rig): the jitter-0 findings compare those."""
    zero = [r for r in done.values() if float(r["jitter_mm"]) == 0 and "metrics" in r]
    if not zero:
        return ""
    tiny = [r for r in zero if r["metrics"]["vertex_rms_mm"] < NEGLIGIBLE_MM]
    worst = max(zero, key=lambda r: r["metrics"]["vertex_rms_mm"])
    return (f"At 0 mm jitter, {len(tiny)} of {len(zero)} cells are below {NEGLIGIBLE_MM:g} mm: the rigs are exactly "
            "linear in their weights, so any layout whose markers see every shape is solved exactly (up to float "
            "rounding) and the noise-free findings mostly compare negligible errors (which count as the same); the "
            f"largest noise-free error is {_mm(worst['metrics']['vertex_rms_mm'])} mm ({worst['layout_label']} on "
            f"{worst['actor']}, {worst['solver']}). The paper's differences come from a capture pipeline and a GP "
            "without a linear part; ours appear under marker jitter.")


def _findings_section(findings: list[Finding], solvers: Sequence[str], jitters: Sequence[float],
                      noise_free: str = "") -> list[str]:
    L = ["Verdicts per solver and jitter level (rules in Setup). \"partly\": part of the finding holds (see the "
         "numbers).", ""]
    if noise_free:
        L += [noise_free, ""]
    by = {(f.key, f.solver, f.jitter_mm): f for f in findings}
    for key, text in PAPER_FINDINGS.items():
        fs = [by[(key, s, j)] for s in solvers for j in jitters if (key, s, j) in by]
        counts = {v: sum(f.verdict == v for f in fs) for v in ("agrees", "partly", "differs", "n/a")}
        L += [f"### {text}", ""]
        applicable = len(fs) - counts["n/a"]
        if not applicable:
            L += [f"Not assessed: {fs[0].numbers if fs else 'no results'}.", ""]
            continue
        agree = [f"{f.solver} @ {f.jitter_mm:g} mm" for f in fs if f.verdict == "agrees"]
        differ = [f"{f.solver} @ {f.jitter_mm:g} mm" for f in fs if f.verdict == "differs"]
        summary = f"**Ours agree in {counts['agrees']} of {applicable} (solver, jitter) conditions"
        summary += f", partly in {counts['partly']}" if counts["partly"] else ""
        summary += f", and differ in {counts['differs']}**." if counts["differs"] else "**."
        if differ:
            summary += f" They differ for {', '.join(differ)}."
        if agree and differ:
            summary += f" They agree for {', '.join(agree)}."
        L += [summary, ""]
        L += _table(["solver", "jitter (mm)", "verdict", "numbers"],
                    [[f.solver, f"{f.jitter_mm:g}", _VERDICT[f.verdict], f.numbers] for f in fs])
        notable = [(f, d) for f in fs if f.verdict in ("differs", "partly") for d in f.details[:2]]
        if notable:
            L += ["Where ours differ:", ""]
            L += [f"- {f.solver} @ {f.jitter_mm:g} mm: {d}" for f, d in notable[:12]] + [""]
    return L
