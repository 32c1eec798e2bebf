"""The paper's K-means layout: exact reduced space, same clusters as plain scikit-learn, constraints."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist
from sklearn.cluster import KMeans

from mocaptools.curves import Curves
from mocaptools.errors import LayoutError, ShapeNameError
from mocaptools.layout import Layout
from mocaptools.layout.constraints import LayoutParameterError
from mocaptools.layout.geometry import mirror_frame, mirror_vertices
from mocaptools.layout.greedy import marker_basis
from mocaptools.layout.kmeans import KMeansLayout, rig_features, track_features, trajectory_matrix
from mocaptools.rig import Rig


def tiny_rig(seed: int = 0, n: int = 14, L: int = 6, name: str = "tiny") -> Rig:
    """A bumpy n × n sheet (≈ 10 cm wide) with L dense random smooth shapes: no tied trajectories."""
    rng = np.random.default_rng(seed)
    u = np.linspace(-0.05, 0.05, n)
    x, y = np.meshgrid(u, u)
    z = 0.02 * np.exp(-(x**2 + y**2) / 0.002)
    V = np.c_[x.ravel(), y.ravel(), z.ravel()]
    tri = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            tri += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    centres = rng.uniform(-0.05, 0.05, (L, 2))
    D = np.zeros((L, V.shape[0], 3))
    for l in range(L):
        r2 = ((V[:, :2] - centres[l]) ** 2).sum(1)
        D[l] = np.exp(-r2 / 0.001)[:, None] * rng.normal(0, 0.006, 3) + rng.normal(0, 3e-4, (V.shape[0], 3))
    names = [f"s{l}" for l in range(L)]
    return Rig(V, np.array(tri), D, names, {}, {"face": np.arange(V.shape[0])}, name)


def tiny_rom(rig: Rig, n_frames: int = 120, seed: int = 1) -> Curves:
    rng = np.random.default_rng(seed)
    W = np.clip(np.cumsum(rng.normal(0, 0.08, (n_frames, rig.n_shapes)), 0), 0, 1)
    return Curves(W, list(rig.shape_names), 30.0, meta={"source": "tiny-rom"})


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_frames=st.integers(3, 60), L=st.integers(1, 7))
def test_reduced_rows_have_the_distances_of_the_raw_eq6_rows(seed, n_frames, L):
    rig = tiny_rig(seed % 50, n=6, L=L)
    W = np.random.default_rng(seed).uniform(0, 1, (n_frames, L))
    cand = np.arange(rig.n_vertices)
    F = rig_features(rig, W, cand)
    X = trajectory_matrix(rig, W, cand)
    assert F.shape[1] <= 3 * min(L, n_frames - 1) and X.shape[1] == 3 * n_frames
    dF, dX = pdist(F), pdist(X)
    np.testing.assert_allclose(dF, dX, rtol=1e-7, atol=1e-7 * np.sqrt(n_frames))
    # each raw row has unit variance per moving coordinate: squared norm 3N when all three move
    np.testing.assert_allclose(np.linalg.norm(F, axis=1), np.linalg.norm(X, axis=1), rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_clusters_as_sklearn_kmeans_on_raw_rows(seed):
    rig = tiny_rig(seed)
    rom = tiny_rom(rig, seed=seed + 5)
    est = KMeansLayout(12, random_state=seed, move_threshold_mm=0.5).fit(rig, rom)
    X = trajectory_matrix(rig, rom, est.candidates_)
    assert X.shape[1] == 3 * rom.n_frames and est.features_.shape[1] <= 3 * rig.n_shapes
    km = KMeans(12, init=X[est.init_indices_], n_init=1, algorithm="lloyd", max_iter=300, tol=1e-4).fit(X)
    np.testing.assert_array_equal(km.labels_, est.labels_)
    assert km.inertia_ == pytest.approx(est.inertia_, rel=1e-9)
    assert km.n_iter_ == est.n_iter_


def test_one_marker_per_cluster_on_the_vertex_nearest_its_centroid():
    rig = tiny_rig(3)
    est = KMeansLayout(10, random_state=4, move_threshold_mm=0.5, representative="centroid").fit(rig, tiny_rom(rig))
    assert len(est.layout_) == 10 and len(set(est.marker_vertices_)) == 10
    F, c = est.features_, est.cluster_centers_
    for v in est.marker_vertices_:
        i = int(np.flatnonzero(est.candidates_ == v)[0])
        k = est.labels_[i]
        members = np.flatnonzero(est.labels_ == k)
        d = np.linalg.norm(F[members] - c[k], axis=1)
        assert members[np.argmin(d)] == i
    labels_of_markers = {int(est.labels_[np.flatnonzero(est.candidates_ == v)[0]]) for v in est.marker_vertices_}
    assert labels_of_markers == set(range(10))


def _posterior(rig: Rig, vertices: np.ndarray, alpha: float = 0.01) -> np.ndarray:
    """``(JᵀJ + αI)⁻¹``: the weights' covariance per mm² of marker noise, seen from ``vertices``."""
    J = marker_basis(rig, np.asarray(vertices)).reshape(-1, rig.n_shapes)
    return np.linalg.inv(J.T @ J + alpha * np.eye(rig.n_shapes))


def _vertex_mse(rig: Rig, C: np.ndarray) -> float:
    """Mean over the mesh's vertices of the squared error (mm² per mm² of noise) that weight covariance C gives."""
    D = rig.deltas.reshape(rig.n_shapes, -1).astype(np.float64) * 1e3
    return float(np.trace(D @ D.T @ C) / rig.n_vertices)


@pytest.mark.parametrize("observe", ["vertices", "weights"])
def test_observability_rule_sees_the_shapes_the_centroid_rule_misses(sample_rig, observe):
    """Same clusters; the swaps make the worst-seen shape's variance several times lower and leave none poorly seen."""
    from mocaptools.synth import rom

    r = rom(sample_rig.shape_names, seconds=60, fps=30, seed=0)
    paper = KMeansLayout(40, random_state=0, representative="centroid").fit(sample_rig, r)
    ours = KMeansLayout(40, random_state=0, observe=observe).fit(sample_rig, r)
    np.testing.assert_array_equal(paper.labels_, ours.labels_)
    old, new = _posterior(sample_rig, paper.marker_vertices_), _posterior(sample_rig, ours.marker_vertices_)
    assert np.diag(new).max() * 5 < np.diag(old).max()
    assert (np.diag(old) > 1).sum() >= 3 and (np.diag(new) > 1).sum() == 0  # var > 1: std over 0.1 at 0.1 mm noise
    crit = _vertex_mse if observe == "vertices" else (lambda rig, C: float(np.trace(C)))
    assert ours.a_optimality_ == pytest.approx(crit(sample_rig, new), rel=1e-9)
    assert ours.a_optimality_centroid_ == pytest.approx(crit(sample_rig, old), rel=1e-9) and paper.n_swaps_ == 0
    assert ours.n_swaps_ > 0 and ours.a_optimality_ * 5 < ours.a_optimality_centroid_
    assert _vertex_mse(sample_rig, new) * 5 < _vertex_mse(sample_rig, old)
    assert ours.layout_.provenance["params"]["representative"] == "observability"
    assert paper.layout_.provenance["params"]["representative"] == "centroid"


@settings(max_examples=20, deadline=None)  # a symmetric example tries the landmark transfer once per sheet
@given(seed=st.integers(0, 1000), k=st.integers(4, 14), spacing=st.sampled_from([None, 0.0, 9.0, 14.0]),
       symmetric=st.booleans(), rounds=st.integers(0, 4), observe=st.sampled_from(["vertices", "weights"]))
def test_swaps_never_raise_the_criterion_and_keep_the_constraints(seed, k, spacing, symmetric, rounds, observe):
    rig = tiny_rig(seed % 20)
    rom = tiny_rom(rig, seed=seed)
    kw = dict(random_state=seed, move_threshold_mm=0.5, min_spacing_mm=spacing, symmetric=symmetric, observe=observe)
    try:
        paper = KMeansLayout(k, representative="centroid", **kw).fit(rig, rom)
    except LayoutError:
        return  # the constraints do not fit on the sheet: nothing to swap
    crit = [paper.a_optimality_]
    for n in range(1, rounds + 1):
        est = KMeansLayout(k, swap_rounds=n, **kw).fit(rig, rom)
        crit.append(est.a_optimality_)
        assert est.a_optimality_centroid_ == pytest.approx(paper.a_optimality_, rel=1e-12)
    assert all(b <= a * (1 + 1e-12) for a, b in zip(crit, crit[1:]))
    est = KMeansLayout(k, swap_rounds=rounds, **kw).fit(rig, rom)
    v = est.marker_vertices_
    assert len(v) == k and len(set(v.tolist())) == k
    assert np.isin(v, est.candidates_).all()
    # each marker stays in a cluster the paper's rule served with the same number of markers
    lab = est.labels_[np.searchsorted(est.candidates_, v)]
    plab = paper.labels_[np.searchsorted(paper.candidates_, paper.marker_vertices_)]
    if not symmetric:
        assert sorted(lab.tolist()) == sorted(plab.tolist())
    P = rig.neutral[v]
    gap = (spacing if spacing is not None else 10.0) * 1e-3
    moved = ~np.isin(v, paper.marker_vertices_)
    for i in np.flatnonzero(moved):
        d = np.linalg.norm(P - P[i], axis=1)
        d[i] = np.inf
        assert d.min() >= gap * (1 - 1e-9) or (gap == 0 and d.min() > 0)
    if symmetric:
        mirror = mirror_vertices(rig)
        by = {m.name: m for m in est.layout_.markers}
        assert all(by[m.mirror].vertex == mirror[m.vertex] for m in est.layout_.markers if m.mirror)


def test_swaps_keep_stabilisation_and_exclusions_on_the_sample_rig(sample_rig):
    from mocaptools.synth import rom

    r = rom(sample_rig.shape_names, seconds=20, fps=30, seed=0)
    kw = dict(random_state=0, min_spacing_mm=12.0, stabilisation=("forehead", "temple_R", "temple_L"),
              exclude=("eyelid_margin", "inner_lips"))
    paper = KMeansLayout(20, representative="centroid", **kw).fit(sample_rig, r)
    est = KMeansLayout(20, **kw).fit(sample_rig, r)
    assert est.n_swaps_ > 0 and est.a_optimality_ < paper.a_optimality_
    assert [m.name for m in est.layout_.markers if m.name.startswith("STAB_")] == \
        [m.name for m in paper.layout_.markers if m.name.startswith("STAB_")]
    assert pdist(est.layout_.positions(sample_rig)).min() >= 12e-3 - 1e-9
    banned = np.r_[sample_rig.regions["eyelid_margin"], sample_rig.regions["inner_lips"]]
    assert not np.isin(est.marker_vertices_, banned).any()


def test_seed_gives_same_layout_and_other_seeds_differ():
    rig = tiny_rig(5)
    rom = tiny_rom(rig)
    a = KMeansLayout(8, random_state=1, move_threshold_mm=0.5).fit(rig, rom).layout_
    b = KMeansLayout(8, random_state=1, move_threshold_mm=0.5).fit(rig, rom).layout_
    c = KMeansLayout(8, random_state=2, move_threshold_mm=0.5).fit(rig, rom).layout_
    assert a.to_dict() == b.to_dict()
    assert [m.vertex for m in a.markers] != [m.vertex for m in c.markers]


def test_several_actors_concatenate_their_normalised_roms():
    a, b = tiny_rig(6, name="A"), tiny_rig(7, name="B")
    b = Rig(a.neutral * 1.1, a.triangles, b.deltas, b.shape_names, {}, a.regions, "B")
    ra, rb = tiny_rom(a, seed=2), tiny_rom(b, n_frames=90, seed=3)
    est = KMeansLayout(9, random_state=0, move_threshold_mm=0.5).fit([a, b], [ra, rb])
    X = np.hstack([trajectory_matrix(a, ra, est.candidates_), trajectory_matrix(b, rb, est.candidates_)])
    np.testing.assert_allclose(pdist(est.features_), pdist(X), rtol=1e-7, atol=1e-6)
    km = KMeans(9, init=X[est.init_indices_], n_init=1, algorithm="lloyd").fit(X)
    np.testing.assert_array_equal(km.labels_, est.labels_)
    assert est.layout_.provenance["rigs"] == ["A", "B"]


def test_fit_tracks_uses_svd_and_matches_the_rig_route():
    rig = tiny_rig(8)
    rom = tiny_rom(rig)
    by_rig = KMeansLayout(10, random_state=3, move_threshold_mm=0.5).fit(rig, rom)
    tracks = rig.evaluate(rom.weights, dtype=np.float64)
    by_tracks = KMeansLayout(10, random_state=3, move_threshold_mm=0.5).fit_tracks(rig, tracks)
    np.testing.assert_allclose(pdist(track_features(tracks[:, by_rig.candidates_])), pdist(by_rig.features_),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(by_tracks.labels_, by_rig.labels_)
    truncated = track_features(tracks[:, by_rig.candidates_], rank=2)
    assert truncated.shape[1] == 6


def test_min_spacing_and_stabilisation_on_the_sample_rig(sample_rig):
    from mocaptools.synth import rom

    r = rom(sample_rig.shape_names, seconds=20, fps=30, seed=0)
    est = KMeansLayout(20, random_state=0, min_spacing_mm=12.0, stabilisation=("forehead", "temple_R", "temple_L"),
                       exclude=("eyelid_margin", "inner_lips")).fit(sample_rig, r)
    lay = est.layout_
    assert len(lay) == 20 and int(lay.stabilisation.sum()) == 3 and est.n_clusters_ == 17
    assert pdist(lay.positions(sample_rig)).min() >= 12e-3 - 1e-9
    banned = np.r_[sample_rig.regions["eyelid_margin"], sample_rig.regions["inner_lips"]]
    assert not np.isin(est.marker_vertices_, banned).any()


def test_symmetric_kmeans_places_mirror_pairs(sample_rig):
    from mocaptools.synth import rom

    r = rom(sample_rig.shape_names, seconds=20, fps=30, seed=1)
    lay = KMeansLayout(15, random_state=0, symmetric=True, min_spacing_mm=8.0).fit(sample_rig, r).layout_
    assert len(lay) == 15
    mirror = mirror_vertices(sample_rig)
    by = {m.name: m for m in lay.markers}
    side = mirror_frame(sample_rig).side(lay.positions(sample_rig))
    for m, s in zip(lay.markers, side):
        if m.mirror:
            assert by[m.mirror].vertex == mirror[m.vertex]
            assert (s < 0) == m.name.endswith("_R")
        else:
            assert abs(s) <= 2e-3


def test_bad_input_says_what_is_wrong():
    rig = tiny_rig(9)
    rom = tiny_rom(rig)
    with pytest.raises(LayoutError, match=r"500 markers requested but rig 'tiny' has only \d+ candidate vertices"):
        KMeansLayout(500, move_threshold_mm=0.5).fit(rig, rom)
    other = Curves(rom.weights, [f"other{l}" for l in range(rig.n_shapes)], 30.0)
    with pytest.raises(ShapeNameError, match="shape names do not match"):
        KMeansLayout(5).fit(rig, other)
    with pytest.raises(LayoutParameterError, match="'n_markers' parameter of KMeansLayout must be an int"):
        KMeansLayout(0).fit(rig, rom)
    with pytest.raises(ValueError, match="'init' parameter"):
        KMeansLayout(5, init="kmeans").fit(rig, rom)
    with pytest.raises(LayoutError, match="2 rigs but 1 ROM"):
        KMeansLayout(5).fit([rig, rig], [rom])
    with pytest.raises(LayoutError, match="do not share one topology"):
        KMeansLayout(5).fit([rig, tiny_rig(1, n=8)], [rom, rom])
    with pytest.raises(LayoutError, match="constraints cannot be met"):
        KMeansLayout(40, min_spacing_mm=30.0, move_threshold_mm=0.5).fit(rig, rom)
    with pytest.raises(LayoutParameterError, match="'representative' parameter of KMeansLayout"):
        KMeansLayout(5, representative="nearest").fit(rig, rom)


def test_sklearn_estimator_contract():
    from sklearn.base import clone

    est = KMeansLayout(7, random_state=3, exclude=("hairline",))
    assert clone(est).get_params() == est.get_params()
    assert est.get_params()["exclude"] == ("hairline",)
    assert not hasattr(est, "layout_")


def test_ict_actor_a_30_markers_on_the_face_equal_to_sklearn(ict_rig):
    """The acceptance check at a test-sized ROM (the benchmark runs the 100 s one)."""
    from mocaptools.synth import rom

    full = rom(ict_rig.shape_names, seconds=36, fps=30, seed=0)
    r = Curves(full.weights[::4], full.shape_names, 7.5, meta={"source": "rom 36 s, every 4th frame"})
    est = KMeansLayout(30, random_state=0).fit(ict_rig, r)
    lay = est.layout_
    assert len(lay) == 30 and est.candidates_.size == 8891
    assert np.isin(est.marker_vertices_, ict_rig.regions["face"]).all()
    X = trajectory_matrix(ict_rig, r, est.candidates_)
    km = KMeans(30, init=X[est.init_indices_], n_init=1, algorithm="lloyd").fit(X)
    np.testing.assert_array_equal(km.labels_, est.labels_)
    assert isinstance(Layout.from_dict(lay.to_dict()), Layout)
