"""C3D: round trips read by ezc3d and the c3d package, real vendor files, hand-made and broken files."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import c3d as c3dpkg
import ezc3d
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocaptools.errors import ReadError, WriteError
from mocaptools.io import find
from mocaptools.io.c3d import C3DWarning, clean_labels, iter_markers, read_markers, write_markers
from mocaptools.markers import MarkerTake

# file, points, rate, processor (README of ../shared/data and the files' own headers)
SHARED = [
    ("dec_processor_real.c3d", 36, 50.0, "dec"),
    ("motionanalysis_walk1.c3d", 49, 60.0, "intel"),
    ("qualisys_upper_body.c3d", 55, 200.0, "intel"),
    ("qualisys_walking_hybrid.c3d", 25, 240.0, "intel"),
    ("vicon_eb015pr.c3d", 26, 50.0, "intel"),
]


# -- an independent little encoder: any processor, int16 or float storage ------
PROC = {"intel": 84, "dec": 85, "mips": 86}


def _f32(values, proc: int) -> bytes:
    v = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    if proc == 86:
        return v.astype(">f4").tobytes()
    if proc == 84:
        return v.astype("<f4").tobytes()
    # DEC F: IEEE bits of 4x the value with the two 16-bit halves swapped; zero stays zero
    bits = (v * 4).astype("<f4").view("<u4")
    bits = np.where(v == 0, 0, bits).astype("<u4")
    return (((bits & 0xFFFF) << 16) | (bits >> 16)).astype("<u4").tobytes()


def _i16(values, proc: int) -> bytes:
    return np.asarray(values, dtype=">i2" if proc == 86 else "<i2").tobytes()


def _rec(name: str, gid: int, body: bytes, proc: int) -> bytes:
    return struct.pack("bb", len(name), gid) + name.encode() + _i16([2 + len(body)], proc) + body


def _par(ptype: int, dims: list[int], data: bytes, desc: str = "") -> bytes:
    return struct.pack("bB", ptype, len(dims)) + bytes(dims) + data + bytes([len(desc)]) + desc.encode()


def _str(values: list[str]) -> tuple[list[int], bytes]:
    w = max(1, max(len(s) for s in values))
    return [w, len(values)], b"".join(s.ljust(w).encode() for s in values)


def encode_c3d(path: Path, X_mm: np.ndarray, labels: list[str], rate: float, *, processor: str = "intel",
               storage: str = "float", step: float = 0.01, units: str = "mm", analog: int = 2) -> Path:
    """A C3D file with POINT, ANALOG and a VENDOR group; NaN samples invalid (residual word −1)."""
    proc = PROC[processor]
    X = np.asarray(X_mm, dtype=np.float64)
    n, K, _ = X.shape
    miss = np.isnan(X).any(-1)
    scale = -step if storage == "float" else step

    def records(data_start: int) -> bytes:
        ld, lv = _str(labels)
        ud, uv = _str([units])
        ad, av = _str([f"A{i}" for i in range(analog)] or ["A"])
        out = _rec("POINT", -1, b"\x00", proc)
        out += _rec("USED", 1, _par(2, [], _i16([K], proc)), proc)
        out += _rec("SCALE", 1, _par(4, [], _f32(scale, proc)), proc)
        out += _rec("RATE", 1, _par(4, [], _f32(rate, proc)), proc)
        out += _rec("DATA_START", 1, _par(2, [], _i16([data_start], proc)), proc)
        out += _rec("FRAMES", 1, _par(2, [], _i16([n], proc)), proc)
        out += _rec("UNITS", 1, _par(-1, ud[:1], uv), proc)
        out += _rec("LABELS", 1, _par(-1, ld, lv), proc)
        out += _rec("ANALOG", -2, b"\x00", proc)
        out += _rec("USED", 2, _par(2, [], _i16([analog], proc)), proc)
        out += _rec("RATE", 2, _par(4, [], _f32(rate, proc)), proc)
        out += _rec("LABELS", 2, _par(-1, ad, av), proc)
        out += _rec("SCALE", 2, _par(4, [max(analog, 1)], _f32(np.ones(max(analog, 1)), proc)), proc)
        out += _rec("OFFSET", 2, _par(2, [max(analog, 1)], _i16(np.zeros(max(analog, 1)), proc)), proc)
        out += _rec("VENDOR", -3, b"\x00", proc)
        out += _rec("GAIN", 3, _par(4, [], _f32(7.0, proc), "vendor gain"), proc)
        return out

    nblocks = (4 + len(records(0)) + 2 + 511) // 512
    params = bytes([1, 0x50, nblocks, proc]) + records(2 + nblocks)
    params += b"\x00" * (nblocks * 512 - len(params))
    header = bytearray(512)
    header[0], header[1] = 2, 0x50
    header[2:12] = _i16([K, analog, 1, n, 10], proc)
    header[12:16] = _f32(scale, proc)
    header[16:20] = _i16([2 + nblocks, 1], proc)
    header[20:24] = _f32(rate, proc)
    frames = []
    for i in range(n):
        if storage == "float":
            w = np.zeros((K, 4))
            w[:, :3] = np.where(miss[i][:, None], 0.0, X[i])
            w[:, 3] = np.where(miss[i], -1.0, 0.0)
            frames.append(_f32(w, proc) + _f32(np.full(analog, 0.5), proc))
        else:
            q = np.zeros((K, 4), dtype=np.int64)
            q[:, :3] = np.where(miss[i][:, None], 0, np.round(np.nan_to_num(X[i]) / step))
            q[:, 3] = np.where(miss[i], -1, 0)
            frames.append(_i16(q, proc) + _i16(np.full(analog, 5), proc))
    data = b"".join(frames)
    Path(path).write_bytes(bytes(header) + params + data + b"\x00" * ((-len(data)) % 512))
    return Path(path)


def c3dpkg_read(path: Path) -> tuple[np.ndarray, list[str], float]:
    """Points (n, K, 5), labels (LABELS + LABELS2...) and rate as the pure-Python c3d package reads them."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        with open(path, "rb") as fh:
            r = c3dpkg.Reader(fh)
            frames = np.stack([p for _, p, _ in r.read_frames()])
            labels, k = [], 1
            while (p := r.get(f"POINT:LABELS{'' if k == 1 else k}")) is not None:
                labels += [s.strip() for s in p.string_array]
                k += 1
            return frames, labels[: frames.shape[1]], float(r.point_rate)


def take_with_gaps(n: int = 30, k: int = 5, seed: int = 0, **meta) -> MarkerTake:
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, k, 3)) * 0.08 + [0, 1.6, 0]
    P[rng.random((n, k)) < 0.15] = np.nan
    P[:, -1][: n // 2] = np.nan
    return MarkerTake(P, [f"M{i:03d}" for i in range(k)], 120.0, dict(meta))


def assert_same_take(a: MarkerTake, b: MarkerTake, atol: float) -> None:
    assert a.labels == b.labels
    assert a.rate == b.rate
    np.testing.assert_array_equal(a.missing, b.missing)
    np.testing.assert_allclose(a.positions[~a.missing], b.positions[~b.missing], rtol=0, atol=atol)


# -- writing: every reader sees the same file -----------------------------------
def test_round_trip_in_ezc3d_numpy_and_c3d_package(tmp_path):
    take = take_with_gaps(n=40, k=300)  # more than 255 points: POINT:LABELS2
    path = write_markers(take, tmp_path / "take.c3d")
    back = read_markers(path)
    assert back.meta["reader"] == "ezc3d"
    assert_same_take(back, take, atol=1e-7)  # float32 millimetres
    assert_same_take(read_markers(path, reader="numpy"), back, atol=0)
    # ezc3d directly: millimetres, missing samples as NaN (residual -1), never real NaN floats on disk
    c = ezc3d.c3d(str(path))
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == 120.0
    res = c["data"]["meta_points"]["residuals"][0].T
    np.testing.assert_array_equal(res < 0, take.missing)
    assert set(np.unique(res)) <= {-1.0, 0.0}
    # the pure-Python package: same points, labels, rate and missing flags
    frames, labels, rate = c3dpkg_read(path)
    assert labels == take.labels and rate == 120.0
    np.testing.assert_array_equal(frames[..., 3] < 0, take.missing)
    np.testing.assert_allclose(frames[..., :3][~take.missing] / 1000, take.positions[~take.missing], atol=1e-7)
    assert (frames[..., :3][take.missing] == 0).all()


def test_settings_travel_as_json_parameters(tmp_path):
    sim = {"noise": [{"name": "jitter", "sigma_mm": 0.1, "note": "  spaces  at the ends "}],
           "text": "é ü — ∞", "big": list(range(12000)), "nested": {"a": [1.5, None, True]}}
    take = take_with_gaps(layout="kmeans-40", simulation=sim)
    path = write_markers(take, tmp_path / "sim.c3d", parameters={"MOCAPTOOLS:SEED": 7, "MOCAPTOOLS:RATIO": 0.25,
                                                                 "MOCAPTOOLS:NAMES": ["a", "b c"]})
    back = read_markers(path)
    assert back.meta["simulation"] == sim
    assert back.meta["layout"] == "kmeans-40"
    assert back.meta["parameters"] == {"MOCAPTOOLS:SEED": 7, "MOCAPTOOLS:RATIO": 0.25, "MOCAPTOOLS:NAMES": ["a", "b c"]}
    # stored as C3D strings of at most 255 characters, split over SETTINGS, SETTINGS2... (< 32 kB each)
    group = ezc3d.c3d(str(path))["parameters"]["MOCAPTOOLS"]
    parts = [k for k in group if k.startswith("SETTINGS")]
    assert len(parts) > 1
    assert all(len(s) <= 255 for k in parts for s in group[k]["value"])
    joined = "".join(s for k in sorted(parts, key=lambda k: int(k[8:] or 1)) for s in group[k]["value"])
    assert json.loads(joined) == sim
    # and a file read and written again keeps them
    again = write_markers(back, tmp_path / "again.c3d")
    assert read_markers(again).meta["simulation"] == sim


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(1, 12), k=st.integers(1, 6), rate=st.floats(1.0, 2000.0), seed=st.integers(0, 2**16),
       p_missing=st.floats(0.0, 1.0))
def test_round_trip_property(tmp_path, n, k, rate, seed, p_missing):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-2, 2, size=(n, k, 3))
    P[rng.random((n, k)) < p_missing] = np.nan
    take = MarkerTake(P, [f"L{i}" for i in range(k)], rate)
    back = read_markers(write_markers(take, tmp_path / f"p{seed}.c3d"))
    assert back.labels == take.labels
    assert back.rate == pytest.approx(rate, rel=1e-6)  # stored as float32
    np.testing.assert_array_equal(back.missing, take.missing)
    np.testing.assert_allclose(back.positions[~back.missing], P[~take.missing], atol=2e-7)


def test_long_take_beyond_the_header_frame_count(tmp_path):
    n = 70_000
    P = np.zeros((n, 1, 3))
    P[:, 0, 0] = np.arange(n) * 1e-6
    P[123, 0] = np.nan
    path = write_markers(MarkerTake(P, ["A"], 100.0), tmp_path / "long.c3d")
    back = read_markers(path)
    assert back.n_frames == n and back.meta["reader"] == "numpy"
    np.testing.assert_allclose(back.positions[:, 0, 0][~back.missing[:, 0]], np.delete(P[:, 0, 0], 123), atol=1e-9)
    assert back.missing[:, 0].sum() == 1 and back.missing[123, 0]
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert c3dpkg.Reader(fh).frame_count == n  # TRIAL:ACTUAL_END_FIELD
    chunks = list(iter_markers(path, chunk_frames=30_000))
    assert [c.n_frames for c in chunks] == [30_000, 30_000, 10_000]
    assert [c.meta["frame_offset"] for c in chunks] == [0, 30_000, 60_000]
    np.testing.assert_array_equal(np.concatenate([c.positions for c in chunks]), back.positions)


def test_path_without_suffix_and_registry(tmp_path):
    take = take_with_gaps()
    out = tmp_path / "no_suffix"
    assert find("markers", tmp_path / "a.c3d", write=True) is write_markers
    assert find("markers", tmp_path / "a.C3D") is read_markers
    write_markers(take, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_suffix"]  # ezc3d would have added .c3d
    assert_same_take(read_markers(out), take, atol=1e-7)


def _broken_take(kind: str) -> MarkerTake:
    take = take_with_gaps()
    if kind == "rate0":
        take.rate = 0.0
    elif kind == "rate_nan":
        take.rate = float("nan")
    elif kind == "shape":
        take.positions = take.positions[..., :2]
    elif kind == "empty":
        take.positions = take.positions[:0]
    elif kind == "inf":
        take.positions[3, 1, 2] = np.inf
    elif kind == "dup":
        take.labels[1] = take.labels[0]
    elif kind == "spaces":
        take.labels[0] = "M 1 "
    elif kind == "unicode":
        take.labels[0] = "Lèvre"
    elif kind == "nlabels":
        take.labels = take.labels[:-1]
    return take


@pytest.mark.parametrize("kind, needle", [
    ("rate0", "rate"), ("rate_nan", "rate"), ("shape", "(n_frames, n_markers, 3)"), ("empty", "nothing to write"),
    ("inf", "infinite"), ("dup", "duplicate"), ("spaces", "labels"), ("unicode", "ASCII"), ("nlabels", "labels for"),
])
def test_write_guards_run_before_ezc3d(tmp_path, kind, needle):
    # a rate of 0 reaching ezc3d aborts the interpreter: this test would not even fail, it would kill pytest
    with pytest.raises(WriteError, match="take.c3d") as exc:
        write_markers(_broken_take(kind), tmp_path / "take.c3d")
    assert needle in str(exc.value) and "\n" not in str(exc.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("params, needle", [
    ({"POINT:RATE": 5.0}, "set by the writer"), ({"nocolon": 1}, "GROUP:NAME"), ({"A B:C": 1}, "letters"),
    ({"MOCAPTOOLS:X": float("inf")}, "finite"), ({"MOCAPTOOLS:HUGE": "x" * 200_000}, "too large"),
])
def test_bad_parameters(tmp_path, params, needle):
    with pytest.raises(WriteError, match=needle):
        write_markers(take_with_gaps(), tmp_path / "p.c3d", parameters=params)
    assert list(tmp_path.iterdir()) == []


def test_never_overwrites_an_input(tmp_path):
    path = write_markers(take_with_gaps(), tmp_path / "in.c3d")
    before = path.read_bytes()
    with pytest.raises(WriteError, match="input"):
        write_markers(take_with_gaps(seed=1), path, inputs=(path,))
    assert path.read_bytes() == before


# -- real files from several vendors ---------------------------------------------
@pytest.mark.shared
@pytest.mark.parametrize("name, points, rate, processor", SHARED)
def test_real_vendor_files(shared_data, name, points, rate, processor):
    path = shared_data / "c3d" / name
    take = read_markers(path)
    assert take.meta["reader"] == "ezc3d" and take.meta["processor"] == processor
    assert take.n_markers == points and take.rate == rate and take.meta["units"] == "mm"
    assert len(set(take.labels)) == points and all(take.labels)
    seen = take.positions[~take.missing]
    assert 0.05 < np.abs(seen).max() < 5.0  # metres: people in a capture volume
    # the tolerant reader gives the very same take
    alt = read_markers(path, reader="numpy")
    assert alt.labels == take.labels and alt.rate == take.rate
    np.testing.assert_array_equal(alt.positions, take.positions)
    # and the pure-Python package agrees on points and gaps
    frames, labels, prate = c3dpkg_read(path)
    assert prate == rate and labels == take.meta["labels_original"]
    np.testing.assert_array_equal(frames[..., 3] < 0, take.missing)
    np.testing.assert_allclose(frames[..., :3][~take.missing] / 1000, seen, atol=1e-6)


@pytest.mark.shared
def test_real_file_gaps_and_duplicate_labels(shared_data):
    vicon = read_markers(shared_data / "c3d" / "vicon_eb015pr.c3d")
    assert 0 < vicon.missing.mean() < 0.1  # residual < 0 became NaN
    walk = read_markers(shared_data / "c3d" / "motionanalysis_walk1.c3d")
    assert walk.meta["labels_original"].count("RKNE") == 2 and "RKNE_2" in walk.labels
    dec = read_markers(shared_data / "c3d" / "dec_processor_real.c3d")
    assert len(dec.meta["labels_original"]) == 36  # 75 labels declared, 36 points used


# -- hand-made files: processors, storage, units, prefixes -------------------------
@pytest.mark.parametrize("processor", ["intel", "dec", "mips"])
@pytest.mark.parametrize("storage", ["float", "int"])
def test_processors_and_storage(tmp_path, processor, storage):
    rng = np.random.default_rng(3)
    X = rng.uniform(-250, 250, size=(9, 4, 3))
    X[2, 1] = np.nan
    X[:, 3][5:] = np.nan
    labels = ["Actor1:LBRO", "Actor1:RBRO", "CHIN", ""]
    path = encode_c3d(tmp_path / "f.c3d", X, labels, 60.0, processor=processor, storage=storage)
    take = read_markers(path)
    assert take.meta["processor"] == processor and take.meta["storage"] == ("float" if storage == "float" else "int16")
    assert take.meta["reader"] == ("numpy" if processor == "mips" else "ezc3d")  # ezc3d 1.7 has no MIPS
    assert take.labels == ["LBRO", "RBRO", "CHIN", "*3"]
    assert take.meta["labels_original"] == labels and take.meta["subjects"] == ["Actor1"]
    assert take.meta["unlabelled"] == ["*3"]
    np.testing.assert_array_equal(take.missing, np.isnan(X[..., 0]))
    atol = 1e-9 * 250 if storage == "float" else 0.005e-3 + 1e-12  # float32, or half an int16 step (0.01 mm)
    np.testing.assert_allclose(take.positions[~take.missing], X[~take.missing] / 1000, rtol=1e-6, atol=atol)
    assert_same_take(read_markers(path, reader="numpy"), take, atol=0)
    frames, plabels, rate = c3dpkg_read(path)
    assert rate == 60.0 and plabels == labels
    np.testing.assert_array_equal(frames[..., 3] < 0, take.missing)
    np.testing.assert_allclose(frames[..., :3][~take.missing] / 1000, take.positions[~take.missing], atol=1e-6)


@pytest.mark.parametrize("units, factor", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_units(tmp_path, units, factor):
    X = np.random.default_rng(0).uniform(-2, 2, size=(3, 2, 3))
    take = read_markers(encode_c3d(tmp_path / "u.c3d", X, ["A", "B"], 100.0, units=units))
    np.testing.assert_allclose(take.positions, X * factor, rtol=1e-6)
    assert take.meta["units"] == units


@pytest.mark.parametrize("declared, override, factor", [("m", "mm", 1e-3), ("mm", "cm", 1e-2), ("cm", "m", 1.0)])
def test_units_override_is_converted_by_the_reader(tmp_path, declared, override, factor):
    """``units=`` says what the numbers really are: both readers and the chunked one give metres from it, once."""
    from mocaptools.io.c3d import iter_markers

    X = np.random.default_rng(1).uniform(-2, 2, size=(7, 2, 3))
    path = encode_c3d(tmp_path / "o.c3d", X, ["A", "B"], 100.0, units=declared)
    for reader in ("ezc3d", "numpy"):
        take = read_markers(path, reader=reader, units=override)
        np.testing.assert_allclose(take.positions, X * factor, rtol=1e-6)
        assert take.meta["units"] == declared and take.meta["units_override"] == override
    parts = list(iter_markers(path, chunk_frames=3, units=override))
    np.testing.assert_allclose(np.concatenate([c.positions for c in parts]), X * factor, rtol=1e-6)
    with pytest.raises(ReadError, match="units must be one of mm, cm, m"):
        read_markers(path, units="inch")


def test_clean_labels():
    labels, meta = clean_labels(["A:LBRO", "B:LBRO", "A:CHIN", "", "*12", "X", "X"], 8)
    assert labels == ["A:LBRO", "B:LBRO", "CHIN", "*3", "*12", "X", "X_2", "*7"]
    assert meta["subjects"] == ["A", "B"] and meta["unlabelled"] == ["*3", "*12", "*7"]
    assert clean_labels(["Sub:M1"], 1, prefix_strip=False)[0] == ["Sub:M1"]


# -- broken parameter sections: the fallback reader ----------------------------------
def _ezc3d_verdict(path: Path) -> str:
    """What ezc3d says about a file, asked in a child process (some broken files crash it)."""
    code = "import ezc3d, sys\ntry:\n    ezc3d.c3d(sys.argv[1]); print('ok')\nexcept Exception as e:\n    print(e)"
    return subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=60).stdout


def test_unrecognised_parameter_type_is_skipped_with_a_warning(tmp_path):
    X = np.random.default_rng(1).uniform(-300, 300, size=(6, 3, 3))
    good = encode_c3d(tmp_path / "good.c3d", X, ["A", "B", "C"], 120.0)
    buf = bytearray(good.read_bytes())
    at = buf.index(b"GAIN", buf.index(b"VENDOR", 512)) + 4 + 2
    assert buf[at] == 4
    buf[at] = 7  # a parameter type no reader knows, in a vendor group (older OptiTrack face exports)
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(bytes(buf))
    assert "Parameter type unrecognized" in _ezc3d_verdict(bad)
    with pytest.warns(C3DWarning, match=r"bad\.c3d.*VENDOR:GAIN \(parameter type 7 unrecognised\)"):
        take = read_markers(bad)
    assert take.meta["reader"] == "numpy" and any("VENDOR:GAIN" in s for s in take.meta["skipped"])
    assert_same_take(take, read_markers(good), atol=0)


def test_ezc3d_rejection_falls_back(tmp_path):
    take = take_with_gaps()
    good = write_markers(take, tmp_path / "good.c3d", parameters={"MOCAPTOOLS:AAA": 1, "MOCAPTOOLS:BBB": 2.5})
    buf = bytearray(good.read_bytes())
    a, b = buf.index(b"AAA", 512), buf.index(b"BBB", 512)
    off_a, off_b = (struct.unpack("<h", buf[i + 3 : i + 5])[0] for i in (a, b))
    buf[a + 3 : a + 5] = struct.pack("<h", off_a + 2 + 3 + off_b)  # AAA's record now jumps over BBB's
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(bytes(buf))
    with pytest.warns(C3DWarning, match="ezc3d rejected the file .*format is not standard"):
        back = read_markers(bad)
    assert back.meta["reader"] == "numpy"
    assert_same_take(back, take, atol=1e-7)
    with pytest.raises(ReadError, match="bad.c3d: ezc3d rejected"):
        read_markers(bad, reader="ezc3d")


def test_unreadable_point_labels_and_rate(tmp_path):
    X = np.random.default_rng(2).uniform(-300, 300, size=(5, 2, 3))
    buf = bytearray(encode_c3d(tmp_path / "g.c3d", X, ["A", "B"], 90.0).read_bytes())
    p = buf.index(b"POINT", 512)
    for name in (b"LABELS", b"RATE"):
        at = buf.index(name, p) + len(name) + 2
        buf[at] = 9
    bad = tmp_path / "b.c3d"
    bad.write_bytes(bytes(buf))
    with pytest.warns(C3DWarning, match="POINT:LABELS"):
        take = read_markers(bad)
    assert take.labels == ["*0", "*1"] and take.rate == 90.0  # the header's rate
    np.testing.assert_allclose(take.positions, X / 1000, rtol=1e-6)


def test_frame_count_parameter_beyond_the_data(tmp_path):
    X = np.random.default_rng(3).uniform(-300, 300, size=(6, 2, 3))
    buf = bytearray(encode_c3d(tmp_path / "g.c3d", X, ["A", "B"], 100.0).read_bytes())
    at = buf.index(b"FRAMES", buf.index(b"POINT", 512)) + 6 + 2 + 2
    buf[at : at + 2] = struct.pack("<h", 60)  # POINT:FRAMES says 60, the header and the data 6
    bad = tmp_path / "frames.c3d"
    bad.write_bytes(bytes(buf))
    with pytest.warns(C3DWarning, match="frame count"):
        take = read_markers(bad)
    assert take.n_frames == 6
    np.testing.assert_allclose(take.positions, X / 1000, rtol=1e-6)


# -- bad files: one line naming the file --------------------------------------------
def _bad_file(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.c3d"
    good = encode_c3d(tmp_path / "good.c3d", np.ones((4, 2, 3)), ["A", "B"], 50.0).read_bytes()
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good[: len(good) - 512 + 140])  # 3.5 of 4 frames of 40 bytes
    elif kind == "short":
        path.write_bytes(good[:100])
    elif kind == "text":
        path.write_text("x,y,z\n1,2,3\n" * 60)
    elif kind in ("rate0", "nopoints"):
        buf = bytearray(good)
        if kind == "rate0":
            buf[20:24] = struct.pack("<f", 0.0)
            at = buf.index(b"RATE", 512) + 4 + 2 + 2
            buf[at : at + 4] = struct.pack("<f", 0.0)
        else:
            buf[2:4] = struct.pack("<h", 0)
            at = buf.index(b"USED", 512) + 4 + 2 + 2
            buf[at : at + 2] = struct.pack("<h", 0)
        path.write_bytes(bytes(buf))
    return path


@pytest.mark.parametrize("kind, needle", [
    ("empty", "empty file"), ("truncated", "truncated C3D file (3 of 4 frames"), ("short", "truncated"),
    ("text", "not a C3D file"), ("rate0", "point rate is 0"), ("nopoints", "no 3D points"),
])
def test_bad_files(tmp_path, kind, needle):
    path = _bad_file(tmp_path, kind)
    with pytest.raises(ReadError) as exc:
        read_markers(path)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and needle in msg and "\n" not in msg
    with pytest.raises(ReadError):
        list(iter_markers(path))


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(ReadError, match="no such file"):
        read_markers(tmp_path / "nope.c3d")
    with pytest.raises(ReadError, match="folder"):
        read_markers(tmp_path)
