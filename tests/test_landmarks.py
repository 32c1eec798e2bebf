"""Landmarks carried over from the sample rig onto rigs without them (mocaptools.landmarks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from optional import missing
from scipy.spatial.transform import Rotation

from mocaptools.cli.main import cli
from mocaptools.io import read_rig
from mocaptools.landmarks import LANDMARKS, SIDE_ANGLES_DEG, SIDE_LANDMARKS, transfer_landmarks, with_landmarks
from mocaptools.layout import empirical
from mocaptools.rig import Rig
from mocaptools.sample import make_sample_rig

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ict-facekit"


def _bare(rig: Rig, name: str = "bare") -> Rig:
    return Rig(rig.neutral, rig.triangles, rig.deltas, rig.shape_names, {}, {}, name)


def _errors_mm(rig: Rig, ids: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(rig.neutral[ids] - rig.neutral[truth], axis=1) * 1e3


#: Every landmark but the jaw contour's side, which goes onto the outline seen from the front.
KEPT = np.setdiff1d(np.arange(68), SIDE_LANDMARKS)


def _assert_on_the_frontal_outline(rig: Rig, ids: np.ndarray) -> None:
    """The jaw contour's side of ``ids`` (a y-up, +z-facing rig) on the face's outline seen from the front: skin
    turned over 75° from the view, in the 68-point convention's directions from the eyes' centre (within 3°)."""
    P = rig.neutral[ids]
    d = P[SIDE_LANDMARKS] - P[36:48].mean(0)
    below = np.degrees(np.arctan2(-d[:, 1], np.abs(d[:, 0])))
    want = np.array([SIDE_ANGLES_DEG[min(k, 16 - k)] for k in SIDE_LANDMARKS])
    turned = np.degrees(np.arccos(rig.trimesh().vertex_normals[ids[SIDE_LANDMARKS], 2]))
    assert np.abs(below - want).max() < 3.0 and turned.min() > 75.0, (below - want, turned)


def test_the_sample_rig_onto_itself_gets_its_own_landmarks_and_regions(sample_rig):
    t = transfer_landmarks(_bare(sample_rig))
    np.testing.assert_array_equal(t.landmarks[KEPT], sample_rig.landmarks[LANDMARKS][KEPT])
    # the sample's own contour side sits on the front of its jaw (skin 70-77° from the view), not the outline
    _assert_on_the_frontal_outline(sample_rig, t.landmarks)
    assert t.scale == pytest.approx(1.0, abs=1e-6) and t.fit_mm < 0.01
    for name in ("face", "mouth", "nose", "jaw"):
        got, want = set(t.regions[name].tolist()), set(sample_rig.regions[name].tolist())
        assert len(got & want) >= 0.99 * len(got | want), name
    assert "eyelid_margin" not in t.regions  # derived from the landmarks by the layout constraints


def test_another_topology_in_centimetres_turned_and_standing_gets_the_same_landmarks():
    # another actor on another mesh, as an avatar exports it: cm, turned 25°, head 1.6 m up
    actor = make_sample_rig(n_vertices_hint=1600, seed=4)
    R = Rotation.from_euler("y", 25, degrees=True).as_matrix()
    moved = Rig(100 * (actor.neutral @ R.T) + [3.0, 160.0, -20.0], actor.triangles,
                (100 * actor.deltas.astype(np.float64)) @ R.T, actor.shape_names, {}, {}, "avatar")
    plain, turned = transfer_landmarks(_bare(actor)), transfer_landmarks(moved)
    assert turned.scale == pytest.approx(100 * plain.scale, rel=0.01)
    err = _errors_mm(actor, plain.landmarks, actor.landmarks[LANDMARKS])[KEPT]
    # mostly the very vertex; a coarse mesh's neighbour vertex (up to 15 mm apart on the jaw) elsewhere
    assert err.mean() < 2.0 and np.median(err) == 0.0 and err.max() < 15.0, err.round(1)
    _assert_on_the_frontal_outline(actor, plain.landmarks)
    same = _errors_mm(actor, turned.landmarks, plain.landmarks)
    assert np.median(same) == 0.0 and same.max() < 3.0


def test_with_landmarks_keeps_a_rigs_own_sets_and_fills_the_gaps(sample_rig):
    own = Rig(sample_rig.neutral, sample_rig.triangles, sample_rig.deltas, sample_rig.shape_names, {},
              {"face": np.arange(10)}, "own")
    with_landmarks(own)
    assert own.landmarks[LANDMARKS].shape == (68,) and own.regions["face"].tolist() == list(range(10))
    assert "mouth" in own.regions and own.meta["landmarks_transferred"]["template"] == "sample rig"
    before = dict(sample_rig.landmarks)
    assert with_landmarks(sample_rig) is sample_rig and sample_rig.landmarks.keys() == before.keys()


def test_a_mesh_that_is_no_face_is_one_clear_error_and_keeps_the_bounds_mirror():
    from gltf_helpers import grid_rig

    from mocaptools.errors import LayoutError, MocapError
    from mocaptools.layout.geometry import mirror_frame

    tiny = grid_rig()
    with pytest.raises(MocapError, match="rig 'tiny': the sample head does not fit this mesh"):
        transfer_landmarks(tiny)
    with pytest.raises(LayoutError, match="rig 'tiny' has no 68 landmarks and they cannot be carried over"):
        empirical.place("mpeg4-53", tiny)
    lo, hi = tiny.bounds()
    np.testing.assert_allclose(mirror_frame(tiny).plane_point, 0.5 * (lo + hi))
    assert LANDMARKS not in tiny.landmarks


def test_a_failed_transfer_is_not_tried_again_on_the_same_mesh(monkeypatch):
    from gltf_helpers import grid_rig

    from mocaptools import landmarks as lm
    from mocaptools.errors import LayoutError
    from mocaptools.layout.geometry import ensure_landmarks

    calls = []
    real = lm.transfer_landmarks
    monkeypatch.setattr(lm, "transfer_landmarks", lambda rig, template=None: calls.append(rig.name) or real(rig, template))
    tiny = grid_rig()
    errors = []
    for _ in range(3):
        with pytest.raises(LayoutError, match="rig 'tiny' has no 68 landmarks and they cannot be carried over") as e:
            ensure_landmarks(tiny)
        errors.append(str(e.value))
    assert calls == ["tiny"] and len(set(errors)) == 1
    tiny.neutral = tiny.neutral * 2.0  # another mesh: tried again
    with pytest.raises(LayoutError):
        ensure_landmarks(tiny)
    assert calls == ["tiny", "tiny"]


def _cut_open(rig: Rig) -> Rig:
    """``rig`` without landmarks, its eyes and mouth cut open as a face mesh usually is (eyeballs and mouth
    are other meshes): the triangles whose centre is, seen from the front, inside an eye's six landmarks or
    the inner lips' eight."""
    from matplotlib.path import Path as Polygon

    L, centres = rig.landmark_positions(), rig.neutral[rig.triangles].mean(1)
    keep = np.ones(rig.n_triangles, dtype=bool)
    for ring in (range(36, 42), range(42, 48), range(60, 68)):
        keep &= ~(Polygon(L[list(ring), :2]).contains_points(centres[:, :2]) & (centres[:, 2] > 0))
    return Rig(rig.neutral, rig.triangles[keep], rig.deltas, rig.shape_names, {}, {}, "cut")


def test_eyes_and_inner_lips_come_from_the_openings_of_a_cut_open_face_turned_or_not():
    actor = make_sample_rig(n_vertices_hint=5000, seed=9)  # other proportions, other topology
    cut = _cut_open(actor)
    assert cut.n_triangles < actor.n_triangles
    truth = actor.landmarks[LANDMARKS]
    closed, opened = transfer_landmarks(_bare(actor)), transfer_landmarks(cut)
    features = np.r_[36:48, 60:68]
    before = _errors_mm(actor, closed.landmarks, truth)[features]
    after = _errors_mm(actor, opened.landmarks, truth)[features]
    # measured: eyes 1.99 -> 1.04 mm mean, inner lips 1.09 -> 0.00 mm (registration alone -> the cut)
    assert after.mean() < 0.8 * before.mean() and after.mean() < 1.2, (before.round(1), after.round(1))
    np.testing.assert_array_equal(opened.landmarks[60:68], truth[60:68])
    R = Rotation.from_euler("y", 25, degrees=True).as_matrix()
    turned = Rig(100 * (cut.neutral @ R.T) + [3.0, 160.0, -20.0], cut.triangles,
                 (100 * cut.deltas.astype(np.float64)) @ R.T, cut.shape_names, {}, {}, "avatar")
    np.testing.assert_array_equal(transfer_landmarks(turned).landmarks, opened.landmarks)


def _ict(name: str) -> Path:
    path = ICT / f"{name}.glb"
    if not path.exists():
        missing("shared", f"{path} not found (ICT-FaceKit rigs in ../shared/data)")
    return path


@pytest.mark.parametrize("name", ["generic", "actor_A", "actor_B", "actor_C", "actor_D"])
def test_ict_rigs_get_landmarks_near_their_own(name):
    rig = read_rig(_ict(name))
    truth = rig.landmarks.pop(LANDMARKS)
    t = transfer_landmarks(rig)
    err = _errors_mm(rig, t.landmarks, truth)
    # measured (bench_landmarks.py): eyes 36-47 1.2-1.7 mm mean, 3.2-4.4 max, inner lips 60-67 1.1-1.5 / 1.9-4.0
    # (on the eye and mouth openings); 17-67 1.9-2.7 / 4.3-8.5; the jaw contour's side (0-3, 13-16) on the frontal
    # outline 5.1-10.0 / 9.3-14.5 (11-16 mean on the registration's vertices); all 68 2.84-3.76 / 9.3-14.5
    # (the 3 / 8 mm is met by the mean on generic only)
    assert err[36:48].mean() < 2.0 and err[36:48].max() < 5.0, err.round(1)
    assert err[60:68].mean() < 2.0 and err[60:68].max() < 4.5, err.round(1)
    assert err[17:].mean() < 3.2 and err[17:].max() < 9.5, err.round(1)
    assert err[4:13].mean() < 8.0 and err[SIDE_LANDMARKS].mean() < 11.0, err.round(1)
    assert err.mean() < 4.2 and err.max() < 16.0, err.round(1)
    assert t.fit_mm < 1.0


def _layout_gaps_mm(name: str, rig: Rig, bare: Rig) -> tuple[np.ndarray, int]:
    """Distances (mm) between the markers of the same name placed on both rigs, and the marker count."""
    a, b = empirical.place(name, rig), empirical.place(name, bare)
    pa, pb = dict(zip(a.labels, a.positions(rig))), dict(zip(b.labels, b.positions(bare)))
    common = sorted(set(pa) & set(pb))
    return np.array([np.linalg.norm(pa[k] - pb[k]) * 1e3 for k in common]), len(pa)


def test_star_and_man_layouts_on_a_landmark_free_actor_sit_near_those_from_its_landmarks():
    rig = read_rig(_ict("actor_A"))
    bare = read_rig(_ict("actor_A"))
    bare.landmarks.clear()
    bare.regions.clear()
    gaps = {}
    for name in empirical.names():
        d, n = _layout_gaps_mm(name, rig, bare)
        # MAN sets are pruned on each rig (D-optimal on its motion): a pair or two may differ (man15-like: 11 of 15)
        assert len(d) >= 0.7 * n, name
        gaps[name] = float(d.mean())
    # measured: STAR sets 2.76-3.23 mm per marker on average, MAN sets 1.41-3.23 mm on the markers both keep (the
    # jaw angles, 4 and 12, at 14.3 mm: the 3 mm is met by mpeg4-53, signcom41-like, man15-like, man30-like)
    assert max(gaps.values()) < 3.5 and np.mean(list(gaps.values())) < 3.1, gaps
    assert "face" in bare.regions and bare.meta["landmarks_transferred"]["fit_mm"] < 1.0


def test_rig_landmarks_command_writes_the_whole_avatar_with_them(tmp_path):
    avatar = Path(__file__).resolve().parents[1] / "samples" / "sample_avatar.glb"
    out = tmp_path / "with_landmarks.glb"
    res = CliRunner().invoke(cli, ["rig", "landmarks", str(avatar), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "carried multipie68 over from the sample rig" in res.output
    rig = read_rig(out)
    np.testing.assert_array_equal(rig.landmarks[LANDMARKS][KEPT], make_sample_rig().landmarks[LANDMARKS][KEPT])
    assert {"face", "stabilisation"} <= set(rig.regions)
    assert read_rig(out, mesh="Teeth").landmarks == {}  # the sets sit in the head mesh's extras
    res = CliRunner().invoke(cli, ["rig", "landmarks", str(out), "-o", str(out)])
    assert res.exit_code == 1 and "refusing to overwrite an input file" in res.output
