"""Synthetic ROM and performance curves: determinism, rig rules, phases, name sets."""

from __future__ import annotations

import numpy as np
import pytest

from mocaptools import synth
from mocaptools.errors import MocapError
from mocaptools.names import canonical, split_side
from mocaptools.sample import SHAPE_NAMES

# Apple ARKit's 52 blendshape locations (lower camel case).
ARKIT52 = [
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
]
# Live Link Face CSV spelling: upper camel case.
LIVELINK52 = [n[0].upper() + n[1:] for n in ARKIT52]

NAME_SETS = {"sample": SHAPE_NAMES, "arkit": ARKIT52, "livelink": LIVELINK52}


def _col(names, base, side=""):
    for i, n in enumerate(names):
        b, s = split_side(canonical(n))
        if b.lower() == base.lower() and s == side:
            return i
    return None


def check_rules(curves):
    """Every frame obeys the rig rules the generators promise."""
    W, names = curves.weights, curves.shape_names
    assert np.isfinite(W).all()
    assert W.min() >= 0.0 and W.max() <= 1.0
    jaw, close = _col(names, "jawOpen"), _col(names, "mouthClose")
    if close is not None:
        assert (W[:, close] <= W[:, jaw] + 1e-12).all()
    for side in ("Left", "Right"):
        blink, wide = _col(names, "eyeBlink", side), _col(names, "eyeWide", side)
        if blink is not None and wide is not None:
            assert (W[:, blink] + W[:, wide] <= 1.0 + 1e-12).all()
    for a, b in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
        ca, cb = _col(names, a), _col(names, b)
        if ca is not None and cb is not None:
            assert (np.minimum(W[:, ca], W[:, cb]) == 0).all()
    for side in ("Left", "Right"):
        for a, b in (("eyeLookUp", "eyeLookDown"), ("eyeLookIn", "eyeLookOut")):
            ca, cb = _col(names, a, side), _col(names, b, side)
            if ca is not None and cb is not None:
                assert (np.minimum(W[:, ca], W[:, cb]) == 0).all()


def check_single_segments(curves, expect_pairs=True):
    """Each shape has frames where it alone is active at >= 0.5 (mouthClose: with jawOpen only)."""
    W, names = curves.weights, curves.shape_names
    active = W > 0
    jaw, close = _col(names, "jawOpen"), _col(names, "mouthClose")
    for c, name in enumerate(names):
        if c == close:
            others = np.delete(active, [c, jaw], axis=1).any(1)
        else:
            others = np.delete(active, c, axis=1).any(1)
        alone = ~others & (W[:, c] >= 0.5)
        assert alone.any(), f"{name} is never explored alone"
    # Left/right pairs together, nothing else.
    pairs = {}
    for c, n in enumerate(names):
        base, side = split_side(canonical(n))
        if side:
            pairs.setdefault(base, {})[side] = c
    checked = 0
    for base, sides in pairs.items():
        if len(sides) == 2 and base not in ("eyeLookIn", "eyeLookOut"):
            both = list(sides.values())
            rest = np.delete(active, both, axis=1).any(1)
            assert (~rest & (W[:, both] >= 0.5).all(1)).any(), f"{base} L/R never explored together"
            checked += 1
    assert (checked > 0) == expect_pairs


@pytest.mark.parametrize("label", sorted(NAME_SETS))
def test_rom_rules_and_coverage(label):
    names = NAME_SETS[label]
    curves = synth.rom(names, seconds=60.0, fps=30.0, seed=0)
    assert curves.shape_names == list(names)
    assert curves.weights.shape == (1800, len(names))
    assert curves.fps == 30.0
    check_rules(curves)
    reached = curves.weights.max(0)
    assert (reached >= 0.5).all(), [n for n, r in zip(names, reached) if r < 0.5]
    check_single_segments(curves)


@pytest.mark.parametrize("label", sorted(NAME_SETS))
def test_performance_rules(label):
    names = NAME_SETS[label]
    curves = synth.performance(names, seconds=20.0, fps=30.0, seed=1)
    assert curves.weights.shape == (600, len(names))
    check_rules(curves)
    jaw = _col(names, "jawOpen")
    assert curves.weights[:, jaw].max() > 0.2  # there is speech
    assert curves.meta["phrases"] and curves.meta["generator"] == "mocaptools.synth.performance"


def test_rom_is_deterministic_per_seed():
    a = synth.rom(ARKIT52, seconds=40.0, seed=3)
    b = synth.rom(ARKIT52, seconds=40.0, seed=3)
    c = synth.rom(ARKIT52, seconds=40.0, seed=4)
    assert np.array_equal(a.weights, b.weights)
    assert a.weights.tobytes() == b.weights.tobytes()
    assert not np.array_equal(a.weights, c.weights)
    assert a.meta["seed"] == 3 and a.meta["seconds"] == 40.0 and a.meta["generator"] == "mocaptools.synth.rom"


def test_performance_is_deterministic_per_seed():
    a = synth.performance(SHAPE_NAMES, seed=5)
    b = synth.performance(SHAPE_NAMES, seed=5)
    c = synth.performance(SHAPE_NAMES, seed=6)
    assert a.weights.tobytes() == b.weights.tobytes()
    assert not np.array_equal(a.weights, c.weights)


def test_rom_phases_in_order_and_joined_smoothly():
    curves = synth.rom(SHAPE_NAMES, seconds=100.0, seed=0)
    segs = curves.meta["segments"]
    phases = [s["phase"].split(":")[0] for s in segs]
    assert phases == sorted(phases, key=["single", "pair", "combo"].index)
    assert phases.count("single") == len(SHAPE_NAMES)
    assert [s["start"] for s in segs[1:]] == [s["stop"] for s in segs[:-1]]
    W = curves.weights
    for s in segs:
        # Each scripted segment starts and ends at rest, so consecutive ones join smoothly.
        cols = [SHAPE_NAMES.index(n) for n in s["shapes"]]
        assert W[s["start"], cols].max() < 0.05 and W[s["stop"] - 1, cols].max() < 0.05
    # The rest of the take is random co-activation, several shapes at once.
    tail = W[segs[-1]["stop"]:]
    assert tail.shape[0] > 0.1 * W.shape[0]
    assert ((tail > 0.1).sum(1) >= 2).mean() > 0.3


def test_short_rom_compresses_phases():
    long = synth.rom(ARKIT52, seconds=100.0)
    short = synth.rom(ARKIT52, seconds=40.0)
    assert short.meta["compression"] < long.meta["compression"] < 1.0
    scripted_end = short.meta["segments"][-1]["stop"]
    assert scripted_end <= 0.75 * short.n_frames + 1  # 25 % left for co-activations
    assert (short.weights.max(0) >= 0.5).all()
    loose = synth.rom(SHAPE_NAMES, seconds=200.0)
    assert loose.meta["compression"] == 1.0


def test_too_short_rom_says_how_long_it_must_be():
    with pytest.raises(MocapError, match=r"too short for 52 shapes \(needs at least \d+ s\)"):
        synth.rom(ARKIT52, seconds=5.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"shape_names": []}, "no shape names"),
        ({"shape_names": ["jawOpen", "jawOpen"]}, "duplicate"),
        ({"shape_names": ["jawOpen"], "seconds": 0.0}, "seconds"),
        ({"shape_names": ["jawOpen"], "fps": -1.0}, "fps"),
        ({"shape_names": ["jawOpen"], "seconds": float("nan")}, "seconds"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    for gen in (synth.rom, synth.performance):
        with pytest.raises(MocapError, match=match):
            gen(**kwargs)


def test_unknown_names_are_still_explored():
    names = ["jawOpen", "blink_custom", "Smile-Big", "mouthClose"]
    curves = synth.rom(names, seconds=20.0)
    check_rules(curves)
    check_single_segments(curves, expect_pairs=False)
    perf = synth.performance(names, seconds=10.0)
    check_rules(perf)
    assert perf.weights[:, 1].max() > 0 and perf.weights[:, 2].max() > 0


def test_mouth_close_without_jaw_open_stays_zero():
    curves = synth.rom(["mouthClose", "mouthSmile_L"], seconds=10.0)
    assert (curves.weights[:, 0] == 0).all()
    assert curves.weights[:, 1].max() >= 0.5


def _band_share(x, fps, lo, hi):
    spec = np.abs(np.fft.rfft(x - x.mean())) ** 2
    f = np.fft.rfftfreq(x.size, 1 / fps)
    return spec[(f >= lo) & (f <= hi)].sum() / spec[f > 0.2].sum()


def test_performance_differs_from_rom():
    rom = synth.rom(ARKIT52, seconds=60.0, seed=0)
    perf = synth.performance(ARKIT52, seconds=60.0, seed=0)
    jaw = ARKIT52.index("jawOpen")
    # Speech: the jaw moves at a syllable rhythm, the ROM's jaw does not.
    assert _band_share(perf.weights[:, jaw], 30.0, 2.5, 7.0) > 3 * _band_share(rom.weights[:, jaw], 30.0, 2.5, 7.0)
    # Blinks every 2-6 s.
    blink = perf.weights[:, ARKIT52.index("eyeBlinkLeft")]
    onsets = np.flatnonzero((blink[1:] > 0.5) & (blink[:-1] <= 0.5))
    assert 60 / 6.5 <= onsets.size <= 60 / 1.8
    # Different activity statistics, not a reshuffled ROM.
    assert not np.allclose(rom.weights.mean(0), perf.weights.mean(0), atol=0.02)


def test_curves_drive_the_sample_rig(sample_rig):
    curves = synth.rom(sample_rig.shape_names, seconds=30.0)
    assert curves.conform(sample_rig.shape_names) is curves
    meshes = sample_rig.evaluate(curves.weights[::50])
    assert meshes.shape == (curves.n_frames // 50 + (curves.n_frames % 50 > 0), sample_rig.n_vertices, 3)
    check_rules(synth.performance(sample_rig.shape_names))


@pytest.mark.shared
def test_ict_shape_names(ict_rig):
    names = ict_rig.shape_names
    curves = synth.rom(names, seconds=60.0, seed=2)
    check_rules(curves)
    assert (curves.weights.max(0) >= 0.5).all()
    check_single_segments(curves)
    perf = synth.performance(names, seconds=20.0, seed=2)
    check_rules(perf)
    disp = ict_rig.displacements(perf.weights[::60])
    assert np.isfinite(disp).all() and np.abs(disp).max() < 0.06
