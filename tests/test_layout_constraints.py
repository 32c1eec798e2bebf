"""Face frame, mirror plane, exclusion zones, stabilisation sites and the constrained picker."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as MplPath

from mocaptools.errors import LayoutError
from mocaptools.layout import Layout
from mocaptools.layout.constraints import (
    LANDMARK_ZONES,
    STABILISATION_SITES,
    Picker,
    candidate_vertices,
    stabilisation_markers,
    zone_vertices,
)
from mocaptools.layout.geometry import (
    MIRROR68,
    SiteRule,
    face_frame,
    inside_polygon,
    landmark_label,
    mirror_vertices,
    polyline_distance,
)
from mocaptools.rig import Rig


def test_landmark_mirror_table_is_an_involution_with_the_midline_fixed():
    assert np.array_equal(MIRROR68[MIRROR68], np.arange(68))
    assert set(np.flatnonzero(MIRROR68 == np.arange(68))) == {8, 27, 28, 29, 30, 33, 51, 57, 62, 66}
    assert landmark_label(36) == "right eye outer corner (36)"
    assert landmark_label(45) == "left eye outer corner (45)"


def test_face_frame_is_orthonormal_and_points_the_right_way(sample_rig):
    f = face_frame(sample_rig)
    np.testing.assert_allclose(f.axes @ f.axes.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(f.left, [1, 0, 0], atol=1e-9)  # subject's left is +x
    assert f.up[1] > 0.99 and f.forward[2] > 0.99  # chin→nose bridge tilts a few degrees
    L = sample_rig.landmark_positions()
    assert f.scale == pytest.approx(np.linalg.norm(L[45] - L[36]))
    np.testing.assert_allclose(f.world(f.local(L)), L, atol=1e-12)
    assert np.all(f.side(L[[36, 17, 48]]) < 0) and np.all(f.side(L[[45, 26, 54]]) > 0)


def test_mirror_vertices_are_the_sample_rigs_exact_mirror_map(sample_rig):
    from mocaptools.sample import mirror_map

    np.testing.assert_array_equal(mirror_vertices(sample_rig), mirror_map(sample_rig))


def test_landmark_zones_cover_the_sample_rigs_own_regions(sample_rig):
    for name in ("eyelid_margin", "inner_lips"):
        derived = LANDMARK_ZONES[name](sample_rig)
        own = sample_rig.regions[name]
        assert np.isin(own, derived).all(), name
        assert derived.size < 4 * own.size
    assert zone_vertices(sample_rig, "hairline").size == sample_rig.regions["hairline"].size  # region wins


def test_landmark_zones_on_ict_are_where_they_should_be(ict_rig):
    L = ict_rig.landmark_positions()
    V = ict_rig.neutral
    for name, near, far in (("eyelid_margin", [37, 40, 43, 46], [30, 51, 8]),
                            ("inner_lips", [62, 66], [30, 8, 19]),
                            ("nostrils", [32, 34], [27, 51, 8]),
                            ("hairline", [], [19, 24, 30, 8])):
        ids = zone_vertices(ict_rig, name)
        assert ids.size > 20, name
        d_near = [np.linalg.norm(V[ids] - L[i], axis=1).min() for i in near]
        d_far = [np.linalg.norm(V[ids] - L[i], axis=1).min() for i in far]
        assert max(d_near, default=0.0) < 4e-3, name
        assert min(d_far) > 8e-3, name
    top = V[zone_vertices(ict_rig, "hairline")]
    assert top[:, 1].max() > L[19, 1] + 0.05


def test_unknown_zone_and_missing_landmarks_are_clear_errors(sample_rig):
    with pytest.raises(LayoutError, match="unknown exclusion zone 'scalp'.*landmark zones: eyelid_margin"):
        zone_vertices(sample_rig, "scalp")
    flat = Rig(sample_rig.neutral, np.empty((0, 3), dtype=np.int64), sample_rig.deltas, sample_rig.shape_names,
               {}, {}, "flat")
    with pytest.raises(LayoutError, match="rig 'flat' has no 68 landmarks and they cannot be carried over: .*no triangles"):
        zone_vertices(flat, "hairline")
    with pytest.raises(LayoutError, match="rig 'flat' has no 68 landmarks and they cannot be carried over"):
        candidate_vertices([flat])


def test_a_rig_without_landmarks_gets_its_zones_and_face_from_carried_over_ones(sample_rig):
    bare = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {}, {}, "bare")
    marked = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names,
                 dict(sample_rig.landmarks), {}, "marked")
    for zone in ("hairline", "eyelid_margin", "inner_lips", "nostrils"):
        got, want = set(zone_vertices(bare, zone).tolist()), set(zone_vertices(marked, zone).tolist())
        assert len(got & want) >= 0.9 * len(got | want), zone
    got, want = set(candidate_vertices([bare]).tolist()), set(candidate_vertices([sample_rig]).tolist())
    assert len(got & want) >= 0.9 * len(got | want)
    assert bare.meta["landmarks_transferred"]["template"] == "sample rig"


def test_candidates_exclude_zones_and_still_vertices(sample_rig):
    all_moving = candidate_vertices([sample_rig], exclude=())
    assert np.isin(all_moving, sample_rig.regions["face"]).all()
    assert (sample_rig.motion_range()[all_moving] > 1e-3).all()
    fewer = candidate_vertices([sample_rig], exclude=("inner_lips", "eyelid_margin"))
    assert set(fewer) == set(all_moving) - set(sample_rig.regions["inner_lips"]) - set(sample_rig.regions["eyelid_margin"])


def test_stabilisation_sites_are_quasi_rigid_and_paired(sample_rig, ict_rig):
    for rig in (sample_rig, ict_rig):
        ms = stabilisation_markers(rig, list(STABILISATION_SITES))
        assert [m.name for m in ms] == [f"STAB_{s}" for s in STABILISATION_SITES]
        assert all(m.role == "stabilisation" for m in ms)
        by = {m.name: m for m in ms}
        assert by["STAB_temple_R"].mirror == "STAB_temple_L" and by["STAB_forehead"].mirror is None
        P = Layout(ms).positions(rig)
        f = face_frame(rig)
        assert f.side(P[1]) < -0.05 < 0.05 < f.side(P[2])
        x0, D = Layout(ms).point_rig(rig)
        motion = np.linalg.norm(D, axis=-1).max(0)
        assert motion.max() < 0.5 * rig.motion_range().max()


def test_stabilisation_without_landmarks_uses_the_rigs_region(sample_rig):
    region = sample_rig.regions["brows"]
    rig = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {},
              {"stabilisation": region}, "no-landmarks")
    ms = stabilisation_markers(rig, ["forehead", "temple_R", "temple_L"])
    assert {m.vertex for m in ms} <= set(region) and len({m.vertex for m in ms}) == 3
    assert ms[1].mirror == "STAB_temple_L"
    with pytest.raises(LayoutError, match="unknown stabilisation sites"):
        stabilisation_markers(sample_rig, ["chin"])


def test_stabilisation_on_a_landmark_free_rig_goes_on_skin_no_shape_moves(sample_rig):
    sites = ["forehead", "temple_R", "temple_L", "nose_bridge"]
    bare = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {}, {}, "bare")
    ms = stabilisation_markers(bare, sites)
    assert len({m.vertex for m in ms}) == 4 and {m.vertex for m in ms} <= set(bare.regions["stabilisation"].tolist())
    _, D = Layout(ms).point_rig(bare)
    _, D_landmarks = Layout(stabilisation_markers(sample_rig, sites)).point_rig(sample_rig)
    moved = np.linalg.norm(D, axis=-1).max(0)
    assert moved.max() <= 0.5e-3 < np.linalg.norm(D_landmarks, axis=-1).max()
    gap = np.linalg.norm(Layout(ms).positions(bare) - Layout(stabilisation_markers(sample_rig, sites)).positions(sample_rig), axis=1)
    assert gap.max() < 0.03  # still at the site: forehead, temples, nose bridge


def test_stabilisation_goes_to_the_least_moving_skin_of_its_region_near_the_site(sample_rig):
    from mocaptools.layout.constraints import STABILISATION_REACH

    sites = ["forehead", "temple_R", "temple_L", "nose_bridge"]
    # a region whose skin moves (as ICT's forehead and temples do): the face skin the shapes move least but not at all
    moves = sample_rig.motion_range()
    face = sample_rig.regions["face"]
    region = face[(moves[face] > 0) & (moves[face] <= np.quantile(moves[face], 0.5))]
    rig = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names,
              dict(sample_rig.landmarks), {**sample_rig.regions, "stabilisation": region}, "moving-region")
    ms = stabilisation_markers(rig, sites)
    assert {m.vertex for m in ms} <= set(region.tolist())
    frame = face_frame(rig)
    L = rig.landmark_positions()
    want = np.array([STABILISATION_SITES[s][0].point(L, frame) for s in sites])
    nearest = np.array([region[np.linalg.norm(rig.neutral[region] - p, axis=1).argmin()] for p in want])
    got = np.array([m.vertex for m in ms])
    # each on the least-moving region vertex within reach of its site: never more motion than the nearest vertex
    # (none within reach: the nearest)
    for p, v, n in zip(want, got, nearest):
        near = region[np.linalg.norm(rig.neutral[region] - p, axis=1) <= STABILISATION_REACH * frame.scale]
        assert moves[v] == (moves[near].min() if near.size else moves[n])
    assert (moves[got] <= moves[nearest]).all() and (moves[got] < moves[nearest]).any(), (moves[got], moves[nearest])


def test_picker_keeps_spacing_pairs_partners_and_explains_failure(sample_rig):
    cand = candidate_vertices([sample_rig])
    p = Picker(sample_rig, cand, 12.0, True, context=" of the test")
    mid = int(np.flatnonzero(p.midline & p.available)[0])
    assert p.take(mid) == [mid]
    off = int(np.flatnonzero(~p.midline & p.feasible(5))[0])
    pair = p.take(off)
    assert len(pair) == 2 and p.partner[pair[0]] == pair[1]
    P = p.positions[p.chosen]
    near = np.linalg.norm(p.positions[:, None] - P[None], axis=-1).min(1) < 12e-3
    assert not (p.available & near).any()
    assert not (p.feasible(1) & ~p.midline).any()
    msg = str(p.fail(30, 3))
    assert "only 3 of 30 markers fit at least 12 mm apart and in mirror pairs" in msg and "of the test" in msg


def test_site_rule_mirrors_landmarks_and_lateral_offset(sample_rig):
    rule = SiteRule({36: 0.5, 48: 0.5}, left=-0.1, up=0.05)
    m = rule.mirrored()
    assert dict(m.weights) == {45: 0.5, 54: 0.5} and m.left == pytest.approx(0.1)
    f = face_frame(sample_rig)
    L = sample_rig.landmark_positions()
    np.testing.assert_allclose(f.reflect(rule.point(L, f)), m.point(L, f), atol=1e-9)
    with pytest.raises(LayoutError, match="outside 0..67"):
        SiteRule({68: 1.0})


@settings(max_examples=40, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=20),
       n=st.integers(3, 9), seed=st.integers(0, 1000))
def test_polygon_and_polyline_helpers_match_brute_force(pts, n, seed):
    rng = np.random.default_rng(seed)
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    poly = np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(0.5, 1.5, (n, 1))
    P = np.array(pts)
    inside = inside_polygon(P, poly)
    ref = MplPath(poly).contains_points(P)
    on_edge = polyline_distance(P, poly, closed=True) < 1e-9
    assert np.array_equal(inside[~on_edge], ref[~on_edge])
    t = np.linspace(0, 1, 2001)[:, None]
    dense = np.vstack([poly[i] + t * (poly[(i + 1) % n] - poly[i]) for i in range(n)])
    brute = np.linalg.norm(P[:, None] - dense[None], axis=-1).min(1)
    d = polyline_distance(P, poly, closed=True)
    assert np.all(d <= brute + 1e-12) and np.all(brute - d < 5e-3)
