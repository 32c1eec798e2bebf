"""Marker takes as ``.npz`` arrays: round trip, missing samples, and one-line errors for bad files."""

from __future__ import annotations

import io as pyio
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocaptools import io
from mocaptools.errors import ReadError
from mocaptools.io.npzfmt import load_arrays, read_markers, write_arrays, write_markers
from mocaptools.markers import MarkerTake


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 12), st.integers(1, 6), st.just(3)),
           elements=st.floats(-2.0, 2.0, allow_nan=False)),
    st.floats(1.0, 1000.0),
    st.data(),
)
def test_round_trip_keeps_positions_labels_rate_and_gaps(tmp_path_factory, P, rate, data):
    missing = data.draw(arrays(bool, P.shape[:2]))
    P = np.where(missing[..., None], np.nan, P)
    labels = [f"m{i}" for i in range(P.shape[1])]
    path = tmp_path_factory.mktemp("npz") / "take.npz"
    write_markers(MarkerTake(P, labels, rate), path)
    back = io.find("markers", path)(path)
    np.testing.assert_array_equal(back.positions, P)
    assert back.labels == labels and back.rate == rate
    np.testing.assert_array_equal(back.missing, missing)


@settings(max_examples=30, deadline=None)
@given(st.dictionaries(st.text("abcxyz_/", min_size=1, max_size=8),
                       arrays(st.sampled_from([np.float64, np.float32, np.int64, np.uint8, bool]),
                              st.tuples(st.integers(0, 40), st.integers(1, 30))), max_size=4))
def test_written_arrays_read_back_the_same_in_numpy_and_here(tmp_path_factory, arrays_):
    path = tmp_path_factory.mktemp("npz") / "a.npz"
    with open(path, "wb") as fh:
        write_arrays(fh, arrays_)
    ours, theirs = load_arrays(path, "arrays"), dict(np.load(path, allow_pickle=False))
    assert set(ours) == set(theirs) == set(arrays_)
    for k, v in arrays_.items():
        np.testing.assert_array_equal(ours[k], v)
        np.testing.assert_array_equal(theirs[k], v)
        assert ours[k].dtype == v.dtype and ours[k].shape == v.shape


def test_only_arrays_that_deflate_are_deflated_and_the_bytes_repeat():
    rng = np.random.default_rng(0)
    data = {"noise": rng.normal(size=(300, 300)), "triangle": np.tril(rng.normal(size=(300, 300)))}
    first, again = pyio.BytesIO(), pyio.BytesIO()
    write_arrays(first, data)
    write_arrays(again, data)
    assert first.getvalue() == again.getvalue()
    kinds = {i.filename: i.compress_type for i in zipfile.ZipFile(first).infolist()}
    assert kinds == {"noise.npy": zipfile.ZIP_STORED, "triangle.npy": zipfile.ZIP_DEFLATED}


def test_defaults_and_fps_spelling(tmp_path):
    np.savez(tmp_path / "a.npz", positions=np.zeros((4, 2, 3)), fps=60)
    take = read_markers(tmp_path / "a.npz")
    assert take.labels == ["M01", "M02"] and take.rate == 60.0


@pytest.mark.parametrize("arrays_, message", [
    ({"labels": np.array(["a"]), "rate": 30.0}, "no 'positions' array"),
    ({"positions": np.zeros((4, 2)), "rate": 30.0}, r"'positions' must be \(n_frames, n_markers, 3\)"),
    ({"positions": np.zeros((4, 2, 3)), "labels": np.array(["a"]), "rate": 30.0}, "1 labels for 2 markers"),
    ({"positions": np.zeros((4, 2, 3))}, "no 'rate'"),
    ({"positions": np.zeros((4, 2, 3)), "rate": -1.0}, "rate must be a positive number"),
    ({"positions": np.zeros((4, 2, 3), dtype=object), "rate": 30.0}, "not an .npz of marker arrays"),
])
def test_bad_files_name_the_file_and_the_problem(tmp_path, arrays_, message):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays_)
    with pytest.raises(ReadError, match=f"bad.npz: {message}"):
        read_markers(path)


def test_not_a_zip(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ReadError, match="junk.npz: not an .npz of marker arrays"):
        read_markers(tmp_path / "junk.npz")


def test_an_unknown_zip_compression_is_named(tmp_path):
    """A member packed with a method zipfile cannot read (here 99, e.g. AES or zstd from another tool)."""
    path = tmp_path / "odd.npz"
    np.savez(path, positions=np.zeros((4, 2, 3)), rate=30.0)
    data = bytearray(path.read_bytes())
    for signature, offset in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):  # local and central headers
        at = data.find(signature)
        while at >= 0:
            data[at + offset : at + offset + 2] = (99).to_bytes(2, "little")
            at = data.find(signature, at + 4)
    path.write_bytes(bytes(data))
    with pytest.raises(ReadError, match=r"odd.npz: not an .npz of marker arrays \(ValueError: .*compression method 99"):
        read_markers(path)
