"""Calibration for a foreign layout: similarity fit, markers put back on the skin, head bands, neutral frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocaptools.simulate import HeadMotion, Jitter, Misplacement, simulate
from mocaptools.session.calibrate import (
    OFFSETS_KEY,
    Similarity,
    calibrate,
    marker_rig,
    neutral_frame,
    read_correspondences,
    umeyama,
)
from mocaptools.curves import Curves
from mocaptools.errors import LayoutError, ReadError
from mocaptools.layout.core import Layout, vertex_markers
from mocaptools.layout.geometry import vertex_normals
from mocaptools.markers import MarkerTake

SCALE = 1.05  # the actor is 5 % larger than the rig
WORLD = Rotation.from_euler("xyz", [80, 30, -120], degrees=True).as_matrix()  # a z-up capture volume, say
ORIGIN = np.array([0.8, -0.4, 1.5])


@pytest.fixture(scope="module")
def layout(sample_rig):
    rng = np.random.default_rng(7)
    return vertex_markers(sample_rig, rng.choice(sample_rig.regions["face"], 30, replace=False), name="foreign30", prefix="F")


def quiet_curves(rig, n: int = 240, seed: int = 0) -> Curves:
    """Mostly neutral, with a few expression bursts (a face at rest most of the time)."""
    rng = np.random.default_rng(seed)
    W = np.zeros((n, rig.n_shapes))
    for _ in range(4):
        a = int(rng.integers(0, n - 30))
        W[a : a + 30, rng.choice(rig.n_shapes, 3, replace=False)] = rng.uniform(0.3, 1.0, 3)
    return Curves(W, rig.shape_names, 60.0)


def head_band(rig, n: int = 3, lift_mm: float = 14.0) -> np.ndarray:
    """Rigid points ``lift_mm`` off the skin above the top of the face (a head band)."""
    face = rig.regions["face"]
    top = face[np.argsort(rig.neutral[face, 1])[-400:]]
    pick = top[np.linspace(0, top.size - 1, n).astype(int)]
    return rig.neutral[pick] + vertex_normals(rig)[pick] * lift_mm * 1e-3


def capture(rig, layout, *, misplacement=1.0, band=None, seed=3):
    curves = quiet_curves(rig, seed=seed)
    take, truth = simulate(rig, layout, curves, noise=[Misplacement(misplacement), HeadMotion(15, 20), Jitter(0.03)], seed=seed)
    P = take.positions
    labels = list(take.labels)
    if band is not None:
        P = np.concatenate([P, truth.head.apply(band)], axis=1)
        labels += [f"BAND{i}" for i in range(len(band))]
    centre = np.nanmean(P.reshape(-1, 3), axis=0)
    world = SCALE * (P - centre) @ WORLD.T + ORIGIN
    return MarkerTake(world, labels, take.rate, {"source": "foreign.c3d"}), truth


def test_recovers_misplaced_markers_under_head_motion_and_scale(sample_rig, layout):
    take, truth = capture(sample_rig, layout)
    cal = calibrate(take, sample_rig)
    assert cal.similarity.scale == pytest.approx(1 / SCALE, rel=2e-3)
    assert truth.curves.weights[cal.frame].max() < 0.05  # a neutral frame was chosen
    placed = truth.events["placed_layout"].positions(sample_rig)  # where the markers really are on the skin
    err = np.linalg.norm(cal.layout.positions(sample_rig) - placed, axis=1) * 1e3
    assert np.median(err) < 0.5 and err.max() < 1.5
    assert cal.layout.labels == take.labels and cal.fit_rms_mm < 0.2
    # markers land where they were glued, not where the layout meant them (1 mm misplacement)
    designed = layout.positions(sample_rig)
    assert np.median(np.linalg.norm(designed - placed, axis=1) * 1e3) > 2 * np.median(err)


def test_head_band_markers_become_rigid_stabilisation_markers(sample_rig, layout):
    band = head_band(sample_rig)
    take, truth = capture(sample_rig, layout, misplacement=0.5, band=band)
    cal = calibrate(take, sample_rig)
    lay = cal.layout
    stab = [m.name for m in lay.markers if m.role == "stabilisation"]
    # the band is rigid with the head; so are the skin markers this quiet take never moves, where the rig
    # moves them less than 1 mm: all of them are the head group, with rigid offsets
    assert {"BAND0", "BAND1", "BAND2"} <= set(stab) == set(lay.provenance[OFFSETS_KEY])
    assert set(lay.provenance["head"]["markers"]) == set(stab)
    assert all("head marker" in m.note for m in lay.markers if m.name in stab)
    x0, D, skin = marker_rig(lay, sample_rig)
    assert skin.tolist() == [n not in stab for n in lay.labels]
    band_rows = [lay.labels.index(f"BAND{i}") for i in range(3)]
    np.testing.assert_allclose(x0[band_rows], band, atol=1e-3)  # back at their rigid positions (1 mm)
    assert np.abs(D[:, ~skin]).max() == 0.0
    skin_stab = [i for i, n in enumerate(lay.labels) if n in stab and not n.startswith("BAND")]
    assert np.linalg.norm(lay.point_rig(sample_rig)[1][:, skin_stab], axis=-1).max() <= 1e-3
    assert cal.distance_mm["BAND0"] == pytest.approx(14.0, abs=1.5)


def test_quasi_rigid_skin_markers_stand_in_for_missing_stabilisation(sample_rig, layout):
    take, truth = capture(sample_rig, layout, misplacement=0.5)
    rest = int(np.flatnonzero(truth.curves.weights.max(1) == 0)[0])
    one = MarkerTake(take.positions[rest : rest + 1], take.labels, take.rate, dict(take.meta))  # no motion to read
    lay = calibrate(one, sample_rig).layout
    assert lay.provenance["head"]["markers"] == []
    stab = lay.stabilisation
    assert stab.sum() == 3 and not lay.provenance[OFFSETS_KEY]
    motion = np.linalg.norm(lay.point_rig(sample_rig)[1], axis=-1).max(0)
    assert motion[stab].max() <= motion[~stab].min() + 1e-12  # the least-moving markers were chosen
    assert motion[stab].max() <= 3e-3


def test_calibrated_layout_survives_a_json_round_trip(tmp_path, sample_rig, layout):
    take, _ = capture(sample_rig, layout, band=head_band(sample_rig))
    lay = calibrate(take, sample_rig).layout
    back = Layout.load(lay.save(tmp_path / "cal.json"))
    for a, b in zip(marker_rig(lay, sample_rig), marker_rig(back, sample_rig)):
        np.testing.assert_allclose(a, b)


def test_landmark_correspondences(tmp_path, sample_rig):
    lm = sample_rig.landmarks["multipie68"]
    ids = [8, 30, 36, 45, 48, 54, 19, 24, 33, 51, 57, 27]
    lay = vertex_markers(sample_rig, lm[ids], name="lm", prefix="LM")
    take, truth = capture(sample_rig, lay, misplacement=0.3)
    path = tmp_path / "corr.json"
    path.write_text(json.dumps({"LM01": 8, "LM02": "landmark:30", "LM03": {"landmark": 36}, "LM04": f"vertex:{lm[45]}"}))
    pairs = read_correspondences(path, sample_rig)
    assert pairs == {"LM01": lm[8], "LM02": lm[30], "LM03": lm[36], "LM04": lm[45]}
    cal = calibrate(take, sample_rig, correspondences=pairs, frame=0)
    assert cal.layout.provenance["alignment"] == "correspondences" and cal.frame == 0
    err = np.linalg.norm(cal.layout.positions(sample_rig) - truth.events["placed_layout"].positions(sample_rig), axis=1)
    assert err.max() * 1e3 < 1.5


def test_bad_correspondence_files(tmp_path, sample_rig):
    cases = {
        "[1, 2]": "must be a JSON object",
        '{"A": "vertex:99999999"}': "outside the rig's",
        '{"A": 70}': "landmark 70 is outside",
        '{"A": "ear"}': "not a landmark index",
        '{"A": "bone:3"}': "unknown correspondence kind",
        "{": "not a JSON correspondence file",
    }
    for i, (text, msg) in enumerate(cases.items()):
        p = tmp_path / f"c{i}.json"
        p.write_text(text)
        with pytest.raises(ReadError, match=msg):
            read_correspondences(p, sample_rig)


def test_errors_name_the_problem(sample_rig, layout):
    take, _ = capture(sample_rig, layout)
    with pytest.raises(LayoutError, match="outside the take's"):
        calibrate(take, sample_rig, frame=take.n_frames)
    with pytest.raises(LayoutError, match="does not have"):
        calibrate(take, sample_rig, correspondences={"nope": 1, "F01": 2, "F02": 3})
    metres_as_mm = MarkerTake(take.positions * 1000, take.labels, take.rate, dict(take.meta))
    with pytest.raises(LayoutError, match="units wrong"):
        calibrate(metres_as_mm, sample_rig)
    empty = MarkerTake(np.full((5, 4, 3), np.nan), list("ABCD"), 60.0)
    with pytest.raises(LayoutError, match="no frame sees 3 markers"):
        calibrate(empty, sample_rig)


def test_neutral_frame_ignores_rigid_motion(sample_rig, layout):
    take, truth = capture(sample_rig, layout, misplacement=0.0)
    f = neutral_frame(take)
    assert truth.curves.weights[f].max() < 0.05
    # a missing sample keeps that frame out when others see every marker
    P = take.positions.copy()
    P[f, 0] = np.nan
    g = neutral_frame(MarkerTake(P, take.labels, take.rate))
    assert g != f and truth.curves.weights[g].max() < 0.05


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 2.0), st.booleans())
def test_umeyama_recovers_a_similarity(seed, scale, weighted):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(12, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    w = rng.uniform(0.2, 1.0, 12) if weighted else None
    sim = umeyama(X, Similarity(scale, R, t).apply(X), w)
    assert sim.scale == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(sim.rotation, R, atol=1e-9)
    np.testing.assert_allclose(sim.translation, t, atol=1e-9)


def test_umeyama_refuses_degenerate_points():
    with pytest.raises(LayoutError, match="collinear"):
        umeyama(np.outer(np.arange(5), [1.0, 0, 0]), np.outer(np.arange(5), [0, 1.0, 0]))
    with pytest.raises(LayoutError, match="at least 3"):
        umeyama(np.eye(3)[:2], np.eye(3)[:2])


def test_calibration_frames_read_a_subsample_in_chunks(tmp_path, sample_rig, layout):
    from mocaptools.session.calibrate import calibration_frames
    from mocaptools.io.c3d import read_markers, write_markers

    take, _ = capture(sample_rig, layout)
    path = write_markers(take, tmp_path / "t.c3d")
    full = read_markers(path)
    sub, idx = calibration_frames(path, max_frames=50, chunk_frames=37)
    step = -(-take.n_frames // 50)
    np.testing.assert_array_equal(idx, np.arange(0, take.n_frames, step))
    np.testing.assert_array_equal(sub.positions, full.positions[idx])
    one, at = calibration_frames(path, frame=101, chunk_frames=37)
    assert at.tolist() == [101] and one.n_frames == 1 and one.labels == full.labels
    with pytest.raises(LayoutError, match="outside the take's 240 frames"):
        calibration_frames(path, frame=240)
