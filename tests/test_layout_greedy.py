"""Error-driven layouts: greedy D-optimal and block-pivoted QR, with the physical constraints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.spatial.distance import pdist

from mocaptools.errors import LayoutError
from mocaptools.layout.constraints import DEFAULT_EXCLUDE, zone_vertices
from mocaptools.layout.geometry import mirror_vertices
from mocaptools.layout.greedy import GreedyLayout, QRLayout, log_det_information, marker_basis
from mocaptools.layout.kmeans import KMeansLayout
from mocaptools.synth import performance, rom

from test_layout_kmeans import tiny_rig, tiny_rom


def test_first_greedy_pick_maximises_log_det_over_all_vertices():
    rig = tiny_rig(0)
    est = GreedyLayout(1, alpha=0.1, min_spacing_mm=None, exclude=(), move_threshold_mm=0.5).fit(rig)
    A = marker_basis(rig, est.candidates_)
    scores = [log_det_information(A[[i]], 0.1) for i in range(A.shape[0])]
    assert est.marker_vertices_[0] == est.candidates_[int(np.argmax(scores))]


def test_greedy_log_det_is_the_criterion_of_the_chosen_markers_and_grows():
    rig = tiny_rig(1)
    est = GreedyLayout(8, alpha=0.05, min_spacing_mm=15.0, exclude=(), move_threshold_mm=0.5).fit(rig)
    A = marker_basis(rig, est.marker_vertices_)
    assert est.log_det_ == pytest.approx(log_det_information(A, 0.05), rel=1e-9)
    assert (est.gains_ > 0).all()
    # the recorded gain of the last pick is its increase of the criterion
    before = log_det_information(marker_basis(rig, est.marker_vertices_[:-1]), 0.05)
    assert est.log_det_ - before == pytest.approx(est.gains_[-1], rel=1e-6)
    assert pdist(rig.neutral[est.marker_vertices_]).min() >= 15e-3 - 1e-12


def test_qr_first_pivot_is_the_largest_block_and_residuals_shrink_within_a_pass():
    rig = tiny_rig(2, L=6)
    est = QRLayout(5, min_spacing_mm=None, exclude=(), move_threshold_mm=0.5).fit(rig)
    A = marker_basis(rig, est.candidates_)
    norms = (A**2).sum((1, 2))
    assert est.marker_vertices_[0] == est.candidates_[int(np.argmax(norms))]
    assert np.all(np.diff(est.residuals_[:2]) <= 1e-12)
    # two vertices (6 columns) span the 6 shapes: pivots 3 and 5 start new passes from the full columns
    assert est.n_passes_ == 3
    full = dict(zip(est.candidates_, norms))
    assert est.residuals_[2] == pytest.approx(full[est.marker_vertices_[2]], rel=1e-9)
    assert est.residuals_[1] < full[est.marker_vertices_[1]]


def test_constraints_hold_for_both_optimisers_on_the_sample_rig(sample_rig):
    stab = ("forehead", "temple_R", "temple_L")
    for cls in (GreedyLayout, QRLayout):
        est = cls(21, symmetric=True, stabilisation=stab).fit(sample_rig)
        lay = est.layout_
        P = lay.positions(sample_rig)
        assert len(lay) == 21 and int(lay.stabilisation.sum()) == 3
        assert pdist(P).min() >= 10e-3 - 1e-9
        banned = np.concatenate([zone_vertices(sample_rig, z) for z in DEFAULT_EXCLUDE])
        assert not np.isin(est.marker_vertices_, banned).any()
        mirror = mirror_vertices(sample_rig)
        by = {m.name: m for m in lay.markers}
        for m in lay.markers:
            if m.mirror and m.role == "expression":
                assert by[m.mirror].vertex == mirror[m.vertex] and by[m.mirror].mirror == m.name


def _solve_error_mm(rig, layout, W, sigma_mm, seed=0, alpha=1e-6):
    x0, D = layout.point_rig(rig)
    L = rig.n_shapes
    A = np.vstack([D.reshape(L, -1).T, np.sqrt(alpha) * np.eye(L)])
    X = layout.tracks(rig, W).reshape(W.shape[0], -1)
    X = X + np.random.default_rng(seed).standard_normal(X.shape) * sigma_mm * 1e-3
    West = np.array([lsq_linear(A, np.r_[x - x0.ravel(), np.zeros(L)], bounds=(0, 1), method="bvls").x for x in X])
    E = rig.displacements(W - West, dtype=np.float64)[:, rig.regions["face"]]
    return float(np.sqrt((E**2).sum(-1).mean())) * 1e3


def test_greedy_recovers_the_face_better_than_kmeans_at_equal_k(sample_rig):
    train = rom(sample_rig.shape_names, seconds=30, fps=30, seed=0)
    test = performance(sample_rig.shape_names, seconds=4, fps=30, seed=1).weights[::2]
    km = KMeansLayout(12, random_state=0).fit(sample_rig, train).layout_
    gr = GreedyLayout(12).fit(sample_rig, train).layout_
    e_km = _solve_error_mm(sample_rig, km, test, 0.2)
    e_gr = _solve_error_mm(sample_rig, gr, test, 0.2)
    assert e_gr < 0.8 * e_km


def test_rom_prior_whitens_the_deltas_by_the_rom_covariance():
    rig = tiny_rig(3)
    r = tiny_rom(rig)
    cand = np.arange(20)
    A = marker_basis(rig, cand, r.weights)
    D = marker_basis(rig, cand)
    C = np.cov(r.weights.T, bias=True)
    for i in range(3):
        np.testing.assert_allclose(A[i] @ A[i].T, D[i] @ C @ D[i].T, rtol=1e-8, atol=1e-10)
    est = GreedyLayout(6, prior="rom", min_spacing_mm=None, exclude=(), move_threshold_mm=0.5).fit(rig, r)
    assert est.layout_.provenance["roms"] == ["tiny-rom"]


def test_unmeetable_constraints_and_bad_parameters_raise_one_clear_error(sample_rig):
    with pytest.raises(LayoutError, match="constraints cannot be met: only \\d+ of 40 markers fit at least 40 mm apart"):
        GreedyLayout(40, min_spacing_mm=40.0).fit(sample_rig)
    with pytest.raises(LayoutError, match="in mirror pairs"):
        QRLayout(30, min_spacing_mm=30.0, symmetric=True).fit(sample_rig)
    with pytest.raises(LayoutError, match="needs ROM curves"):
        GreedyLayout(5, prior="rom").fit(sample_rig)
    with pytest.raises(LayoutError, match="markers requested .* candidate vertices"):
        QRLayout(50_000).fit(sample_rig)
    with pytest.raises(ValueError, match="'alpha' parameter of GreedyLayout"):
        GreedyLayout(5, alpha=0.0).fit(sample_rig)
    with pytest.raises(LayoutError, match="cannot hold 3 stabilisation markers"):
        GreedyLayout(3, stabilisation=("forehead", "temple_R", "temple_L")).fit(sample_rig)
    with pytest.raises(LayoutError, match="unknown exclusion zone 'ears'"):
        GreedyLayout(5, exclude=("ears",)).fit(sample_rig)


def test_ict_greedy_30_markers_apart_and_outside_the_landmark_zones(ict_rig):
    est = GreedyLayout(30).fit(ict_rig)
    P = est.layout_.positions(ict_rig)
    assert len(est.layout_) == 30 and pdist(P).min() >= 10e-3 - 1e-9
    banned = np.concatenate([zone_vertices(ict_rig, z) for z in DEFAULT_EXCLUDE])
    assert not np.isin(est.marker_vertices_, banned).any()
    assert np.isin(est.marker_vertices_, ict_rig.regions["face"]).all()


def test_several_actors_sum_their_log_dets():
    from mocaptools.rig import Rig

    a = tiny_rig(4, name="A")
    b = Rig(a.neutral, a.triangles, tiny_rig(5).deltas, a.shape_names, {}, a.regions, "B")
    ra, rb = tiny_rom(a, seed=1), tiny_rom(b, n_frames=80, seed=2)
    est = GreedyLayout(6, prior="rom", min_spacing_mm=None, exclude=(), move_threshold_mm=0.5).fit([a, b], [ra, rb])
    total = sum(log_det_information(marker_basis(r, est.marker_vertices_, w.weights), 0.1) for r, w in ((a, ra), (b, rb)))
    assert est.log_det_ == pytest.approx(total, rel=1e-9)
    qr = QRLayout(6, min_spacing_mm=None, exclude=(), move_threshold_mm=0.5).fit([a, b])
    assert len(set(qr.marker_vertices_)) == 6 and qr.layout_.provenance["rigs"] == ["A", "B"]
