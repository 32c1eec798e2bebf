"""Layout and Marker: JSON round trip, virtual marker tracks, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocaptools.errors import LayoutError, ReadError, WriteError
from mocaptools.layout import Layout, Marker, vertex_markers


def test_json_round_trip_keeps_everything(sample_rig, tmp_path):
    lay = vertex_markers(sample_rig, np.array([5, 50, 500]), method="test", seed=3, name="three")
    lay.markers[0].mirror, lay.markers[1].mirror = "M02", "M01"
    lay.markers[2].role, lay.markers[2].note = "stabilisation", "forehead"
    path = lay.save(tmp_path / "l.json")
    back = Layout.load(path)
    assert back.to_dict() == lay.to_dict()
    assert back.provenance == {"method": "test", "seed": 3} and back.name == "three"
    assert back.stabilisation.tolist() == [False, False, True]


def test_tracks_follow_the_skin(sample_rig):
    lay = vertex_markers(sample_rig, np.array([7, 70, 700]))
    W = np.random.default_rng(0).uniform(0, 1, (4, sample_rig.n_shapes))
    np.testing.assert_allclose(lay.tracks(sample_rig, W), sample_rig.evaluate(W, dtype=np.float64)[:, [7, 70, 700]],
                               atol=1e-9)


def test_bad_layouts_and_files_are_clear_errors(sample_rig, tmp_path):
    m = Marker("A", 0, (1, 0, 0))
    with pytest.raises(LayoutError, match=r"duplicate marker names \['A'\]"):
        Layout([m, Marker("A", 1, (1, 0, 0))], "dup")
    with pytest.raises(LayoutError, match="role must be"):
        Marker("B", 0, (1, 0, 0), role="anchor")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "mocaptools.layout", "version": 1, "markers": [{"name": "x", "triangle": 0, "bary": [0.5, 0.2, 0.1]}]}))
    with pytest.raises(ReadError, match="do not sum to 1"):
        Layout.load(bad)
    bad.write_text("{}")
    with pytest.raises(ReadError, match="not a mocaptools layout file"):
        Layout.load(bad)
    with pytest.raises(ReadError, match="no such file"):
        Layout.load(tmp_path / "missing.json")
    lay = Layout([m], "one")
    src = tmp_path / "input.json"
    lay.save(src)
    with pytest.raises(WriteError, match="refusing to overwrite an input file"):
        lay.save(src, inputs=(src,))
