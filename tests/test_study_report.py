"""Study reports: spread over seeds, the most robust layout, the CSV and readable plots."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mocaptools.study.config import factor_axis, factor_text
from mocaptools.study.report import plot_factor, plot_markers, robustness, summarise, write_csv, write_report


def row(method, k, sigma, seed, rms, actor="A", solver="ridge"):
    return {"key": f"{method}{k}-{sigma}-{seed}-{actor}", "actor": actor, "take": "t", "method": method, "n_markers": k,
            "solver": solver, "noise": factor_text("misplacement.sigma_mm", sigma),
            "factors": {"misplacement.sigma_mm": sigma}, "seed": seed, "metrics": {"vertex_rms_mm": rms}}


def test_spread_is_over_seeds_of_actor_averages():
    rows = [row("kmeans", 10, 1.0, 0, 1.0, "A"), row("kmeans", 10, 1.0, 0, 3.0, "B"),
            row("kmeans", 10, 1.0, 1, 4.0, "A"), row("kmeans", 10, 1.0, 1, 4.0, "B")]
    s = summarise(rows, ("method", "n_markers"))[("kmeans", 10)]
    # per seed: mean(1, 3) = 2 and mean(4, 4) = 4 → mean 3, sample std sqrt(2)
    assert s.mean == pytest.approx(3.0) and s.std == pytest.approx(np.sqrt(2.0))
    assert (s.n_seeds, s.n_cells) == (2, 4)
    assert s.text() == "3.000 ± 1.414"
    one = summarise(rows[:2], ("method",))[("kmeans",)]
    assert one.std == 0.0 and one.text() == "2.000"


def test_most_robust_is_lowest_worst_case():
    rows = []
    # "steady" is worse without noise but degrades least; "sharp" wins at 0 and loses at 2 mm
    for seed in (0, 1):
        rows += [row("sharp", 20, 0.0, seed, 0.2), row("sharp", 20, 2.0, seed, 1.5 + seed * 0.1),
                 row("steady", 20, 0.0, seed, 0.4), row("steady", 20, 2.0, seed, 0.9)]
    conds = [factor_text("misplacement.sigma_mm", v) for v in (0.0, 2.0)]
    (entry,) = robustness(rows, ["sharp", "steady"], conds)
    best, other = entry["ranked"]
    assert best["method"] == "steady" and other["method"] == "sharp"
    assert best["worst"].mean == pytest.approx(0.9) and best["degradation"] == pytest.approx(0.5)
    assert other["worst_condition"] == conds[1]


def test_csv_has_one_row_per_cell_with_factor_columns(tmp_path):
    rows = [row("kmeans", 10, s, seed, 1.0 + s) for s in (0.0, 1.0) for seed in (0, 1)]
    rows.append({**row("greedy", 10, 1.0, 0, 0.0), "error": "layout failed", "metrics": {}})
    path = write_csv(rows, ["misplacement.sigma_mm"], tmp_path / "r.csv")
    with open(path, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 5
    assert table[0]["misplacement.sigma_mm"] == "0.0" and table[0]["vertex_rms_mm"] == "1"
    assert table[-1]["error"] == "layout failed" and table[-1]["vertex_rms_mm"] == ""


def test_factor_labels_carry_units():
    assert factor_axis("misplacement.sigma_mm") == "misplacement σ (mm)"
    assert factor_axis("head.rotation_deg") == "head rotation (°)"
    assert factor_axis("gaps.count") == "gaps count"
    assert factor_text("jitter.sigma_mm", 0.5) == "jitter σ 0.5 mm"
    assert factor_text("head.rotation_deg", 5.0) == "head rotation 5°"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plots_are_drawn_with_labelled_axes(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    rows = [row(m, k, s, seed, (1 + s) * 10 / k + 0.01 * seed + (0.1 if m == "greedy" else 0))
            for m in ("kmeans", "greedy") for k in (10, 20, 30) for s in (0.0, 1.0, 2.0) for seed in (0, 1, 2)]
    conds = [factor_text("misplacement.sigma_mm", s) for s in (0.0, 1.0, 2.0)]
    p1 = plot_markers(rows, ["kmeans", "greedy"], conds, tmp_path / "k.png", title="t")
    p2 = plot_factor(rows, ["kmeans", "greedy"], "misplacement.sigma_mm", tmp_path / "f.png", title="t")
    for p in (p1, p2):
        w, h = _png_size(p)
        assert w > 800 and h > 300


def test_write_report_tables(tmp_path):
    rows = [row(m, k, s, seed, (1 + s) * 10 / k + (0.3 * s if m == "greedy" else 0.0) + 0.01 * seed)
            for m in ("kmeans", "greedy") for k in (10, 20) for s in (0.0, 2.0) for seed in (0, 1)]
    noise = [SimpleNamespace(label=factor_text("misplacement.sigma_mm", s)) for s in (0.0, 2.0)]
    cfg = SimpleNamespace(
        name="unit", path=tmp_path / "c.toml", factors=["misplacement.sigma_mm"], methods=["kmeans", "greedy"],
        noise=noise, solvers=[SimpleNamespace(name="ridge")], evaluate_region="face", actors=[SimpleNamespace(label="A")],
        takes=[SimpleNamespace(label="t")], marker_counts=[10, 20], seeds=[0, 1], solve_with="direct",
        noise_text=["jitter σ 0.5 mm", "misplacement σ (mm) swept"])
    run = SimpleNamespace(n_cells=len(rows), computed=len(rows), reused=0, layouts_fitted=4, models_trained=4, seconds=1.0)
    report = write_report(cfg, tmp_path, rows, run).read_text()
    assert "| kmeans | 10 | 1.005 ± 0.007 | 3.005 ± 0.007 | 2.005 |" in report
    assert "| ridge | 10 | **kmeans** |" in report and "| ridge | 20 | **kmeans** |" in report
    assert "![Vertex RMS against misplacement σ (mm), solver ridge](rms_vs_misplacement_sigma_mm.png)" in report
    assert (tmp_path / "rms_vs_markers.png").exists() and (tmp_path / "results.csv").exists()
