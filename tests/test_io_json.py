"""JSON curves: exact round trips, refusing other mocaptools JSON kinds, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocaptools.curves import Curves
from mocaptools.errors import ReadError, WriteError
from mocaptools.io import read_curves, write_curves

finite = st.floats(allow_nan=False, allow_infinity=False)
names = st.text(min_size=0, max_size=10)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(names, max_size=6),
    st.integers(0, 30),
    st.floats(1e-3, 1e4, allow_nan=False),
    st.booleans(),
    st.lists(names, max_size=3, unique=True),
    st.data(),
)
def test_round_trip_is_bit_exact(tmp_path, shapes, n, fps, with_tc, chans, data):
    W = data.draw(arrays(np.float64, (n, len(shapes)), elements=finite))
    channels = {c: data.draw(arrays(np.float64, (n,), elements=st.floats(allow_infinity=False))) for c in chans}
    tc = data.draw(st.lists(names, min_size=n, max_size=n)) if with_tc else None
    c = Curves(W, shapes, fps, tc, channels, {"actor": "A", "seed": np.int64(3), "ids": np.arange(2)})
    back = read_curves(write_curves(c, tmp_path / "c.json"))
    assert back.shape_names == shapes
    assert back.weights.shape == (n, len(shapes))
    np.testing.assert_array_equal(back.weights, W)
    assert back.fps == fps
    assert back.timecode == tc
    assert list(back.channels) == chans
    for k, v in channels.items():
        np.testing.assert_array_equal(back.channels[k], v)  # NaN compares equal here
    assert back.meta["actor"] == "A" and back.meta["seed"] == 3 and back.meta["ids"] == [0, 1]
    assert back.meta["source"] == str(tmp_path / "c.json")


def test_real_take_round_trip(shared_data, tmp_path):
    c = read_curves(shared_data / "curves" / "livelinkface_short_take.csv")
    back = read_curves(write_curves(c, tmp_path / "take.json"))
    np.testing.assert_array_equal(back.weights, c.weights)
    assert back.shape_names == c.shape_names and back.timecode == c.timecode and back.fps == 60.0
    assert back.channels.keys() == c.channels.keys()
    assert back.meta["origin"] == str(shared_data / "curves" / "livelinkface_short_take.csv")
    assert read_curves(tmp_path / "take.json", fps=30).fps == 30


def test_file_layout(tmp_path):
    c = Curves([[0.25, 0.5]], ["a", "b"], 30, channels={"yaw": [float("nan")]})
    doc = json.loads(write_curves(c, tmp_path / "x.json").read_text())
    assert doc["format"] == "mocaptools.curves" and doc["version"] == 1
    assert doc["weights"] == [[0.25, 0.5]] and doc["timecode"] is None and doc["channels"] == {"yaw": [None]}


def good_doc() -> dict:
    return {"format": "mocaptools.curves", "version": 1, "fps": 30.0, "shape_names": ["a", "b"],
            "weights": [[0.0, 1.0], [0.5, 0.5]], "timecode": None, "channels": {}, "meta": {}}


def edited(**changes) -> dict:
    doc = good_doc()
    for k, v in changes.items():
        if v is ...:
            del doc[k]
        else:
            doc[k] = v
    return doc


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"format": "mocaptools.layout", "markers": []}, "a 'mocaptools.layout' file, not weight curves"),
        ({"markers": []}, "without a 'format' key"),
        ([1, 2], "expected a JSON object, found list"),
        (edited(version=2), "version 2 is newer"),
        (edited(version="1"), "'version' must be a positive integer"),
        (edited(fps=0), "'fps' must be a positive number"),
        (edited(fps="30"), "'fps' must be a positive number"),
        (edited(fps=10**400), r"integer 1000.* is out of range"),
        (edited(shape_names=["a", 3]), "'shape_names' must be a list of strings"),
        (edited(weights={"a": 1}), "'weights' must be a list of frames"),
        (edited(weights=[[0.0, 1.0], [0.5]]), "weights of frame 1 must be a list of 2 numbers, got 1 values"),
        (edited(weights=[[0.0, "x"], [0.5, 0.5]]), "weight 1 of frame 0 is 'x', not a number"),
        (edited(weights=[[0.0, True], [0.5, 0.5]]), "weight 1 of frame 0 is True"),
        (edited(timecode=["a"]), "1 timecodes for 2 frames"),
        (edited(timecode="a"), "'timecode' must be null or a list of strings"),
        (edited(channels=[]), "'channels' must be an object"),
        (edited(channels={"yaw": [1.0]}), "channel 'yaw' has 1 values for 2 frames"),
        (edited(channels={"yaw": ["a", 1]}), "channel 'yaw' must be a list of finite numbers"),
        (edited(meta=[]), "'meta' must be an object"),
    ],
)
def test_bad_documents(tmp_path, doc, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ReadError, match=message) as err:
        read_curves(path)
    assert str(err.value).startswith(f"{path}: ")
    assert "\n" not in str(err.value)


def test_non_finite_weight_and_broken_json(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(good_doc()).replace("0.5, 0.5", "NaN, 0.5"))
    with pytest.raises(ReadError, match=r"nan\.json: not weight curves \(NaN is not a JSON number\)"):
        read_curves(path)
    path.write_text('{"format": "mocaptools.curves",\n "version": 1,,}')
    with pytest.raises(ReadError, match=r"nan\.json: not valid JSON \(line 2"):
        read_curves(path)
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(ReadError, match="not UTF-8"):
        read_curves(path)


def test_zero_frames(tmp_path):
    path = tmp_path / "empty.json"
    path.write_text(json.dumps(edited(weights=[])))
    c = read_curves(path)
    assert c.weights.shape == (0, 2)


def test_rig_option_writes_the_rig_shape_set(tmp_path):
    from mocaptools.rig import Rig

    rig = Rig(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 3, 3)), ["browInnerUp_L", "browInnerUp_R", "jawOpen"])
    c = Curves([[0.3, 0.6, 0.9]], ["BrowInnerUp", "JawOpen", "smile"], 30)
    back = read_curves(write_curves(c, tmp_path / "r.json", rig=rig))
    assert back.shape_names == rig.shape_names
    np.testing.assert_array_equal(back.weights, [[0.3, 0.3, 0.6]])
    assert back.meta["unmatched_shapes"] == ["smile"]
    mapping = {"smile": ["jawOpen"], "JawOpen": []}  # smile drives the jaw; JawOpen is dropped
    back = read_curves(write_curves(c, tmp_path / "m.json", rig=rig, mapping=mapping))
    np.testing.assert_array_equal(back.weights, [[0.3, 0.3, 0.9]])


def test_unserialisable_meta_is_a_write_error_and_leaves_no_file(tmp_path):
    c = Curves([[0.0]], ["a"], 30, meta={"thing": object()})
    with pytest.raises(WriteError, match="cannot be written as JSON"):
        write_curves(c, tmp_path / "m.json")
    assert not list(tmp_path.iterdir())


def test_never_overwrites_an_input(tmp_path):
    src = Path(write_curves(Curves([[0.0]], ["a"], 30), tmp_path / "in.json"))
    before = src.read_bytes()
    with pytest.raises(WriteError, match="refusing to overwrite an input"):
        write_curves(read_curves(src), src, inputs=(src,))
    assert src.read_bytes() == before


def test_json_default_writes_the_projects_values_and_refuses_others():
    import json
    from pathlib import Path

    from mocaptools.io import json_default

    data = {"a": np.arange(3), "b": np.float32(0.5), "c": Path("x/y.glb"), "d": (1, 2), "e": {"b", "a"}}
    assert json.loads(json.dumps(data, default=json_default)) == {"a": [0, 1, 2], "b": 0.5, "c": "x/y.glb",
                                                                   "d": [1, 2], "e": ["a", "b"]}
    with pytest.raises(TypeError, match="object is not JSON serialisable"):
        json.dumps({"f": object()}, default=json_default)
