"""Error measures (paper eq. 5, per-vertex RMS, regions), heat maps and RMSE-vs-markers curves."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from matplotlib.image import imread

from mocaptools import evaluate as E
from mocaptools.curves import Curves
from mocaptools.errors import SolveError
from mocaptools.layout import vertex_markers
from mocaptools.rig import Rig
from solve_helpers import per_shape_layout, rom, take


def noisy_estimate(W, scale=0.05, seed=0):
    return np.clip(W + np.random.default_rng(seed).normal(scale=scale, size=W.shape), 0, 1)


def test_mesh_errors_match_brute_force(sample_rig):
    Wt = take(sample_rig, 3.0).weights
    We = noisy_estimate(Wt)
    V = sample_rig.evaluate(Wt, dtype=np.float64) - sample_rig.evaluate(We, dtype=np.float64)
    sq = (V ** 2).sum(-1)  # (N, P)
    N, P = sq.shape
    assert E.mesh_rmse(sample_rig, Wt, We) == pytest.approx(np.sqrt(sq.sum() / N), rel=1e-10)
    assert E.vertex_rms(sample_rig, Wt, We) == pytest.approx(np.sqrt(sq.mean()), rel=1e-10)
    assert E.vertex_rms_mm(sample_rig, Wt, We) == pytest.approx(1000 * np.sqrt(sq.mean()), rel=1e-10)
    np.testing.assert_allclose(E.per_vertex_rms(sample_rig, Wt, We), np.sqrt(sq.mean(0)), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(E.frame_errors(sample_rig, Wt - We), np.sqrt(sq.mean(1)), rtol=1e-9)
    ids = sample_rig.regions["mouth"]
    assert E.vertex_rms(sample_rig, Wt, We, ids) == pytest.approx(np.sqrt(sq[:, ids].mean()), rel=1e-10)
    assert E.weight_rmse(Wt, We) == pytest.approx(np.sqrt(np.mean((Wt - We) ** 2)))


def test_errors_are_computed_in_delta_space():
    rng = np.random.default_rng(0)
    far = Rig(rng.normal(size=(50, 3)) + 1000.0, np.array([[0, 1, 2]]), rng.normal(scale=1e-3, size=(4, 50, 3)),
              ["a", "b", "c", "d"])
    Wt = rng.uniform(size=(10, 4))
    We = Wt + 1e-4
    exact = np.sqrt(np.mean(((Wt - We) @ far.deltas.astype(np.float64).reshape(4, -1)).reshape(10, 50, 3) ** 2 * 3))
    naive = np.sqrt(np.mean(((far.evaluate(Wt) - far.evaluate(We)) ** 2).sum(-1)))  # float32 meshes
    ours = E.vertex_rms(far, Wt, We)
    assert ours == pytest.approx(exact, rel=1e-9)
    assert abs(naive - exact) > 0.1 * exact  # differencing float32 meshes at 1 km is mostly rounding


def test_named_regions_come_from_the_rig(sample_rig):
    regions = E.face_regions(sample_rig)
    assert list(regions) == list(E.REGION_NAMES)
    for name, ids in regions.items():
        np.testing.assert_array_equal(ids, sample_rig.regions[name])
    Wt = take(sample_rig, 3.0).weights
    We = noisy_estimate(Wt)
    ev = E.evaluate(sample_rig, Wt, We)
    for name, ids in regions.items():
        assert ev.regions_mm[name] == pytest.approx(1000 * E.vertex_rms(sample_rig, Wt, We, ids), rel=1e-9)
    assert ev.vertex_rms_mm == pytest.approx(1000 * E.vertex_rms(sample_rig, Wt, We), rel=1e-9)
    assert ev.mesh_rmse_mm == pytest.approx(ev.vertex_rms_mm * np.sqrt(sample_rig.n_vertices), rel=1e-9)
    assert ev.frame_rms_mm["max"] >= ev.frame_rms_mm["p95"] >= 0


def strip_regions(rig):
    return Rig(rig.neutral, rig.triangles, rig.deltas, rig.shape_names, rig.landmarks,
               {"face": rig.regions["face"]}, rig.name)


def check_landmark_regions(rig):
    regions = E.face_regions(rig)
    lm = rig.landmarks["multipie68"]
    all_ids = np.concatenate(list(regions.values()))
    assert len(all_ids) == len(np.unique(all_ids))  # disjoint
    assert all(len(v) > 0 for v in regions.values())
    assert np.isin(lm[48:68], regions["mouth"]).mean() > 0.9
    assert np.isin(lm[17:27], regions["brows"]).mean() > 0.9
    assert np.isin(lm[27:36], regions["nose"]).mean() > 0.9
    assert np.isin(lm[5:12], regions["jaw"]).mean() > 0.9
    cheeks = rig.neutral[regions["cheeks"]]
    assert (cheeks[:, 0] > 0).any() and (cheeks[:, 0] < 0).any()  # both sides
    return regions


def test_landmark_derived_regions(sample_rig):
    check_landmark_regions(strip_regions(sample_rig))


@pytest.mark.shared
def test_landmark_derived_regions_on_an_ict_rig(ict_rig):
    regions = check_landmark_regions(ict_rig)
    assert all(r.max() < 9409 for r in regions.values())  # face vertices only


def test_mismatched_takes_are_refused(sample_rig):
    W = take(sample_rig, 2.0).weights
    with pytest.raises(SolveError, match="frames"):
        E.evaluate(sample_rig, W, W[:-1])
    a = Curves(W, sample_rig.shape_names, 30.0)
    b = Curves(W, sample_rig.shape_names, 60.0)
    with pytest.raises(SolveError, match="fps"):
        E.evaluate(sample_rig, a, b)
    with pytest.raises(SolveError, match="weights must be"):
        E.evaluate(sample_rig, W, W[:, :3])


def test_heatmap_png(sample_rig, tmp_path):
    err = np.zeros(sample_rig.n_vertices)
    err[sample_rig.regions["mouth"]] = 2.0  # hot mouth, cold elsewhere
    layout = per_shape_layout(sample_rig)
    path = E.heatmap(sample_rig, err, tmp_path / "h.png", title="mouth", markers=layout.positions(sample_rig))
    img = imread(path)[..., :3]
    assert img.shape[0] > 300 and img.shape[1] > 300
    red = (img[..., 0] > 0.45) & (img[..., 2] < 0.3)
    blue = (img[..., 2] > 0.35) & (img[..., 0] < 0.2)
    assert red.sum() > 200 and blue.sum() > 10 * red.sum()
    flat = E.heatmap(sample_rig, np.zeros(sample_rig.n_vertices), tmp_path / "z.png")
    img = imread(flat)[..., :3]
    face = (img[..., 0] > 0.45) & (img[..., 2] < 0.3)
    assert face[:, : int(img.shape[1] * 0.7)].sum() == 0  # no hot pixel on the face (the colourbar is on the right)
    with pytest.raises(SolveError, match="one value per vertex"):
        E.heatmap(sample_rig, err[:10], tmp_path / "bad.png")


def test_heatmap_grid_shares_one_colour_scale(sample_rig, tmp_path):
    """Left panel 2 mm on the mouth, right panel 1 mm: on one scale the right mouth is mid-scale, not red."""
    a = np.zeros(sample_rig.n_vertices)
    a[sample_rig.regions["mouth"]] = 2.0
    path = E.heatmap_grid(sample_rig, [("2 mm", a, None), ("1 mm", a / 2, None)], tmp_path / "g.png", ncols=2,
                          title="two layouts")
    img = imread(path)[..., :3]
    assert img.shape[1] > 1.3 * img.shape[0]  # side by side
    red = (img[..., 0] > 0.45) & (img[..., 2] < 0.3) & (img[..., 1] < 0.3)
    half = img.shape[1] // 2
    assert red[:, :half].sum() > 200 and red[:, half : int(img.shape[1] * 0.85)].sum() < 0.05 * red[:, :half].sum()
    with pytest.raises(SolveError, match="at least one panel"):
        E.heatmap_grid(sample_rig, [], tmp_path / "none.png")


def test_marker_sweep_curves(sample_rig, tmp_path):
    moving = sample_rig.moving_vertices(1e-3)
    order = np.random.default_rng(0).permutation(moving)

    def make(k):
        return vertex_markers(sample_rig, order[:k], name=f"rand{k}")

    rows = []
    out = E.marker_sweep(sample_rig, make, [10, 40], rom(sample_rig, 20.0), [take(sample_rig, 3.0), take(sample_rig, 2.0, 7)],
                         solver="lsq", params={"alpha": 1e-4}, jitter_mm=0.2, label="random", on_row=rows.append)
    assert rows == out and [r["n_markers"] for r in out] == [10, 40]
    assert out[1]["vertex_rms_mm"] < out[0]["vertex_rms_mm"]
    assert out[0]["frames"] == 150
    for r in out:
        assert r["mesh_rmse_mm"] == pytest.approx(r["vertex_rms_mm"] * np.sqrt(sample_rig.n_vertices), rel=1e-9)
    csv_path = E.write_curve_csv(out + [dict(out[0], label="other", extra=1)], tmp_path / "c.csv")
    with open(csv_path) as fh:
        back = list(csv.DictReader(fh))
    assert len(back) == 3 and float(back[1]["vertex_rms_mm"]) == pytest.approx(out[1]["vertex_rms_mm"])
    png = E.plot_curves(out, tmp_path / "c.png", title="random layouts")
    assert imread(png).shape[0] > 200


def test_write_report(sample_rig, tmp_path):
    Wt = take(sample_rig, 3.0).weights
    ev = E.evaluate(sample_rig, Curves(Wt, sample_rig.shape_names, 30.0), Curves(noisy_estimate(Wt), sample_rig.shape_names, 30.0))
    paths = E.write_report(ev, sample_rig, tmp_path / "rep", title="test", sources={"truth": "t.json"})
    data = json.loads(paths["json"].read_text())
    assert data["vertex_rms_mm"] == pytest.approx(ev.vertex_rms_mm)
    assert set(data["regions_mm"]) == set(E.REGION_NAMES)
    text = paths["markdown"].read_text()
    assert f"{ev.vertex_rms_mm:.4f} mm" in text and "heatmap.png" in text
    assert paths["heatmap"].stat().st_size > 10_000


def test_the_shape_gram_is_made_once_per_rig_and_matches_the_per_frame_errors():
    from mocaptools.evaluate import frame_errors, shape_gram
    from mocaptools.sample import make_sample_rig

    rig = make_sample_rig(n_vertices_hint=1200)
    ids = np.arange(0, rig.n_vertices, 3)
    assert shape_gram(rig, ids) is shape_gram(rig, ids)
    D = rig.deltas[:, ids].reshape(rig.n_shapes, -1).astype(np.float64)
    np.testing.assert_allclose(shape_gram(rig, ids), D @ D.T, rtol=1e-10)
    dW = np.random.default_rng(0).normal(size=(7, rig.n_shapes)) * 0.1
    e = rig.deltas[:, ids].astype(np.float64)  # (L, P', 3)
    direct = np.sqrt(np.einsum("nl,lpk->npk", dW, e) ** 2).reshape(7, -1)
    expected = np.sqrt((direct ** 2).sum(1) / len(ids))
    np.testing.assert_allclose(frame_errors(rig, dW, ids), expected, rtol=1e-9)
    other = make_sample_rig(seed=1, n_vertices_hint=1200)
    assert shape_gram(other, ids) is not shape_gram(rig, ids)
