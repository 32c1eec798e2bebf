"""Shape-name normalisation, mirroring and the source → target shape matrix."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.errors import ReadError, ShapeNameError
from mocaptools.names import (
    ARKIT_52,
    canonical,
    key,
    mirror_name,
    read_mapping,
    shape_matrix,
    split_side,
)

ICT_NAMES = [
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R",
    "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R",
    "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R",
    "mouthPress_L", "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper",
    "mouthShrugLower", "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L",
    "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
]


def test_arkit_52_is_the_live_link_column_set():
    assert len(ARKIT_52) == 52 and len({key(n) for n in ARKIT_52}) == 52
    assert ARKIT_52[0] == "EyeBlinkLeft" and ARKIT_52[-1] == "TongueOut"
    assert ARKIT_52.index("BrowInnerUp") == 43


@pytest.mark.parametrize(
    "name, expected",
    [
        ("eyeBlink_L", ("eyeBlink", "Left")),
        ("EyeBlinkRight", ("EyeBlink", "Right")),
        ("eyeBlink.r", ("eyeBlink", "Right")),
        ("brow_down_left", ("brow_down", "Left")),
        ("mouthLeft", ("mouthLeft", "")),
        ("JawRight", ("JawRight", "")),
        ("jawOpen", ("jawOpen", "")),
        ("left", ("left", "")),
    ],
)
def test_split_side(name, expected):
    assert split_side(name) == expected


@pytest.mark.parametrize(
    "name, expected",
    [("EyeBlink_l", "eyeBlinkLeft"), ("eyeBlink_R", "eyeBlinkRight"), ("BrowInnerUp", "browInnerUp"),
     ("mouth_smile.L", "mouthsmileLeft"), ("MouthLeft", "mouthLeft")],
)
def test_canonical(name, expected):
    assert canonical(name) == expected


def _spellings(base: str, side: str) -> list[str]:
    """Ways rigs and recordings write the same (possibly sided) ARKit shape."""
    short = side[0] if side else ""
    out = [base[0].upper() + base[1:] + side, base + side]
    if side:
        out += [f"{base}_{short}", f"{base}_{short.lower()}", f"{base}.{short}", f"{base}_{side.lower()}"]
    return out


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(ARKIT_52), st.data())
def test_every_spelling_of_an_arkit_name_has_one_key(name, data):
    base, side = split_side(name)
    base = base[0].lower() + base[1:]

    def recase(s: str) -> str:
        flips = data.draw(st.lists(st.booleans(), min_size=len(s), max_size=len(s)))
        return "".join(c.swapcase() if f else c for c, f in zip(s, flips))

    # Letter case of the base never matters; the side marker may be any case too.
    variants = _spellings(base, side)
    variants.append(recase(base) + side)
    assert {key(v) for v in variants} == {key(name)}


@st.composite
def side_names(draw):
    base = draw(st.text(alphabet="abcdefghijkmnopqstuvwxyzABCDEFGHIJKMNOPQSTUVWXYZ", min_size=1, max_size=10))
    side = draw(st.sampled_from(["_L", "_R", "_l", "_r", ".L", ".r", "Left", "Right", "_left", "_RIGHT", "LEFT", ""]))
    pad = draw(st.sampled_from(["", " "]))
    return pad + base + side


@settings(max_examples=200, deadline=None)
@given(side_names())
def test_mirror_name_is_an_involution_that_swaps_sides(name):
    m = mirror_name(name)
    assert mirror_name(m) == name
    side = split_side(name)[1]
    expected = {"Left": "Right", "Right": "Left", "": ""}[side]
    assert split_side(m)[1] == expected
    assert split_side(m)[0] == split_side(name)[0]


@pytest.mark.parametrize(
    "name, expected",
    [("eyeBlink_L", "eyeBlink_R"), ("EyeBlinkRight", "EyeBlinkLeft"), ("brow.l", "brow.r"),
     ("cheek_LEFT", "cheek_RIGHT"), ("jawLeft", "jawRight"), ("MouthRight", "MouthLeft"),
     ("jawOpen", "jawOpen"), ("nose", "nose")],
)
def test_mirror_name_examples(name, expected):
    assert mirror_name(name) == expected


def test_shape_matrix_arkit_to_ict_splits_and_exact_matches():
    M, unmatched, undriven = shape_matrix(ARKIT_52, ICT_NAMES)
    assert M.shape == (52, 53)
    assert unmatched == ["TongueOut"]
    assert undriven == []
    a = ARKIT_52.index
    t = ICT_NAMES.index
    assert M[a("BrowInnerUp"), t("browInnerUp_L")] == 1.0 and M[a("BrowInnerUp"), t("browInnerUp_R")] == 1.0
    assert M[a("EyeBlinkLeft"), t("eyeBlink_L")] == 1.0
    assert M[a("JawLeft"), t("jawLeft")] == 1.0 and M[a("JawLeft"), t("jawRight")] == 0.0
    # Every driven ICT shape is driven by exactly one ARKit shape with weight 1.
    assert np.array_equal(M.sum(0), np.ones(53))


def test_shape_matrix_ict_to_arkit_averages_split_shapes():
    M, unmatched, undriven = shape_matrix(ICT_NAMES, ARKIT_52)
    assert unmatched == []
    assert undriven == ["TongueOut"]
    col = ARKIT_52.index("CheekPuff")
    assert M[ICT_NAMES.index("cheekPuff_L"), col] == 0.5 and M[ICT_NAMES.index("cheekPuff_R"), col] == 0.5
    assert M[:, col].sum() == 1.0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=52, max_size=52))
def test_split_then_merge_restores_arkit_weights(w):
    # Symmetric split shapes receive the same value, so averaging them back is exact.
    W = np.array([w])
    to_ict, _, _ = shape_matrix(ARKIT_52, ICT_NAMES)
    back, _, _ = shape_matrix(ICT_NAMES, ARKIT_52)
    round_trip = W @ to_ict @ back
    keep = [i for i, n in enumerate(ARKIT_52) if n != "TongueOut"]
    np.testing.assert_allclose(round_trip[0, keep], W[0, keep], atol=1e-15)
    assert round_trip[0, ARKIT_52.index("TongueOut")] == 0.0


def test_shape_matrix_mapping_overrides_names():
    M, unmatched, undriven = shape_matrix(["smile", "jawOpen"], ["mouthSmile_L", "mouthSmile_R", "jawOpen"],
                                          {"smile": ["mouthSmile_L", "mouthSmile_R"]})
    np.testing.assert_array_equal(M, [[1, 1, 0], [0, 0, 1]])
    assert unmatched == [] and undriven == []


def test_shape_matrix_mapping_to_unknown_target_is_an_error():
    with pytest.raises(ShapeNameError, match="'nope'"):
        shape_matrix(["a"], ["b"], {"a": ["nope"]})


def test_read_mapping(tmp_path):
    p = tmp_path / "map.json"
    p.write_text(json.dumps({"smile": ["mouthSmile_L", "mouthSmile_R"], "open": "jawOpen"}))
    assert read_mapping(p) == {"smile": ["mouthSmile_L", "mouthSmile_R"], "open": ["jawOpen"]}


@pytest.mark.parametrize(
    "text, message",
    [("not json", "not a JSON mapping"), ("[1, 2]", "one JSON object"), ('{"a": 3}', "'a'")],
)
def test_read_mapping_bad_files(tmp_path, text, message):
    p = tmp_path / "bad_map.json"
    p.write_text(text)
    with pytest.raises(ReadError, match=message) as err:
        read_mapping(p)
    assert "bad_map.json" in str(err.value)


def test_read_mapping_missing_file(tmp_path):
    with pytest.raises(ReadError, match="no such file"):
        read_mapping(tmp_path / "absent.json")
