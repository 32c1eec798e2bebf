"""Label matching: mapping file, exact, subject prefix, case/separators; unmatched labels reported both ways."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocaptools.capture.labels import LabelMatch, loose_key, match_labels, read_label_mapping, strip_prefix
from mocaptools.errors import LayoutError, ReadError

LAYOUT = ["L_brow_inner", "R_brow_inner", "nose_tip", "L_mouth_corner", "R_mouth_corner", "chin"]


def test_exact_prefix_and_loose_matches():
    cap = ["Actor1:L_brow_inner", "r-brow-inner", "NOSE TIP", "L_mouth_corner", "*4", "extra"]
    m = match_labels(cap, LAYOUT)
    assert m.pairs() == {"L_brow_inner": "Actor1:L_brow_inner", "R_brow_inner": "r-brow-inner",
                         "nose_tip": "NOSE TIP", "L_mouth_corner": "L_mouth_corner"}
    assert m.how == {"L_brow_inner": "prefix", "R_brow_inner": "loose", "nose_tip": "loose", "L_mouth_corner": "exact"}
    assert m.unmatched_layout == ["R_mouth_corner", "chin"]
    assert m.unmatched_capture == ["*4", "extra"]
    assert m.columns.tolist() == [0, 1, 2, 3, -1, -1]
    text = m.summary()
    assert "4 of 6" in text and "R_mouth_corner" in text and "extra" in text


def test_mapping_takes_precedence_and_unused_entries_are_listed():
    cap = ["LBRI", "RBRI", "NOSE", "chin", "LMC"]
    mapping = {"LBRI": "L_brow_inner", "RBRI": "R_brow_inner", "NOSE": "nose_tip", "LMC": "chin", "GONE": "R_mouth_corner"}
    m = match_labels(cap, LAYOUT, mapping=mapping)
    # the mapping sends LMC to chin, so the capture's own "chin" column stays unmatched
    assert m.pairs()["chin"] == "LMC" and "chin" in m.unmatched_capture
    assert m.how["L_brow_inner"] == "mapping" and m.unused_mapping == ["GONE"]
    assert m.to_dict()["by"] == {"mapping": 4}


def test_mapping_keys_may_carry_the_subject_prefix():
    cap = ["LBRI", "RBRI", "NOSE"]
    orig = ["Sub:LBRI", "Sub:RBRI", "Sub:NOSE"]
    m = match_labels(cap, LAYOUT, mapping={"Sub:LBRI": "L_brow_inner", "RBRI": "R_brow_inner", "NOSE": "nose_tip"},
                     original_labels=orig)
    assert m.n_matched == 3 and not m.unused_mapping


def test_ambiguous_loose_match_is_not_guessed():
    m = match_labels(["l_brow_inner", "L-Brow-Inner", "nose_tip", "chin", "R_brow_inner"], LAYOUT)
    assert "L_brow_inner" in m.unmatched_layout
    assert {"l_brow_inner", "L-Brow-Inner"} <= set(m.unmatched_capture)


def test_no_match_is_an_error_naming_both_sides():
    with pytest.raises(LayoutError, match="none of its 3 marker labels match the 6 layout markers.*mapping"):
        match_labels(["A", "B", "C"], LAYOUT, source="take.c3d")
    with pytest.raises(LayoutError, match="only 2 marker labels match"):
        match_labels(["chin", "nose_tip", "X"], LAYOUT)
    with pytest.raises(LayoutError, match="does not have: nope"):
        match_labels(["A"], LAYOUT, mapping={"A": "nope"})


def test_apply_reorders_and_leaves_missing_markers_nan():
    cap = ["chin", "nose_tip", "L_brow_inner", "junk"]
    m = match_labels(cap, LAYOUT)
    P = np.arange(2 * 4 * 3, dtype=float).reshape(2, 4, 3)
    out = m.apply(P)
    assert out.shape == (2, 6, 3)
    np.testing.assert_array_equal(out[:, 5], P[:, 0])
    np.testing.assert_array_equal(out[:, 2], P[:, 1])
    np.testing.assert_array_equal(out[:, 0], P[:, 2])
    assert np.isnan(out[:, [1, 3, 4]]).all()


def test_read_label_mapping(tmp_path):
    good = tmp_path / "map.json"
    good.write_text(json.dumps({"LBRI": "L_brow_inner"}))
    assert read_label_mapping(good) == {"LBRI": "L_brow_inner"}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"LBRI": ["L_brow_inner"]}))
    with pytest.raises(ReadError, match="capture label → layout label"):
        read_label_mapping(bad)
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(ReadError, match="not a JSON label mapping"):
        read_label_mapping(broken)
    with pytest.raises(ReadError, match="no such file"):
        read_label_mapping(tmp_path / "absent.json")


label = st.text(alphabet="abcdefghXYZ_019", min_size=1, max_size=6)


@settings(max_examples=80, deadline=None)
@given(st.lists(label, min_size=3, max_size=12, unique=True), st.randoms(use_true_random=False),
       st.sampled_from(["", "Actor1:", "S:"]))
def test_a_shuffled_prefixed_capture_matches_back(labels, rnd, prefix):
    """Any permutation of the layout's labels, with a subject prefix, matches every marker to its own column."""
    cap = list(labels)
    rnd.shuffle(cap)
    m = match_labels([prefix + s for s in cap], labels)
    assert isinstance(m, LabelMatch)
    # exact (or prefixed) names always match their own column, whatever loose collisions there are
    assert m.n_matched == len(labels)
    for j, lab in enumerate(labels):
        assert strip_prefix(m.capture_labels[m.columns[j]]) == lab
    assert not m.unmatched_capture and not m.unmatched_layout
    # every column used at most once
    used = m.columns[m.columns >= 0]
    assert len(set(used.tolist())) == used.size


@settings(max_examples=60, deadline=None)
@given(label)
def test_loose_key_ignores_case_and_separators(s):
    assert loose_key(s.upper()) == loose_key(s.lower())
    assert loose_key("_-".join(s)) == loose_key(s)
    assert strip_prefix("Actor9:" + s) == s
