"""Empirical layouts: the STAR reconstructions and the MAN procedure on every rig with 68 landmarks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from mocaptools.errors import LayoutError
from mocaptools.layout import Layout
from mocaptools.layout.empirical import SPACING_TOLERANCE_MM, check_layout_spacing, definition, names, place, prune
from mocaptools.layout.geometry import face_frame
from mocaptools.layout.greedy import point_basis
from mocaptools.rig import Rig
from mocaptools.sample import make_sample_rig

COUNTS = {"mpeg4-53": 53, "facerobot35-like": 35, "signcom41-like": 41, "sign3d60-like": 60,
          "man62-like": 62, "man46-like": 46, "man30-like": 30, "man15-like": 15}
STAB = {"facerobot35-like": 3, "signcom41-like": 3, "sign3d60-like": 3}


def test_bundled_definitions_state_their_counts_and_a_note_per_marker():
    assert set(COUNTS) <= set(names())
    for name in names():
        d = definition(name)
        assert d.n_markers == COUNTS[name]
        assert d.description and d.min_spacing_mm > 0
        for m in d.markers:
            assert m.note, (name, m.name)


def _check_layout(name: str, lay: Layout, rig) -> None:
    assert len(lay) == COUNTS[name] and lay.name == name
    assert int(lay.stabilisation.sum()) == STAB.get(name, 0)
    by = {m.name: m for m in lay.markers}
    for m in lay.markers:
        if m.mirror:
            assert by[m.mirror].mirror == m.name
    gap = pdist(lay.positions(rig)).min() * 1e3
    assert gap >= definition(name).min_spacing_mm - SPACING_TOLERANCE_MM


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_every_layout_fits_the_sample_rig_with_its_count_and_spacing(sample_rig, name):
    _check_layout(name, place(name, sample_rig), sample_rig)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_layout_fits_other_sample_actors(seed):
    """Seed 3 puts two markers 0.01 mm inside the 4 and 8 mm rules: forgiven (placement by hand is ~1 mm)."""
    rig = make_sample_rig(seed=seed)
    for name in sorted(COUNTS):
        _check_layout(name, place(name, rig), rig)


@pytest.mark.parametrize("actor", ["actor_A", "actor_B", "actor_C", "actor_D"])
def test_every_layout_fits_every_ict_actor(shared_data, actor):
    from mocaptools.io import read_rig

    rig = read_rig(shared_data / "ict-facekit" / f"{actor}.glb")
    for name in sorted(COUNTS):
        lay = place(name, rig)
        _check_layout(name, lay, rig)
        assert np.isin([m.vertex for m in lay.markers], rig.regions["face"]).all()


@pytest.mark.parametrize("name", ["mpeg4-53", "facerobot35-like", "signcom41-like", "sign3d60-like", "man62-like"])
def test_mirror_partners_mirror_each_other_on_the_symmetric_sample_rig(sample_rig, name):
    lay = place(name, sample_rig)
    f = face_frame(sample_rig)
    P = dict(zip(lay.labels, lay.positions(sample_rig)))
    pairs = 0
    for m in lay.markers:
        if m.mirror:
            assert np.linalg.norm(f.reflect(P[m.name]) - P[m.mirror]) < 2e-3, m.name
            pairs += 1
        else:
            assert abs(f.side(P[m.name])) < 2e-3, m.name  # an unpaired marker sits on the midline
    assert pairs >= len(lay) // 2


def test_man_sets_are_nested_symmetric_and_pruned_by_the_documented_rule(sample_rig):
    sets = {n: place(f"man{n}-like", sample_rig) for n in (62, 46, 30, 15)}
    for big, small in ((62, 46), (46, 30), (30, 15)):
        assert set(sets[small].labels) <= set(sets[big].labels)
        assert sets[small].provenance["pruned_from"] == f"man{big}-like"
        assert len(sets[small].provenance["removed"]) == big - small
    # the first unit removed from the pool is the one whose loss of log det is smallest
    pool = sets[62]
    A = point_basis(sample_rig, pool)
    r = A.shape[-1]
    full = np.linalg.slogdet(A.reshape(-1, r).T @ A.reshape(-1, r) + 0.1 * np.eye(r))[1]
    idx = {m.name: i for i, m in enumerate(pool.markers)}
    losses = {}
    for m in pool.markers:
        group = sorted({idx[m.name], idx.get(m.mirror, idx[m.name])})
        keep = np.setdiff1d(np.arange(len(pool)), group)
        U = A[keep].reshape(-1, r)
        losses[tuple(group)] = full - np.linalg.slogdet(U.T @ U + 0.1 * np.eye(r))[1]
    first = prune(pool, sample_rig, 60).provenance["removed"]
    best = min(losses, key=lambda g: losses[g] / len(g))
    assert sorted(idx[n] for n in first[: len(best)]) == list(best)
    assert len(first) == 2


def test_rig_without_landmarks_is_one_clear_error(sample_rig):
    flat = Rig(sample_rig.neutral, np.empty((0, 3), dtype=np.int64), sample_rig.deltas, sample_rig.shape_names,
               {}, {}, "flat")
    with pytest.raises(LayoutError, match=r"rig 'flat' has no 68 landmarks and they cannot be carried over"):
        place("facerobot35-like", flat)
    with pytest.raises(LayoutError, match="unknown empirical layout 'facerobot32'.*facerobot35-like"):
        place("facerobot32", sample_rig)


def test_spacing_rule_and_bad_definition_files_are_reported(sample_rig, tmp_path):
    lay = place("mpeg4-53", sample_rig)
    with pytest.raises(LayoutError, match=r"markers 'FP.*' and 'FP.*' are \d+\.\d\d mm apart, below the layout's own 10 mm rule"):
        check_layout_spacing(lay, sample_rig, 10.0)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\nn_markers = 2\nmin_spacing_mm = 5\n[[marker]]\nname = "a"\nat = { 30 = 1.0 }\nnote = "x"\n')
    with pytest.raises(LayoutError, match="bad.toml: defines 1 markers but states n_markers = 2"):
        definition(str(bad))
    worse = tmp_path / "worse.toml"
    worse.write_text('name = "w"\nn_markers = 1\nmin_spacing_mm = 5\n[[marker]]\nname = "a"\nat = { 99 = 1.0 }\n')
    with pytest.raises(LayoutError, match=r"worse.toml: marker #1 \(a\): landmark ids \[99\]"):
        definition(str(worse))
    broken = tmp_path / "broken.toml"
    broken.write_text("name = [\n")
    with pytest.raises(LayoutError, match="broken.toml: not a readable layout definition"):
        definition(str(broken))


def test_custom_definition_file_places_and_mirrors(sample_rig, tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "mine"\nn_markers = 3\nmin_spacing_mm = 10\n'
        '[[marker]]\nname = "tip"\nat = { 30 = 1.0 }\nnote = "nose tip"\n'
        '[[marker]]\nname = "R_corner"\nmirror = "L_corner"\nat = { 48 = 1.0 }\nnote = "right mouth corner"\n'
    )
    lay = place(str(path), sample_rig)
    assert lay.labels == ["tip", "R_corner", "L_corner"]
    assert lay.markers[2].note == "right mouth corner (mirror of R_corner)"
    L = sample_rig.landmark_positions()
    np.testing.assert_allclose(lay.positions(sample_rig), L[[30, 48, 54]], atol=1e-9)
