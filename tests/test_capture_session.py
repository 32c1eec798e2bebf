"""Session → curves: stabilisation, gaps, rig fills, flags, units, filtering, streaming = in memory."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
import pytest

from mocaptools import synth
from mocaptools.simulate import Dropout, Gaps, HeadMotion, Jitter, Misplacement, simulate
from mocaptools.session import (
    FILLED_FROM_RIG,
    HIGH_RESIDUAL,
    NO_POSE,
    SessionModel,
    SessionOptions,
    convert,
)
from mocaptools.curves import Curves
from mocaptools.errors import ConfigError, ReadError
from mocaptools.io.c3d import read_markers, write_markers
from mocaptools.layout.empirical import place
from mocaptools.markers import MarkerTake
from mocaptools.pose import matrix_to_euler
from mocaptools.solve.qp import box_qp


@pytest.fixture(scope="module")
def layout(sample_rig):
    """32 expression markers and 3 stabilisation markers (forehead, temples)."""
    return place("facerobot35-like", sample_rig)


@pytest.fixture(scope="module")
def model(sample_rig, layout):
    """Bounded least squares of the markers on the layout's point rig (a real, rig-aware solver)."""
    x0, D = layout.point_rig(sample_rig)
    expr = ~layout.stabilisation
    Df = D[:, expr].reshape(D.shape[0], -1)
    H = Df @ Df.T + 1e-8 * np.eye(D.shape[0])

    def predict(P: np.ndarray) -> np.ndarray:
        return box_qp(H, (P[:, expr].reshape(len(P), -1) - x0[expr].ravel()) @ Df.T)

    return SessionModel.from_rig(sample_rig, layout, predict, name="lsq")


@pytest.fixture(scope="module")
def curves(sample_rig):
    return synth.performance(sample_rig.shape_names, seconds=8, fps=30, seed=4)


def vertex_rms_mm(rig, W_true, W_est) -> float:
    d = rig.displacements(np.asarray(W_est) - np.asarray(W_true), dtype=np.float64)
    return float(np.sqrt((d**2).sum(-1).mean()) * 1e3)


def test_noise_free_take_solves_exactly(sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, rate=60)
    s = convert(take, model)
    assert s.curves.fps == 60 and s.curves.shape_names == sample_rig.shape_names
    assert vertex_rms_mm(sample_rig, truth.curves.weights, s.curves.weights) < 1e-3
    assert s.report["residual_mm"]["max"] < 0.01 and s.report["flagged"]["frames"] == 0
    # the pose is refitted to the solved face, exact to the solver's ridge (1e-8): 0.003° at most
    np.testing.assert_allclose(s.head.rotations, np.broadcast_to(np.eye(3), s.head.rotations.shape), atol=5e-5)
    assert np.abs(s.curves.channels["HeadYaw"]).max() < 5e-5


def test_head_motion_is_removed_and_recovered(sample_rig, layout, model, curves):
    still, truth0 = simulate(sample_rig, layout, curves, noise=[Jitter(0.05)], rate=60, seed=1)
    moving, truth = simulate(sample_rig, layout, curves, noise=[Jitter(0.05), HeadMotion(10, 20)], rate=60, seed=1)
    a, b = convert(still, model), convert(moving, model)
    ra = vertex_rms_mm(sample_rig, truth0.curves.weights, a.curves.weights)
    rb = vertex_rms_mm(sample_rig, truth.curves.weights, b.curves.weights)
    unsmoothed = convert(still, model, options=SessionOptions(smooth_pose=False))
    r0 = vertex_rms_mm(sample_rig, truth0.curves.weights, unsmoothed.curves.weights)
    # measured: still 0.0300 mm unsmoothed, 0.0261 smoothed; moving 0.0298 smoothed (0.0300 unsmoothed)
    assert rb < 1.1 * r0 and ra < 0.95 * r0  # a still head's poses gain most from the smoothing
    E = np.einsum("nji,njk->nik", b.head.rotations, truth.head.rotations)
    ang = np.degrees(np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.median(ang) < 0.1 and ang.max() < 0.5  # 3 stabilisation markers on skin that moves a little
    np.testing.assert_allclose(b.head.translations, truth.head.translations, atol=3e-4)
    yaw = np.degrees(b.curves.channels["HeadYaw"])
    assert 5 < np.ptp(yaw) < 25  # ±10° peak head turn, relative to the mean orientation
    assert b.report["stabilisation"]["markers"] == 3 and b.report["stabilisation"]["residual_mm"]["median"] < 0.2


def test_head_channels_are_the_angles_about_the_mean_head_orientation(sample_rig, layout, model, curves):
    take, _ = simulate(sample_rig, layout, curves, noise=[Jitter(0.05), HeadMotion(25, 20)], rate=60, seed=3)
    s = convert(take, model)
    R = s.head.rotations
    mean = Rotation.from_matrix(R).mean().as_matrix()
    want = matrix_to_euler(np.einsum("ji,njk->nik", mean, R), "YXZ")  # R = mean · rel: rel = meanᵀ R
    got = np.degrees(np.stack([s.curves.channels[k] for k in ("HeadYaw", "HeadPitch", "HeadRoll")], 1))
    assert np.ptp(got, 0).max() > 20  # the head turned: a product in the wrong order is degrees off
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_gaps_are_filled_and_dropouts_predicted_from_the_rig(sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[Jitter(0.05), Gaps(20, 15), Dropout(1), HeadMotion(5, 10)],
                           rate=60, seed=5)
    s = convert(take, model)
    g = s.report["gaps"]
    assert g["spline"] > 0 and g["rigid"] > 0
    dropped = truth.events["dropout"][0]
    assert g["from_rig"] >= take.n_frames  # the dropped marker, every frame
    assert ((s.flags & FILLED_FROM_RIG) > 0).all()
    clean = convert(MarkerTake(np.where(np.isnan(take.positions), truth.head.apply(truth.clean), take.positions),
                               take.labels, take.rate), model)
    r_gaps = vertex_rms_mm(sample_rig, truth.curves.weights, s.curves.weights)
    r_clean = vertex_rms_mm(sample_rig, truth.curves.weights, clean.curves.weights)
    assert r_gaps < 1.5 * r_clean + 0.01
    assert dropped in take.labels and s.report["labels"]["unmatched_layout"] == []


def test_markers_absent_from_the_capture_are_reported_not_flagged(sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[Jitter(0.05)], rate=60, seed=2)
    gone = [layout.labels[5], layout.labels[9]]
    s = convert(take.select([l for l in take.labels if l not in gone]), model)
    assert s.report["labels"]["unmatched_layout"] == gone
    assert s.report["flagged"]["frames"] == 0
    assert vertex_rms_mm(sample_rig, truth.curves.weights, s.curves.weights) < 0.2


def test_frames_without_a_pose_are_interpolated_and_flagged(sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[HeadMotion(6, 10)], rate=60, seed=3)
    P = take.positions.copy()
    P[100:104] = np.nan
    P[104:110, 2:] = np.nan  # two markers only: no fit possible
    s = convert(MarkerTake(P, take.labels, take.rate), model)
    lost = np.zeros(take.n_frames, dtype=bool)
    lost[100:110] = True
    np.testing.assert_array_equal((s.flags & NO_POSE) > 0, lost)
    assert np.isfinite(s.head.rotations).all() and np.isfinite(s.curves.weights).all()
    assert s.report["stabilisation"]["unfitted"] == 10
    assert s.report["flagged"]["ranges"] == [[100, 110]]
    assert np.isnan(s.residual_mm[100:110]).all() and np.isfinite(s.residual_mm[:100]).all()
    err = np.abs(s.curves.weights[100:110] - truth.curves.weights[100:110]).max()
    assert err < 0.1  # spline-filled markers in head coordinates


def test_residual_sees_a_misplaced_marker_and_flags_frames(sample_rig, layout, model, curves):
    take, _ = simulate(sample_rig, layout, curves, noise=[Misplacement(3.0)], rate=60, seed=6)
    s = convert(take, model, options=SessionOptions(flag_mm=0.2))
    clean, _ = simulate(sample_rig, layout, curves, rate=60)
    c = convert(clean, model)
    assert s.report["residual_mm"]["median"] > 20 * max(c.report["residual_mm"]["median"], 1e-4)
    assert (s.flags & HIGH_RESIDUAL).any() and not (c.flags & HIGH_RESIDUAL).any()
    assert s.report["flagged"]["by"]["marker-fit residual above the threshold"] == int(((s.flags & HIGH_RESIDUAL) > 0).sum())


def test_neutral_frames_calibrate_out_misplacement(sample_rig, layout, model):
    rest = Curves(np.zeros((60, sample_rig.n_shapes)), sample_rig.shape_names, 30.0)
    act = synth.performance(sample_rig.shape_names, seconds=4, fps=30, seed=9)
    curves = Curves(np.concatenate([rest.weights, act.weights]), sample_rig.shape_names, 30.0)
    take, truth = simulate(sample_rig, layout, curves, noise=[Misplacement(2.0), HeadMotion(5, 10)], seed=7)
    plain = convert(take, model)
    neutral = convert(take, model, options=SessionOptions(neutral_frames=30))
    assert neutral.report["residual_mm"]["median"] < 0.5 * plain.report["residual_mm"]["median"]
    assert vertex_rms_mm(sample_rig, truth.curves.weights, neutral.curves.weights) < \
        0.7 * vertex_rms_mm(sample_rig, truth.curves.weights, plain.curves.weights)
    placed = np.linalg.norm(truth.events["misplacement_mm"], axis=1)
    assert neutral.report["neutral"]["offset_mm"]["median"] == pytest.approx(np.median(placed), rel=0.3)


def test_filter_removes_jitter(sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[Jitter(0.3)], rate=120, seed=8)
    raw = convert(take, model, options=SessionOptions(smooth_pose=False))  # the weights' filter alone
    low = convert(take, model, options=SessionOptions(filter_hz=8.0, smooth_pose=False))
    assert vertex_rms_mm(sample_rig, truth.curves.weights, low.curves.weights) < \
        0.9 * vertex_rms_mm(sample_rig, truth.curves.weights, raw.curves.weights)
    rough = lambda W: np.abs(np.diff(W, 2, axis=0)).mean()  # noqa: E731
    assert rough(low.curves.weights) < 0.2 * rough(raw.curves.weights)
    assert low.curves.weights.min() >= 0 and low.curves.weights.max() <= 1
    with pytest.raises(ConfigError, match="half the capture rate"):
        convert(take, model, options=SessionOptions(filter_hz=70.0))


def test_streaming_from_c3d_matches_in_memory(tmp_path, sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves, noise=[Jitter(0.1), Gaps(15, 12), HeadMotion(5, 10)], rate=60,
                           seed=4)
    path = write_markers(take, tmp_path / "take.c3d")
    back = read_markers(path)  # float32 millimetres in the file
    # the pose smoothing chooses its smoothness per chunk: as accurate in chunks of 100 frames, not the same numbers
    whole, streamed = convert(back, model), convert(path, model, options=SessionOptions(chunk_frames=100))
    err = [vertex_rms_mm(sample_rig, truth.curves.weights, s.curves.weights) for s in (whole, streamed)]
    assert err[1] < 1.05 * err[0], err
    # float32 products of the pose refinement round differently in other chunk sizes: 1e-5, not 1e-12
    for opts, tol in ((SessionOptions(smooth_pose=False), 5e-5), (SessionOptions(filter_hz=6.0, smooth_pose=False), 1e-3)):
        whole = convert(back, model, options=opts)
        seen = []
        small = SessionOptions(**{**opts.__dict__, "chunk_frames": 100})
        streamed = convert(path, model, options=small, progress=lambda d, t: seen.append((d, t)))
        assert streamed.curves.n_frames == take.n_frames
        np.testing.assert_allclose(streamed.curves.weights, whole.curves.weights, atol=tol)
        np.testing.assert_array_equal(streamed.flags, whole.flags)
        assert seen[-1] == (take.n_frames, take.n_frames) and len(seen) == -(-take.n_frames // 100)


def test_units_are_checked_and_can_be_overridden(tmp_path, sample_rig, layout, model, curves):
    take, truth = simulate(sample_rig, layout, curves.slice(0, 60), rate=30)  # millimetre numbers in a file that says metres:
    wrong = MarkerTake(take.positions * 1e3, take.labels, take.rate, {"units": "m", "source": "wrong.c3d"})
    with pytest.raises(ReadError, match="wrong units"):
        convert(wrong, model)
    fixed = convert(wrong, model, options=SessionOptions(units="mm"))
    assert vertex_rms_mm(sample_rig, truth.curves.weights, fixed.curves.weights) < 1e-3


def test_units_override_of_a_file_equals_the_in_memory_one(tmp_path, sample_rig, layout, model, curves):
    """A C3D's units override is converted by the reader (the session never rescales): same curves as in memory."""
    from mocaptools.io.c3d import read_markers, write_markers

    take, truth = simulate(sample_rig, layout, curves.slice(0, 90), rate=30)
    path = tmp_path / "t.c3d"  # metre numbers in a file that says millimetres
    write_markers(MarkerTake(take.positions * 1e-3, take.labels, take.rate, {}), path)
    with pytest.raises(ReadError, match="wrong units"):
        convert(path, model)
    opts = SessionOptions(units="m", chunk_frames=32)
    from_file = convert(path, model, options=opts)
    in_memory = convert(read_markers(path), model, options=opts)
    np.testing.assert_allclose(from_file.curves.weights, in_memory.curves.weights, atol=1e-9)
    assert vertex_rms_mm(sample_rig, truth.curves.weights, from_file.curves.weights) < 1e-2
    assert from_file.report["units"] == {"declared": "mm", "override": "m"}
    with pytest.raises(ConfigError, match="units must be one of mm, cm, m"):
        convert(path, model, options=SessionOptions(units="inch"))


def test_nothing_to_solve(sample_rig, layout, model):
    empty = MarkerTake(np.full((20, len(layout), 3), np.nan), layout.labels, 60.0, {"source": "gone.c3d"})
    with pytest.raises(ReadError, match="gone.c3d: every sample of the 35 matched markers is missing"):
        convert(empty, model)
    with pytest.raises(ConfigError, match="flag_mm"):
        convert(empty, model, options=SessionOptions(flag_mm=0))


def test_a_calibrated_head_band_session_solves(sample_rig):
    """Foreign layout with a rigid head band: calibrate, train on it, solve; the band carries the head pose."""
    from mocaptools.session.calibrate import calibrate
    from mocaptools.layout.geometry import vertex_normals
    from mocaptools.solve.model import train_model

    placed = place("facerobot35-like", sample_rig)
    face = placed.subset([m.name for m in placed.markers if m.role == "expression"])  # 32 markers, no stabilisation
    top = sample_rig.regions["face"][np.argsort(sample_rig.neutral[sample_rig.regions["face"], 1])[-300:]]
    pick = top[[0, 100, 200, 299]]
    band = sample_rig.neutral[pick] + vertex_normals(sample_rig)[pick] * 0.015
    rest = np.zeros((40, sample_rig.n_shapes))
    act = synth.performance(sample_rig.shape_names, seconds=5, fps=30, seed=2).weights
    curves = Curves(np.vstack([rest, act]), sample_rig.shape_names, 30.0)
    take, truth = simulate(sample_rig, face, curves, noise=[HeadMotion(8, 15), Jitter(0.03)], rate=60, seed=4)
    P = np.concatenate([take.positions, truth.head.apply(band)], axis=1)
    session = MarkerTake(P, take.labels + ["B1", "B2", "B3", "B4"], take.rate, {"source": "band.c3d"})
    cal = calibrate(session, sample_rig, frame=20)  # a frame of the neutral start
    lay = cal.layout
    stab = [m.name for m in lay.markers if m.role == "stabilisation"]
    assert {"B1", "B2", "B3", "B4"} <= set(stab)  # the band, and skin the take and the rig (< 1 mm) leave still
    rom = synth.rom(sample_rig.shape_names, seconds=30, fps=30)
    model = SessionModel.from_model(train_model(sample_rig, lay, rom, solver="lsq"), sample_rig)
    assert model.skin.tolist() == [n not in stab for n in lay.labels]
    s = convert(session, model)
    assert s.report["stabilisation"]["markers"] == len(stab) and s.report["stabilisation"]["residual_mm"]["median"] < 0.5
    assert vertex_rms_mm(sample_rig, truth.curves.weights, s.curves.weights) < 0.1
    # the head comes out in the rig's frame, the calibration's similarity S applied: R = S R_true C, C constant
    Rs = cal.similarity.rotation
    E = Rotation.from_matrix(np.einsum("nji,jk,nkl->nil", truth.head.rotations, Rs.T, s.head.rotations))
    assert np.degrees((E * E.mean().inv()).magnitude()).max() < 0.3


@pytest.mark.parametrize("columns, dtype", [(60, np.int8), (126, np.int8), (127, np.int16), (40_000, np.int32)])
def test_the_assignment_is_kept_in_the_smallest_int_that_holds_every_column(columns, dtype):
    from mocaptools.session.stream import _Accumulator

    acc = _Accumulator(10, 3, 4, columns)
    assert not hasattr(acc, "assign")  # nothing made before the first results: the workers fork without the pages
    acc.grow(5)  # the first room is for every declared frame
    assert acc.n == 10 and acc.assign.dtype == dtype and (acc.assign == -1).all()
    acc.assign[:] = columns - 1  # the largest column fits
    assert (acc.assign == columns - 1).all()
    acc.grow(12)
    assert acc.assign.dtype == dtype and acc.assign.shape == (12, 4) and (acc.assign[10:] == -1).all()
