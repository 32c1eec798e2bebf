"""CSV curves: real Live Link Face takes, the table flavour, round trips and bad files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mocaptools.curves import Curves
from mocaptools.errors import ReadError, ShapeNameError, WriteError
from mocaptools.io import read_curves, write_curves
from mocaptools.io.csvfmt import LIVELINK_CHANNELS, livelink_timecodes
from mocaptools.names import ARKIT_52
from mocaptools.rig import Rig

from test_names import ICT_NAMES

TAKES = [("livelinkface_rom.csv", 4030, 30.0), ("livelinkface_performance.csv", 2028, 30.0),
         ("livelinkface_short_take.csv", 328, 60.0)]


def assert_same_curves(a: Curves, b: Curves, atol: float = 0.0) -> None:
    assert a.shape_names == b.shape_names
    np.testing.assert_allclose(a.weights, b.weights, rtol=0, atol=atol)
    assert a.fps == b.fps
    assert a.timecode == b.timecode
    assert sorted(a.channels) == sorted(b.channels)
    for k in a.channels:
        np.testing.assert_allclose(a.channels[k], b.channels[k], rtol=0, atol=atol)


# -- real Live Link Face takes -----------------------------------------------
@pytest.mark.parametrize("name, frames, fps", TAKES)
def test_real_takes(shared_data, name, frames, fps):
    c = read_curves(shared_data / "curves" / name)
    assert c.n_frames == frames
    assert c.fps == fps
    assert c.shape_names == list(ARKIT_52)
    assert list(c.channels) == list(LIVELINK_CHANNELS)
    assert len(c.timecode) == frames and c.timecode[0].count(":") == 3
    # ARKit weights live in [0, 1]; the iPhone overshoots 1 by a few thousandths at times.
    assert 0.0 <= c.weights.min() and c.weights.max() <= 1.01
    assert c.weights.std(0).max() > 0.1  # a real performance moves
    # Angles in radians: eyes turn by well under 90 degrees (head tracking was off: zeros).
    assert 0.0 < np.abs(c.channels["LeftEyeYaw"]).max() < np.pi / 2
    assert all(np.abs(v).max() < np.pi / 2 for v in c.channels.values())


def test_rom_take_details(shared_data):
    c = read_curves(shared_data / "curves" / "livelinkface_rom.csv")
    assert c.timecode[:2] == ["13:13:04:31.652", "13:13:04:33.651"]
    assert c.weights[0, 0] == 0.1236470118
    assert c.meta["dropped_frames"] > 0  # the take holds 4-frame steps: dropped iPhone frames
    assert read_curves(shared_data / "curves" / "livelinkface_rom.csv", fps=24).fps == 24


def test_rom_livelink_round_trip_is_exact(shared_data, tmp_path):
    src = shared_data / "curves" / "livelinkface_rom.csv"
    c = read_curves(src)
    out = write_curves(c, tmp_path / "rom.csv", flavour="livelink")
    back = read_curves(out)
    assert_same_curves(c, back, atol=1e-6)
    assert out.read_bytes() == src.read_bytes()


def test_short_take_table_round_trip(shared_data, tmp_path):
    c = read_curves(shared_data / "curves" / "livelinkface_short_take.csv")
    back = read_curves(write_curves(c, tmp_path / "t.csv", flavour="table"))
    assert_same_curves(c, back)
    assert back.meta["format"] == "table"


def test_never_overwrites_an_input(shared_data, tmp_path):
    src = tmp_path / "take.csv"
    src.write_bytes((shared_data / "curves" / "livelinkface_short_take.csv").read_bytes())
    before = src.read_bytes()
    with pytest.raises(WriteError, match="refusing to overwrite an input"):
        write_curves(read_curves(src), src, flavour="table", inputs=(src,))
    assert src.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["take.csv"]


# -- writing Live Link from other shape sets ----------------------------------
def ict_curves(n: int = 5, seed: int = 0) -> Curves:
    rng = np.random.default_rng(seed)
    return Curves(rng.random((n, len(ICT_NAMES))), ICT_NAMES, 30.0)


def test_ict_curves_write_livelink_with_merged_and_missing_shapes(tmp_path):
    c = ict_curves()
    path = write_curves(c, tmp_path / "ict.csv")  # auto: 53 of 53 ICT names have an ARKit name
    back = read_curves(path)
    assert back.shape_names == list(ARKIT_52)
    col = {n: i for i, n in enumerate(ICT_NAMES)}
    brow = (c.weights[:, col["browInnerUp_L"]] + c.weights[:, col["browInnerUp_R"]]) / 2
    np.testing.assert_allclose(back.weights[:, ARKIT_52.index("BrowInnerUp")], brow, atol=1e-10)
    np.testing.assert_allclose(back.weights[:, ARKIT_52.index("EyeBlinkLeft")], c.weights[:, col["eyeBlink_L"]], atol=1e-10)
    np.testing.assert_allclose(back.weights[:, ARKIT_52.index("JawRight")], c.weights[:, col["jawRight"]], atol=1e-10)
    assert not back.weights[:, ARKIT_52.index("TongueOut")].any()
    assert all(not v.any() for v in back.channels.values())
    assert back.timecode[:3] == ["00:00:00:00.000", "00:00:00:02.000", "00:00:00:04.000"]
    assert path.read_text().splitlines()[1].split(",")[1] == "61"


def test_auto_flavour_writes_a_table_for_other_names(tmp_path):
    c = Curves(np.eye(3), ["smile", "frown", "jawOpen"], 25.0, channels={"yaw": np.arange(3.0)})
    path = write_curves(c, tmp_path / "x.csv")
    assert path.read_text().splitlines()[0] == "frame,time,smile,frown,jawOpen,channel:yaw"
    back = read_curves(path)
    assert_same_curves(c, back)
    with pytest.raises(WriteError, match="none of the shapes"):
        write_curves(Curves(np.eye(2), ["smile", "frown"], 25.0), tmp_path / "y.csv", flavour="livelink")
    assert not (tmp_path / "y.csv").exists()


def test_mapping_and_rig_options(tmp_path):
    c = Curves(np.array([[0.2, 0.7]]), ["smile", "open"], 30.0)
    mapping = {"smile": ["MouthSmileLeft", "MouthSmileRight"], "open": ["JawOpen"]}
    back = read_curves(write_curves(c, tmp_path / "m.csv", flavour="livelink", mapping=mapping))
    w = dict(zip(back.shape_names, back.weights[0]))
    assert (w["MouthSmileLeft"], w["MouthSmileRight"], w["JawOpen"], w["EyeBlinkLeft"]) == (0.2, 0.2, 0.7, 0.0)
    rig = Rig(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 3, 3)), ["mouthSmile_L", "mouthSmile_R", "jawOpen"])
    table = read_curves(write_curves(c, tmp_path / "r.csv", flavour="table", rig=rig,
                                     mapping={"smile": ["mouthSmile_L", "mouthSmile_R"], "open": "jawOpen"}))
    assert table.shape_names == rig.shape_names
    np.testing.assert_array_equal(table.weights, [[0.2, 0.2, 0.7]])
    with pytest.raises(ShapeNameError):
        write_curves(c, tmp_path / "bad.csv", rig=rig)


def test_generated_timecodes():
    assert livelink_timecodes(3, 60.0) == ["00:00:00:00.000", "00:00:00:01.000", "00:00:00:02.000"]
    assert livelink_timecodes(2, 24.0, start=24 * 3661) == ["01:01:01:00.000", "01:01:01:01.000"]
    assert livelink_timecodes(3, 29.97)[1:] == ["00:00:00:02.002", "00:00:00:04.004"]


@pytest.mark.parametrize("fps", [29.97, 59.94])
def test_ntsc_rates_read_back_as_nominal_live_link_rates(tmp_path, fps):
    c = Curves(np.zeros((120, 52)), ARKIT_52, fps)
    assert read_curves(write_curves(c, tmp_path / "n.csv")).fps == round(fps)


# -- property tests -----------------------------------------------------------
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.sampled_from([10.0, 12.0, 15.0, 20.0, 30.0, 60.0]),
    st.integers(2, 150),
    st.sets(st.sampled_from(LIVELINK_CHANNELS)),
    st.data(),
)
def test_livelink_round_trip(tmp_path, fps, n, chans, data):
    W = data.draw(arrays(np.float64, (n, 52), elements=st.floats(-2, 2)))
    rng = np.random.default_rng(n)
    channels = {c: rng.uniform(-1, 1, n) for c in chans}
    c = Curves(W, ARKIT_52, fps, channels=channels)
    back = read_curves(write_curves(c, tmp_path / "ll.csv", flavour="livelink"))
    assert back.fps == fps and back.n_frames == n
    np.testing.assert_allclose(back.weights, W, rtol=0, atol=1e-9)
    for k in LIVELINK_CHANNELS:
        np.testing.assert_allclose(back.channels[k], channels.get(k, np.zeros(n)), rtol=0, atol=1e-9)
    assert back.timecode == livelink_timecodes(n, fps)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from([24.0, 25.0, 48.0, 50.0, 75.0, 120.0]), st.integers(0, 60))
def test_livelink_rates_off_the_60_base_round_trip_past_one_second(tmp_path, fps, extra):
    n = int(fps) + 2 + extra
    c = Curves(np.zeros((n, 52)), ARKIT_52, fps)
    assert read_curves(write_curves(c, tmp_path / "r.csv", flavour="livelink")).fps == fps


names = st.text(st.characters(blacklist_categories=("Cs", "Cc"), whitelist_characters="\n\t"), min_size=1, max_size=8).filter(
    lambda s: s.strip().lower() not in ("frame", "time", "timecode") and not s.startswith("channel:")
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(names, min_size=0, max_size=6, unique=True),
    st.integers(1, 40),
    st.floats(0.5, 500, allow_nan=False),
    st.booleans(),
    st.lists(names, max_size=3, unique=True),
    st.data(),
)
def test_table_round_trip_is_exact(tmp_path, shapes, n, fps, with_tc, chans, data):
    W = data.draw(arrays(np.float64, (n, len(shapes)), elements=finite))
    channels = {c: data.draw(arrays(np.float64, (n,), elements=finite)) for c in chans}
    tc = [f"t{i}, x" for i in range(n)] if with_tc else None
    c = Curves(W, shapes, fps, tc, channels)
    back = read_curves(write_curves(c, tmp_path / "tab.csv", flavour="table"), fps=None if n > 1 else fps)
    assert back.shape_names == shapes
    np.testing.assert_array_equal(back.weights, W)
    assert back.timecode == tc
    assert back.channels.keys() == channels.keys()
    for k, v in channels.items():
        np.testing.assert_array_equal(back.channels[k], v)
    assert back.fps == pytest.approx(fps, rel=1e-12)


@pytest.mark.parametrize("fps", [24.0, 29.97, 30.0, 59.94, 1000 / 7])
def test_table_rate_is_exact_for_usual_rates(tmp_path, fps):
    c = Curves(np.zeros((500, 1)), ["a"], fps)
    back = read_curves(write_curves(c, tmp_path / "f.csv", flavour="table"))
    assert back.fps == fps if fps != 1000 / 7 else back.fps == pytest.approx(fps, rel=1e-14)


# -- bad files ------------------------------------------------------------------
def livelink_text(n: int = 3) -> tuple[list[str], list[list[str]]]:
    header = ["Timecode", "BlendShapeCount", *ARKIT_52, *LIVELINK_CHANNELS]
    rows = [[f"00:00:00:{2 * i:02d}.000", "61", *["0.5000000000"] * 61] for i in range(n)]
    return header, rows


def write_rows(path, header, rows) -> None:
    path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")


def test_blendshapecount_spelling_variant(tmp_path):
    header, rows = livelink_text()
    header[1] = "BlendshapeCount"
    write_rows(tmp_path / "v.csv", header, rows)
    c = read_curves(tmp_path / "v.csv")
    assert c.n_frames == 3 and c.fps == 30.0  # FF steps by 2 on the iPhone's 60 base


def test_misspelled_column(tmp_path):
    header, rows = livelink_text()
    header[2] = "EyeBlinkLeftt"
    write_rows(tmp_path / "typo.csv", header, rows)
    with pytest.raises(ReadError) as err:
        read_curves(tmp_path / "typo.csv")
    assert str(err.value) == f"{tmp_path / 'typo.csv'}: unknown column 'EyeBlinkLeftt' (did you mean 'EyeBlinkLeft'?)"


def test_missing_column(tmp_path):
    header, rows = livelink_text()
    i = header.index("JawOpen")
    write_rows(tmp_path / "missing.csv", header[:i] + header[i + 1:], [r[:i] + r[i + 1:] for r in rows])
    with pytest.raises(ReadError, match=r"missing\.csv: missing column 'JawOpen'$"):
        read_curves(tmp_path / "missing.csv")


def test_duplicate_shape_column(tmp_path):
    header, rows = livelink_text()
    header[-1] = "eyeBlink_L"
    write_rows(tmp_path / "dup.csv", header, rows)
    with pytest.raises(ReadError, match="'EyeBlinkLeft' and 'eyeBlink_L' are the same ARKit shape"):
        read_curves(tmp_path / "dup.csv")


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "abc", ""])
def test_bad_value_gives_line_and_column(tmp_path, value):
    header, rows = livelink_text()
    rows[1][header.index("MouthClose")] = value
    write_rows(tmp_path / "bad.csv", header, rows)
    with pytest.raises(ReadError, match=r"bad\.csv: line 3, column 'MouthClose': ") as err:
        read_curves(tmp_path / "bad.csv")
    assert "not a" in str(err.value)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty file"),
        ("\n\n", "empty file"),
        ("Timecode,BlendShapeCount,EyeBlinkLeft\n", "header only"),
        ("frame,time,a\n0,0.0,1\n1,0.1\n", "line 3 has 2 fields, the header has 3"),
        ("when,what\n1,2\n", "not a Live Link Face CSV"),
        ("frame,time,a\n0,0.0,1\n2,0.1,1\n", "line 3: frame 2 after 0"),
        ("frame,time,a\n0,0.0,1\n1,0.0,1\n", "line 3: time 0.0 does not increase"),
        ("frame,time,a\n0.5,0.0,1\n", "frame 0.5 is not a whole number"),
        ("frame,time,a,a\n0,0.0,1,1\n", "shape column 'a' appears twice"),
        ("frame,stamp,a\n0,0.0,1\n", "starts with the columns 'frame,time'"),
    ],
)
def test_bad_files(tmp_path, text, message):
    path = tmp_path / "broken.csv"
    path.write_text(text)
    with pytest.raises(ReadError, match=message) as err:
        read_curves(path)
    assert str(err.value).startswith(str(path))


def test_bad_timecode(tmp_path):
    header, rows = livelink_text()
    rows[2][0] = "noon"
    write_rows(tmp_path / "tc.csv", header, rows)
    with pytest.raises(ReadError, match=r"tc\.csv: line 4: timecode 'noon' is not HH:MM:SS:FF\.fff"):
        read_curves(tmp_path / "tc.csv")


def test_bad_fps_option_names_the_file(shared_data):
    path = shared_data / "curves" / "livelinkface_short_take.csv"
    with pytest.raises(ReadError, match=r"livelinkface_short_take\.csv: .*frame rate must be a positive number"):
        read_curves(path, fps=-1)


def test_not_utf8(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(ReadError, match="not UTF-8"):
        read_curves(path)


def test_table_writer_refuses_clashing_or_multiline_names(tmp_path):
    for bad in (["frame"], ["channel:x"], [" Time"], ["a", "a"], ["a\rb"]):
        with pytest.raises(WriteError):
            write_curves(Curves(np.zeros((2, len(bad))), bad, 30.0), tmp_path / "w.csv", flavour="table")
    with pytest.raises(WriteError, match="no frames to write"):
        write_curves(Curves(np.zeros((0, 1)), ["a"], 30.0), tmp_path / "w.csv")
    with pytest.raises(WriteError, match="unknown CSV flavour"):
        write_curves(Curves(np.zeros((2, 1)), ["a"], 30.0), tmp_path / "w.csv", flavour="excel")
    assert not list(tmp_path.iterdir())
