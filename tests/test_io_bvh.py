"""One-joint BVH of head motion: round trips (property-based), channel conventions, bad files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocaptools.pose import RigidMotion, euler_to_matrix
from mocaptools.errors import ReadError, WriteError
from mocaptools.io import find
from mocaptools.io.bvh import read_head_bvh, safe_order, write_head_bvh


def _random_rotations(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


quats = arrays(np.float64, st.tuples(st.integers(1, 8), st.just(4)), elements=st.floats(-1, 1)).filter(
    lambda q: (np.linalg.norm(q, axis=1) > 0.1).all())


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=quats, order=st.sampled_from(["ZXY", "YXZ"]), units=st.sampled_from(["cm", "mm"]),
       scale=st.floats(0.0, 2.0), rate=st.sampled_from([24.0, 30.0, 59.94, 120.0, 1000.0]))
def test_round_trip(tmp_path, q, order, units, scale, rate):
    R = _random_rotations(q)
    t = np.linspace(-1, 1, 3 * len(q)).reshape(-1, 3) * scale
    m = RigidMotion(R, t, rate)
    back = read_head_bvh(write_head_bvh(m, tmp_path / f"h_{order}_{units}.bvh", units=units, order=order), units=units)
    np.testing.assert_allclose(back.rotations, R, atol=1e-7)
    np.testing.assert_allclose(back.translations, t, atol=1e-8)
    assert back.rate == pytest.approx(rate, rel=1e-12)
    assert back.meta["order"] == order and back.meta["joint"] == "Head"


def test_channel_convention(tmp_path):
    # ZXY channels: R = Rz @ Rx @ Ry, values in channel order; positions in centimetres
    m = RigidMotion.from_euler([[30.0, 10.0, -20.0]], [[0.01, 0.02, -0.005]], 50.0, order="ZXY")
    text = write_head_bvh(m, tmp_path / "h.bvh").read_text()
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" in text
    assert "Frame Time: 0.02" in text
    row = [float(v) for v in text.strip().splitlines()[-1].split()]
    np.testing.assert_allclose(row, [1.0, 2.0, -0.5, 30.0, 10.0, -20.0], atol=1e-7)
    c, s = np.cos(np.radians([30.0, 10.0, -20.0])), np.sin(np.radians([30.0, 10.0, -20.0]))
    Rz = np.array([[c[0], -s[0], 0], [s[0], c[0], 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, c[1], -s[1]], [0, s[1], c[1]]])
    Ry = np.array([[c[2], 0, s[2]], [0, 1, 0], [-s[2], 0, c[2]]])
    np.testing.assert_allclose(m.rotations[0], Rz @ Rx @ Ry, atol=1e-12)


def test_angles_unwrapped_over_time(tmp_path):
    yaw = np.linspace(0, 400, 81)  # a full turn and more: no 360° jumps in the file
    m = RigidMotion(euler_to_matrix(np.stack([yaw, 0 * yaw, 0 * yaw], 1), "YXZ"), np.zeros((81, 3)), 30.0)
    rows = write_head_bvh(m, tmp_path / "spin.bvh", order="YXZ").read_text().strip().splitlines()[-81:]
    angles = np.array([[float(v) for v in r.split()][3] for r in rows])
    assert np.abs(np.diff(angles)).max() < 6.0
    np.testing.assert_allclose(angles, yaw, atol=1e-6)


def test_reads_a_multi_joint_file_root_only(tmp_path):
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
10 20 30 90 0 0 1 2 3
0 0 0 0 0 0 4 5 6
"""
    path = tmp_path / "body.bvh"
    path.write_text(text)
    m = read_head_bvh(path)
    assert m.n_frames == 2 and m.rate == 25.0 and m.meta["joint"] == "Hips" and m.meta["order"] == "YXZ"
    np.testing.assert_allclose(m.translations[0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(m.rotations[0] @ [1, 0, 0], [0, 0, -1], atol=1e-12)  # 90° about y
    assert find("head", path) is read_head_bvh


@pytest.mark.parametrize("text, needle", [
    ("", "empty"), ("hello", "not a BVH"),
    ("HIERARCHY\nROOT H\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n1 2 3\n", "3 motion values, expected 2 frames x 3"),
    ("HIERARCHY\nROOT H\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0\n1 2 3\n", "frame time"),
    ("HIERARCHY\nROOT H\n{\nOFFSET 0 0 0\nCHANNELS 2 Xrotation Yrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n1 2\n", "three rotation channels"),
    ("HIERARCHY\nROOT H\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Wibble\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n1 2 3\n", "unknown channel"),
])
def test_bad_files(tmp_path, text, needle):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(ReadError, match=needle) as exc:
        read_head_bvh(path)
    assert str(exc.value).startswith(str(path))


def test_write_guards(tmp_path):
    m = RigidMotion.identity(3, 30.0)
    bad = RigidMotion(m.rotations.copy(), m.translations.copy(), 30.0)
    bad.translations[1, 0] = np.nan
    with pytest.raises(WriteError, match="non-finite"):
        write_head_bvh(bad, tmp_path / "a.bvh")
    flip = RigidMotion(-m.rotations, m.translations, 30.0)
    with pytest.raises(WriteError, match="proper rotation"):
        write_head_bvh(flip, tmp_path / "a.bvh")
    with pytest.raises(WriteError, match="order"):
        write_head_bvh(m, tmp_path / "a.bvh", order="XYX")
    with pytest.raises(WriteError, match="units"):
        write_head_bvh(m, tmp_path / "a.bvh", units="inch")
    assert list(tmp_path.iterdir()) == []


def test_auto_order_stays_away_from_gimbal_lock(tmp_path):
    # the head pitched 75-89 degrees about X: ZXY puts X in the middle (near lock), another order does not
    n = 50
    pitch = np.linspace(75, 89, n)
    yaw = 20 * np.sin(np.linspace(0, 3, n))
    m = RigidMotion.from_euler(np.stack([yaw, pitch, np.zeros(n)], 1), np.zeros((n, 3)), 60.0, order="YXZ")
    order = safe_order(m.rotations)
    assert order[1] != "X"
    middle = np.abs(m.euler(order)[:, 1]).max()
    assert middle < 60
    back = read_head_bvh(write_head_bvh(m, tmp_path / "h.bvh", order="auto"))
    assert back.meta["order"] == order
    np.testing.assert_allclose(back.rotations, m.rotations, atol=1e-6)
    assert np.abs(np.diff(back.euler(order), axis=0)).max() < 5  # no channel jumps between frames
    assert np.abs(np.diff(m.euler("ZXY"), axis=0)).max() > np.abs(np.diff(m.euler(order), axis=0)).max()
    assert safe_order(np.tile(np.eye(3), (3, 1, 1))) == "ZXY"  # a still head: the usual order


@settings(max_examples=25, deadline=None)
@given(q=quats, rate=st.sampled_from([30.0, 50.0, 120.0]), new=st.sampled_from([24.0, 60.0, 100.0]))
def test_resampled_motion_keeps_the_poses_at_shared_times(q, rate, new):
    Rm = _random_rotations(np.asarray(q))
    n = Rm.shape[0]
    m = RigidMotion(Rm, np.arange(n * 3, dtype=float).reshape(n, 3) * 1e-3, rate)
    r = m.resample(new)
    assert r.rate == new and r.n_frames == int(np.floor((n - 1) * new / rate + 1e-9)) + 1
    np.testing.assert_allclose(r.rotations[0], m.rotations[0], atol=1e-9)
    assert np.allclose(np.linalg.det(r.rotations), 1.0)
