"""The study report: ``results.csv`` (every cell), ``report.md`` (tables) and PNG plots.

Spread is over seeds: for each seed the cells of every actor and take are
averaged, then the report gives the mean ± standard deviation (ddof=1) of
those per-seed values. A layout is called *most robust* at a marker count
when its worst noise condition is the best of all methods (lowest
worst-case vertex RMS); the mean over conditions and the degradation from
the mildest to the harshest condition are given beside it.
"""

from __future__ import annotations

import csv
import itertools
import io as _io
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic_path
from .schema import factor_axis

METRIC = "vertex_rms_mm"
CSV_METRICS = ("vertex_rms_mm", "frame_rms_p95_mm", "weight_rms")


@dataclass(frozen=True)
class Stat:
    """Mean and spread over seeds of one group of cells."""

    mean: float
    std: float
    n_seeds: int
    n_cells: int

    def text(self, digits: int = 3) -> str:
        if not np.isfinite(self.mean):
            return "—"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}" if self.n_seeds > 1 else f"{self.mean:.{digits}f}"


def ok_rows(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in results if "metrics" in r and np.isfinite(r["metrics"].get(METRIC, np.nan))]


def summarise(rows: Sequence[dict[str, Any]], by: Sequence[str], *, metric: str = METRIC) -> dict[tuple[Any, ...], Stat]:
    """Group ``rows`` by the ``by`` fields (``factor:NAME`` for a noise factor) → :class:`Stat` over seeds."""
    groups: dict[tuple[Any, ...], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        groups[tuple(_field(r, f) for f in by)][int(r["seed"])].append(float(r["metrics"][metric]))
    out = {}
    for key, per_seed in groups.items():
        means = np.array([np.mean(v) for v in per_seed.values()])
        std = float(means.std(ddof=1)) if means.size > 1 else 0.0
        out[key] = Stat(float(means.mean()), std, int(means.size), int(sum(len(v) for v in per_seed.values())))
    return out


def _field(row: dict[str, Any], name: str) -> Any:
    if name.startswith("factor:"):
        return row["factors"].get(name[len("factor:"):])
    if name == "variant":  # the method, with where its layout was chosen and the model's rig when not the actor's
        return row.get("variant", row["method"])
    return row[name]


# -- CSV -------------------------------------------------------------------------------------------

def write_csv(results: Sequence[dict[str, Any]], factors: Sequence[str], path: Path) -> Path:
    """One row per cell, failed cells included (with their error)."""
    cols = ["key", "actor", "take", "method", "n_markers", "solver", "noise", *factors, "seed", *CSV_METRICS,
            "n_frames", "seconds", "error", "trained_on", "model_rig"]
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in results:
        m = r.get("metrics", {})
        w.writerow([r["key"], r["actor"], r["take"], r["method"], r["n_markers"], r["solver"], r["noise"],
                    *[r["factors"].get(f, "") for f in factors], r["seed"],
                    *[f"{m[k]:.6g}" if k in m else "" for k in CSV_METRICS], r.get("n_frames", ""),
                    r.get("seconds", ""), r.get("error", ""), r.get("trained_on", "self"), r.get("model_rig", "self")])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
    return path


# -- plots -------------------------------------------------------------------------------------------

def _colours(methods: Sequence[str]) -> dict[str, Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return (n + cols - 1) // cols, cols


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    return path


def plot_markers(rows: Sequence[dict[str, Any]], methods: Sequence[str], conditions: Sequence[str], path: Path,
                 *, title: str) -> Path:
    """Vertex RMS against the marker count, one panel per noise condition, one line per method (bars: ± std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = summarise(rows, ("noise", "variant", "n_markers"))
    colours = _colours(methods)
    nr, nc = _grid(len(conditions))
    fig, axes = plt.subplots(nr, nc, figsize=(4.6 * nc + 0.4, 3.7 * nr + 0.9), sharey=True, squeeze=False)
    all_k = sorted({k for (_, _, k) in stats})
    step = 0.012 * ((all_k[-1] - all_k[0]) or 1.0)
    for ax, cond in zip(axes.flat, conditions):
        for i, m in enumerate(methods):
            ks = sorted(k for (c, mm, k) in stats if c == cond and mm == m)
            if not ks:
                continue
            mean = np.array([stats[(cond, m, k)].mean for k in ks])
            std = np.array([stats[(cond, m, k)].std for k in ks])
            x = np.array(ks, dtype=float) + (i - (len(methods) - 1) / 2) * step  # side by side, bars apart
            ax.errorbar(x, mean, yerr=std, marker="o", ms=4, capsize=3, lw=1.6, color=colours[m], label=m)
        ax.set_title(f"noise: {cond}", fontsize=10)
        ax.set_xlabel("markers in the layout (K)")
        ax.grid(True, alpha=0.3)
        ax.set_xticks(all_k)
    return _finish(fig, axes, len(conditions), nc, title, path)


def _finish(fig, axes, n_panels: int, nc: int, title: str, path: Path) -> Path:
    """Shared end of the study figures: y labels, unused panels hidden, one legend, title, saved and closed."""
    import matplotlib.pyplot as plt

    for ax in axes[:, 0]:
        ax.set_ylabel("vertex RMS error (mm)")
    for ax in list(axes.flat)[n_panels:]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, title="layout method", loc="upper right", fontsize=9, title_fontsize=9)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 0.86 if nc > 1 else 0.76, 0.93 if "\n" in title else 0.95))
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_factor(rows: Sequence[dict[str, Any]], methods: Sequence[str], factor: str, path: Path, *,
                title: str) -> Path:
    """Vertex RMS against one noise factor, one panel per marker count (other factors averaged)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = summarise(rows, (f"factor:{factor}", "variant", "n_markers"))
    counts = sorted({k for (_, _, k) in stats})
    colours = _colours(methods)
    nr, nc = _grid(len(counts))
    fig, axes = plt.subplots(nr, nc, figsize=(4.6 * nc + 0.4, 3.7 * nr + 0.9), sharey=True, squeeze=False)
    for ax, k in zip(axes.flat, counts):
        for m in methods:
            xs = sorted(x for (x, mm, kk) in stats if mm == m and kk == k and x is not None)
            if not xs:
                continue
            mean = np.array([stats[(x, m, k)].mean for x in xs])
            std = np.array([stats[(x, m, k)].std for x in xs])
            ax.plot(xs, mean, marker="o", ms=4, lw=1.6, color=colours[m], label=m)
            ax.fill_between(xs, mean - std, mean + std, color=colours[m], alpha=0.18, lw=0)
        ax.set_title(f"K = {k} markers", fontsize=10)
        ax.set_xlabel(factor_axis(factor))
        ax.grid(True, alpha=0.3)
    return _finish(fig, axes, len(counts), nc, title, path)


# -- tables ------------------------------------------------------------------------------------------------

def robustness(rows: Sequence[dict[str, Any]], methods: Sequence[str], conditions: Sequence[str]) -> list[dict[str, Any]]:
    """Per (solver, K): every method's worst-case and mean RMS over conditions; the most robust first."""
    stats = summarise(rows, ("solver", "n_markers", "variant", "noise"))
    out = []
    for solver, k in sorted({(s, k) for (s, k, _, _) in stats}):
        ranked = []
        for m in methods:
            vals = [stats[(solver, k, m, c)] for c in conditions if (solver, k, m, c) in stats]
            if len(vals) != len(conditions):
                continue
            means = np.array([v.mean for v in vals])
            worst = int(np.argmax(means))
            ranked.append({"method": m, "worst": vals[worst], "worst_condition": conditions[worst],
                           "mean": float(means.mean()), "degradation": float(means.max() - means.min())})
        ranked.sort(key=lambda d: d["worst"].mean)
        if ranked:
            out.append({"solver": solver, "n_markers": k, "ranked": ranked})
    return out


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return lines


def write_report(cfg: Any, root: Path, results: Sequence[dict[str, Any]], run: Any) -> Path:
    """Write ``results.csv``, the plots and ``report.md`` into ``root``; returns the report's path."""
    root = Path(root)
    factors = cfg.factors
    write_csv(results, factors, root / "results.csv")
    rows = ok_rows(results)
    methods = getattr(cfg, "variants", cfg.methods)
    conditions = [c.label for c in cfg.noise]
    solvers = [s.name for s in cfg.solvers]
    region = cfg.evaluate_region or "all vertices"
    compute = sum(float(r.get("seconds", 0.0)) for r in results)
    n_a, n_t = len(cfg.actors), len(cfg.takes)
    how = ("through the session conversion (stabilise, fill gaps, solve)" if cfg.solve_with == "session"
           else "directly by the model")
    lines = [
        f"# Study: {cfg.name}", "",
        f"{run.n_cells} cells = {len(methods)} layout methods × {len(cfg.marker_counts)} marker counts × "
        f"{len(solvers)} solver(s) × {len(conditions)} noise condition(s) × {n_a} actor(s) × {n_t} take(s) × "
        f"{len(cfg.seeds)} seed(s). This run: {run.computed} computed, {run.reused} reused, "
        f"{run.layouts_fitted} layouts fitted, {run.models_trained} models trained, {run.seconds:.1f} s wall time; "
        f"{compute:.1f} s of cell compute in total.", "",
        f"Config `{cfg.path.name}`. Actors: {', '.join(a.label for a in cfg.actors)}. Takes: "
        f"{', '.join(t.label for t in cfg.takes)}. Capture solved {how}.",
        f"Noise: {'; '.join(cfg.noise_text) or 'none (clean virtual markers)'}.",
        f"Metric: vertex RMS error over region `{region}`, in mm; mean ± std over {len(cfg.seeds)} seeds "
        "(each seed's value averages the actors and takes).", "",
    ]
    if len(rows) < len(results):
        lines += [f"**{len(results) - len(rows)} cell(s) failed** (see the `error` column of results.csv).", ""]
    plots: list[tuple[str, Path]] = []
    for solver in solvers:
        srows = [r for r in rows if r["solver"] == solver]
        if not srows:
            continue
        suffix = f"_{solver}" if len(solvers) > 1 else ""
        lines += [f"## Vertex RMS (mm), solver `{solver}`", ""]
        stats = summarise(srows, ("variant", "n_markers", "noise"))
        body = []
        for m in methods:
            for k in cfg.marker_counts:
                cells = [stats.get((m, k, c)) for c in conditions]
                if not any(cells):
                    continue
                mean_all = np.mean([c.mean for c in cells if c is not None])
                body.append([m, str(k), *[c.text() if c else "—" for c in cells], f"{mean_all:.3f}"])
        lines += _md_table(["method", "K", *conditions, "mean"], body) + [""]
        fixed = getattr(cfg, "noise_fixed", [])
        every = f"in every cell: {'; '.join(fixed)}" if fixed else ("no fixed noise" if cfg.noise_text else "clean markers")
        p = plot_markers(srows, methods, conditions, root / f"rms_vs_markers{suffix}.png",
                         title=f"{cfg.name}\nvertex RMS vs marker count, solver {solver}, mean ± std over "
                               f"{len(cfg.seeds)} seeds ({every})")
        plots.append((f"Vertex RMS against the marker count, solver {solver}", p))
        for f in factors:
            p = plot_factor(srows, methods, f, root / f"rms_vs_{f.replace('.', '_')}{suffix}.png",
                            title=f"{cfg.name}\nvertex RMS vs {factor_axis(f)}, solver {solver}, band: ± std over "
                                  f"{len(cfg.seeds)} seeds ({every})")
            plots.append((f"Vertex RMS against {factor_axis(f)}, solver {solver}"
                          + (" (other factors averaged)" if len(factors) > 1 else ""), p))
    lines += ["## Most robust layout per marker count", "",
              "Ranked by the worst noise condition (lowest worst-case vertex RMS wins); mean over conditions and "
              "degradation (harshest minus mildest condition) beside it.", ""]
    body = []
    for entry in robustness(rows, methods, conditions):
        best = entry["ranked"][0]
        others = "; ".join(f"{d['method']} {d['worst'].mean:.3f}" for d in entry["ranked"][1:])
        body.append([entry["solver"], str(entry["n_markers"]), f"**{best['method']}**", best["worst"].text(),
                     best["worst_condition"], f"{best['mean']:.3f}", f"{best['degradation']:.3f}", others or "—"])
    lines += _md_table(["solver", "K", "most robust", "worst-case RMS", "worst condition", "mean RMS",
                        "degradation", "others (worst-case RMS)"], body) + [""]
    if n_a > 1:
        lines += ["## Per actor (mean over noise conditions and seeds, mm)", ""]
        stats = summarise(rows, ("actor", "variant", "n_markers"))
        actors = [a.label for a in cfg.actors]
        body = []
        for m in methods:
            for k in cfg.marker_counts:
                body.append([m, str(k), *[f"{stats[(a, m, k)].mean:.3f}" if (a, m, k) in stats else "—" for a in actors]])
        lines += _md_table(["method", "K", *actors], body) + [""]
    lines += _transfer_section(cfg, rows, conditions)
    lines += _rig_section(cfg, rows, conditions)
    lines += ["## Plots", ""]
    for caption, p in plots:
        lines += [f"### {caption}", "", f"![{caption}]({p.name})", ""]
    lines += ["Files: `results.csv` (one row per cell), `cells/` (one JSON per cell), `cache/` (layouts and models).", ""]
    path = root / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return path


def _ratio_text(a: float, b: float) -> str:
    return f"×{a / b:.2f}" if b > 0 and np.isfinite(a) and np.isfinite(b) else "—"


def _pair(stats: dict[tuple[Any, ...], Stat], key: tuple[Any, ...], test: str, base: str) -> tuple[float, float] | None:
    """Mean errors of the ``test`` and ``base`` variants of one group (``key`` + variant), or None if either is missing."""
    a, b = stats.get((*key, test)), stats.get((*key, base))
    return None if a is None or b is None else (a.mean, b.mean)


def _by_actor(cfg: Any, rows: Sequence[dict[str, Any]], factor: str, *, other: str) -> tuple[Any, list[str]]:
    """Statistics per (solver, method, K, noise, actor, ``factor``) of the rows with the ``other`` cross-actor
    factor at its default, and the actors' labels."""
    rows = [r for r in rows if r.get(other, "self") == "self"]
    return summarise(rows, ("solver", "method", "n_markers", "noise", "actor", factor)), [a.label for a in cfg.actors]


def _share(other: float, own: float) -> float:
    """The rig mismatch's share of the squared error, 1 − own² / other²."""
    return 1 - (own / other) ** 2 if other > 0 else np.nan


def _tables(cfg: Any, lines: list[str], groups: Sequence[str],
            table: Callable[[str, str], tuple[str, list[str], list[list[str]]]]) -> list[str]:
    """``lines`` and one table per (solver, group): ``table(solver, group)`` gives its caption, header and rows."""
    for solver, group in itertools.product([s.name for s in cfg.solvers], groups):
        caption, header, body = table(solver, group)
        lines += [caption, ""] + _md_table(header, body) + [""]
    return lines


def _transfer_section(cfg: Any, rows: Sequence[dict[str, Any]], conditions: Sequence[str]) -> list[str]:
    """Leave one actor out: the error on each actor of a layout chosen on the others vs on itself."""
    if "others" not in getattr(cfg, "trained_on", ["self"]) or "self" not in cfg.trained_on:
        return []
    stats, actors = _by_actor(cfg, rows, "trained_on", other="model_rig")

    def table(solver: str, cond: str) -> tuple[str, list[str], list[list[str]]]:
        body = []
        for m, k in itertools.product(cfg.methods, cfg.marker_counts):
            pairs = [_pair(stats, (solver, m, k, cond, a), "others", "self") for a in actors]
            ratios = [g[0] / g[1] if g[1] > 0 else np.nan for g in pairs if g]
            body.append([m, str(k), *(f"{g[0]:.3f} / {g[1]:.3f} ({_ratio_text(*g)})" if g else "—" for g in pairs),
                         f"×{np.nanmean(ratios):.2f}" if ratios else "—"])
        return (f"Solver `{solver}`, noise {cond}:", ["method", "K", *[f"unseen {a}" for a in actors], "mean ratio"],
                body)

    return _tables(cfg, [
        "## Leave one actor out: layout chosen on the other actors vs on the actor itself", "",
        "Vertex RMS (mm) on each actor of the layout chosen on the other actors (their ROMs stacked: K-means "
        "on the concatenated trajectories, greedy/robust on the stacked actors) / the layout chosen on the "
        "actor itself, and their ratio (> 1: the unseen actor loses).", ""], conditions, table)


def _rig_section(cfg: Any, rows: Sequence[dict[str, Any]], conditions: Sequence[str]) -> list[str]:
    """The rig is not the actor: error on the actor solved with another rig's model vs with its own."""
    others = [r.label for r in getattr(cfg, "model_rigs", [None]) if r is not None]
    if not others:
        return []
    stats, actors = _by_actor(cfg, rows, "model_rig", other="trained_on")

    def table(solver: str, rig: str) -> tuple[str, list[str], list[list[str]]]:
        body = []
        for a, m, k in itertools.product(actors, cfg.methods, cfg.marker_counts):
            pairs = [_pair(stats, (solver, m, k, cond, a), rig, "self") for cond in conditions]
            body.append([a, m, str(k), *(f"{g[0]:.3f} / {g[1]:.3f} ({100 * _share(*g):.0f} %)" if g else "—"
                                         for g in pairs)])
        return (f"Solver `{solver}`: model of `{rig}` / the actor's own model (rig share):",
                ["actor", "method", "K", *conditions], body)

    return _tables(cfg, [
        "## The rig is not the actor: solved with another rig's model", "",
        "Vertex RMS (mm) on the actor of the weights solved with a model of another rig (its layout is the "
        "actor's, carried onto that rig by triangle and barycentric coordinates; the take's neutral offset "
        "removed, as a neutral calibration does) vs with the actor's own model. *Rig share*: the part of the "
        "squared error the rig mismatch adds, 1 − own² / other²; the rest is the markers (their noise and "
        "count).", ""], others, table)


__all__ = ["Stat", "factor_axis", "ok_rows", "plot_factor", "plot_markers", "robustness", "summarise", "write_csv",
           "write_report"]
