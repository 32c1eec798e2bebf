"""Curves: validation, resampling, conforming to a rig's shape set."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.curves import Curves
from mocaptools.errors import MocapError, ShapeNameError


def test_nan_weights_are_refused_with_frame_and_shape():
    W = np.zeros((4, 2))
    W[2, 1] = np.nan
    with pytest.raises(MocapError, match=r"'b' at frame 2"):
        Curves(W, ["a", "b"], 30)


@pytest.mark.parametrize("fps", [0, -1, float("nan")])
def test_bad_frame_rate_is_refused(fps):
    with pytest.raises(MocapError, match="frame rate"):
        Curves(np.zeros((2, 1)), ["a"], fps)


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 60), st.sampled_from([24.0, 25.0, 30.0, 60.0]), st.sampled_from([30.0, 60.0, 120.0]))
def test_resample_keeps_linear_motion_and_duration(n, fps, new_fps):
    t = np.arange(n) / fps
    c = Curves(np.stack([t, 1 - t], 1), ["a", "b"], fps, channels={"HeadYaw": 2 * t})
    r = c.resample(new_fps)
    assert r.fps == new_fps
    assert abs((r.n_frames - 1) / new_fps - (n - 1) / fps) < 1 / new_fps + 1e-9
    np.testing.assert_allclose(r.weights[:, 0], r.times, atol=1e-12)
    np.testing.assert_allclose(r.channels["HeadYaw"], 2 * r.times, atol=1e-12)


def test_resample_to_same_rate_is_identity():
    W = np.random.default_rng(0).uniform(size=(50, 3))
    c = Curves(W, ["a", "b", "c"], 30)
    np.testing.assert_allclose(c.resample(30).weights, W, atol=1e-12)


def test_conform_live_link_names_to_an_ict_style_rig():
    names = ["EyeBlinkLeft", "EyeBlinkRight", "BrowInnerUp", "JawOpen", "TongueOut"]
    W = np.array([[0.1, 0.2, 0.3, 0.4, 0.9]])
    rig_names = ["browInnerUp_L", "browInnerUp_R", "eyeBlink_L", "eyeBlink_R", "jawOpen", "mouthClose"]
    out = Curves(W, names, 60).conform(rig_names)
    np.testing.assert_allclose(out.weights, [[0.3, 0.3, 0.1, 0.2, 0.4, 0.0]])
    assert out.meta["unmatched_shapes"] == ["TongueOut"]
    assert out.meta["undriven_shapes"] == ["mouthClose"]


def test_conform_merges_split_shapes_by_averaging():
    c = Curves(np.array([[0.2, 0.6]]), ["cheekPuff_L", "cheekPuff_R"], 30)
    np.testing.assert_allclose(c.conform(["CheekPuff"]).weights, [[0.4]])


def test_conform_refuses_unrelated_names():
    c = Curves(np.zeros((3, 3)), ["x", "y", "z"], 30)
    with pytest.raises(ShapeNameError, match="mapping"):
        c.conform(["eyeBlink_L", "eyeBlink_R", "jawOpen"], source="take.csv")


def test_conform_with_mapping_file_entries():
    c = Curves(np.array([[0.5, 0.25]]), ["Blink", "Open"], 30)
    out = c.conform(["eyeBlink_L", "eyeBlink_R", "jawOpen"], {"Blink": ["eyeBlink_L", "eyeBlink_R"], "Open": "jawOpen"})
    np.testing.assert_allclose(out.weights, [[0.5, 0.5, 0.25]])
