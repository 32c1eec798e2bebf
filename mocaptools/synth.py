"""Synthetic weight curves: a range-of-motion (ROM) take and test performances.

The paper trains on one ROM sequence per actor ("freely explore the
deformation capability of his/her face", 1 min 30 to 2 min) and tests on
short expressive sequences (§4.2). A solver learns the ROM's statistics as
its prior, so :func:`rom` explores each shape alone, then symmetric pairs,
then the usual FACS combinations, then random smooth co-activations;
:func:`performance` makes a different kind of motion: speech-like jaw and lip
motion at a syllable rhythm, expressions, blinks and gaze.

Both work from shape *names* (ICT ``eyeBlink_L``, ARKit ``eyeBlinkLeft``,
Live Link ``EyeBlinkLeft``, the sample rig) through :mod:`mocaptools.names`;
names they do not know are still explored alone (ROM) or given small random
activations (performance). Every frame obeys the rig rules: weights in
[0, 1]; ``mouthClose <= jawOpen`` (a corrective meant with ``jawOpen``, zero
when there is no ``jawOpen``); ``eyeWide <= 1 - eyeBlink`` on each side; an
opposed pair (``jawLeft``/``jawRight``, ``mouthLeft``/``mouthRight``,
``eyeLookUp``/``eyeLookDown``, ``eyeLookIn``/``eyeLookOut`` of one eye) is
never active together.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .curves import Curves
from .errors import MocapError
from .names import canonical, split_side

#: Recorded in ``curves.meta``; bump when the generated motion changes.
SYNTH_VERSION = 1

# Nominal segment lengths of the ROM's scripted phases, seconds.
_SINGLE_S = 1.5
_PAIR_S = 1.5
_COMBO_S = 2.5
# Share of a ROM kept for random co-activations when the scripted phases are compressed.
_RANDOM_SHARE = 0.25
# Fewest frames a scripted segment may have (rise, a held peak, fall).
_MIN_SEGMENT_FRAMES = 8

# Facial expressions as (base, side or None for every side, weight). Bases
# the shape set lacks are skipped; sides fall back to an unsided shape.
_COMBOS: dict[str, list[tuple[str, str | None, float]]] = {
    "smile": [("mouthSmile", None, 0.9), ("cheekSquint", None, 0.6), ("eyeSquint", None, 0.4)],
    "surprise": [("browInnerUp", None, 0.9), ("browOuterUp", None, 0.9), ("eyeWide", None, 0.8), ("jawOpen", None, 0.5)],
    "anger": [("browDown", None, 0.9), ("noseSneer", None, 0.5), ("mouthPress", None, 0.6), ("mouthFrown", None, 0.4),
              ("eyeSquint", None, 0.3)],
    "disgust": [("noseSneer", None, 0.9), ("mouthUpperUp", None, 0.7), ("browDown", None, 0.4), ("cheekSquint", None, 0.4),
                ("mouthFrown", None, 0.3)],
    "sadness": [("browInnerUp", None, 0.8), ("mouthFrown", None, 0.7), ("mouthShrugLower", None, 0.3),
                ("eyeSquint", None, 0.2)],
    "fear": [("browInnerUp", None, 0.9), ("browOuterUp", None, 0.5), ("eyeWide", None, 0.9), ("mouthStretch", None, 0.6),
             ("jawOpen", None, 0.25)],
    "pucker": [("mouthPucker", None, 0.9), ("mouthFunnel", None, 0.2)],
    "funnel": [("mouthFunnel", None, 0.9), ("jawOpen", None, 0.25)],
    "jaw_closed_lips": [("jawOpen", None, 0.7), ("mouthClose", None, 0.6)],
    "wide_mouth": [("jawOpen", None, 0.9), ("mouthStretch", None, 0.5), ("mouthLowerDown", None, 0.5),
                   ("mouthUpperUp", None, 0.3)],
    "puff": [("cheekPuff", None, 0.9), ("mouthPress", None, 0.3)],
    "smirk_left": [("mouthSmile", "Left", 0.8), ("cheekSquint", "Left", 0.4), ("mouthDimple", "Left", 0.3)],
    "smirk_right": [("mouthSmile", "Right", 0.8), ("cheekSquint", "Right", 0.4), ("mouthDimple", "Right", 0.3)],
    "sneer_left": [("noseSneer", "Left", 0.8), ("mouthUpperUp", "Left", 0.5)],
    "gaze_left": [("eyeLookOut", "Left", 0.8), ("eyeLookIn", "Right", 0.8)],
    "gaze_right": [("eyeLookIn", "Left", 0.8), ("eyeLookOut", "Right", 0.8)],
}
# Expressions a performance draws from.
_PERFORMANCE_EXPRESSIONS = ("smile", "surprise", "anger", "disgust", "sadness", "fear", "smirk_left", "smirk_right")

# Visemes of the speech model: (base, weight) per syllable class.
_VISEMES: list[list[tuple[str, float]]] = [
    [("jawOpen", 0.5), ("mouthLowerDown", 0.3), ("mouthStretch", 0.15)],                  # a
    [("jawOpen", 0.2), ("mouthStretch", 0.35), ("mouthSmile", 0.15), ("mouthUpperUp", 0.1)],  # e, i
    [("jawOpen", 0.25), ("mouthFunnel", 0.5), ("mouthPucker", 0.2)],                     # o
    [("jawOpen", 0.1), ("mouthPucker", 0.6), ("mouthFunnel", 0.3)],                      # u
    [("jawOpen", 0.08), ("mouthClose", 0.07), ("mouthPress", 0.4), ("mouthRollLower", 0.1)],  # m, b, p
    [("jawOpen", 0.1), ("mouthRollLower", 0.4), ("mouthUpperUp", 0.2)],                  # f, v
]

# Shapes with their own generator in the random parts (not independent groups).
_SPECIAL = {"mouthclose", "eyeblink", "eyelookin", "eyelookout", "eyelookup", "eyelookdown",
            "jawleft", "jawright", "mouthleft", "mouthright"}
# Pairs of bases that cannot be active together (on the same side).
_OPPOSED = (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight"), ("eyeLookUp", "eyeLookDown"),
            ("eyeLookIn", "eyeLookOut"))


class _Index:
    """Columns of a shape set by canonical base name and side."""

    def __init__(self, names: Sequence[str]) -> None:
        self.by_base: dict[str, dict[str, int]] = {}
        for i, name in enumerate(names):
            base, side = split_side(canonical(name))
            self.by_base.setdefault(base.lower(), {}).setdefault(side, i)

    def cols(self, base: str, side: str | None = None) -> list[int]:
        """Columns of ``base`` (every side when ``side`` is None; unsided fallback)."""
        sides = self.by_base.get(base.lower(), {})
        if side is None:
            return sorted(sides.values())
        if side in sides:
            return [sides[side]]
        return [sides[""]] if "" in sides else []

    def one(self, base: str, side: str = "") -> int | None:
        found = self.cols(base, side)
        return found[0] if found else None

    def combo(self, name: str) -> list[tuple[int, float]]:
        out: dict[int, float] = {}
        for base, side, weight in _COMBOS[name]:
            for c in self.cols(base, side):
                out.setdefault(c, weight)
        return sorted(out.items())


#: Longest synthetic take (frames): 4.6 h at 30 fps, about 200 MB of weights for 52 shapes.
MAX_FRAMES = 500_000


def _check(shape_names: Sequence[str], seconds: float, fps: float, what: str) -> tuple[list[str], int]:
    names = [str(n) for n in shape_names]
    if not names:
        raise MocapError(f"{what}: no shape names given")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise MocapError(f"{what}: duplicate shape names {dup}")
    if not (np.isfinite(seconds) and seconds > 0):
        raise MocapError(f"{what}: seconds must be a positive number, got {seconds}")
    if not (np.isfinite(fps) and fps > 0):
        raise MocapError(f"{what}: fps must be a positive number, got {fps}")
    if seconds * fps > MAX_FRAMES:
        raise MocapError(f"{what}: {seconds:g} s at {fps:g} fps is {seconds * fps:.0f} frames; "
                         f"synthetic takes are at most {MAX_FRAMES} frames")
    return names, max(1, int(round(seconds * fps)))


def _envelope(n: int, rest: float = 0.05, rise: float = 0.3, hold: float = 0.3, fall: float = 0.3) -> np.ndarray:
    """Onset–hold–release of ``n`` frames with raised-cosine ramps (fractions of ``n``)."""
    t = (np.arange(n) + 0.5) / n
    a, b = rest, rest + rise
    c, d = b + hold, b + hold + fall
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip((t - a) / rise, 0, 1))
    down = 0.5 + 0.5 * np.cos(np.pi * np.clip((t - c) / fall, 0, 1))
    return np.where(t < c, up, down) * (t < d) * (t >= a)


def _softclip(x: np.ndarray, knee: float = 0.75) -> np.ndarray:
    """Identity below ``knee``, then a smooth (C1) approach to 1: sums stay in [0, 1)."""
    x = np.maximum(x, 0.0)
    top = knee + (1 - knee) * np.tanh((x - knee) / (1 - knee))
    return np.where(x <= knee, x, top)


def _smooth_steps(rng: np.random.Generator, n: int, fps: float, hold: tuple[float, float],
                  scale: float, p_zero: float) -> np.ndarray:
    """Piecewise-constant random targets joined by quick smooth moves (gaze saccades)."""
    out = np.zeros(n)
    pos, level = 0, 0.0
    while pos < n:
        target = 0.0 if rng.random() < p_zero else rng.uniform(-scale, scale)
        move = max(1, int(round(rng.uniform(0.04, 0.1) * fps)))
        stay = max(1, int(round(rng.uniform(*hold) * fps)))
        t = np.arange(1, move + 1) / move
        seg = np.concatenate([level + (target - level) * t * t * (3 - 2 * t), np.full(stay, target)])
        out[pos : pos + seg.size] = seg[: n - pos]
        pos += seg.size
        level = target
    return out


def _signed_into(W: np.ndarray, signal: np.ndarray, neg: Sequence[int], pos: Sequence[int], sl: slice) -> None:
    """Write a signed signal as two opposed shape groups (never both active)."""
    for c in neg:
        W[sl, c] = np.maximum(-signal, 0.0)
    for c in pos:
        W[sl, c] = np.maximum(signal, 0.0)


def _gaze_into(W: np.ndarray, idx: _Index, rng: np.random.Generator, sl: slice, fps: float) -> None:
    """Conjugate eye movements: yaw > 0 looks to the subject's left (+x)."""
    n = sl.stop - sl.start
    yaw = _smooth_steps(rng, n, fps, (0.4, 2.5), 0.8, 0.35)
    pitch = _smooth_steps(rng, n, fps, (0.5, 3.0), 0.6, 0.45)
    _signed_into(W, yaw, idx.cols("eyeLookIn", "Left") + idx.cols("eyeLookOut", "Right"),
                 idx.cols("eyeLookOut", "Left") + idx.cols("eyeLookIn", "Right"), sl)
    _signed_into(W, pitch, idx.cols("eyeLookDown"), idx.cols("eyeLookUp"), sl)


def _lateral_into(W: np.ndarray, idx: _Index, rng: np.random.Generator, sl: slice, fps: float,
                  rate: float, amp: tuple[float, float]) -> None:
    """Sideways jaw and mouth motion: smooth bumps to one side or the other (``rate`` per second)."""
    n = sl.stop - sl.start
    for a, b in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
        neg, pos = idx.cols(a), idx.cols(b)
        if not (neg or pos):
            continue
        signal = np.zeros(n)
        for _ in range(rng.poisson(rate * n / fps)):
            length = min(n, max(4, int(round(rng.uniform(0.6, 2.0) * fps))))
            start = int(rng.integers(0, n - length + 1))
            signal[start : start + length] += rng.choice([-1.0, 1.0]) * rng.uniform(*amp) * _envelope(length, rest=0.0)
        _signed_into(W, np.clip(signal, -1.0, 1.0), neg, pos, sl)


def _blinks_into(W: np.ndarray, idx: _Index, rng: np.random.Generator, sl: slice, fps: float,
                 interval: tuple[float, float]) -> None:
    """Blinks (0.2-0.35 s, both eyes, now and then one) every ``interval`` seconds."""
    cols_l, cols_r = idx.cols("eyeBlink", "Left"), idx.cols("eyeBlink", "Right")
    if not cols_l and not cols_r:
        return
    pos = sl.start + int(round(rng.uniform(0.3, interval[0]) * fps))
    while True:
        n = max(3, int(round(rng.uniform(0.2, 0.35) * fps)))
        if pos + n > sl.stop:
            break
        env = rng.uniform(0.85, 1.0) * _envelope(n, rest=0.0, rise=0.4, hold=0.15, fall=0.45)
        wink = rng.random()
        cols = cols_l + cols_r if wink > 0.1 else (cols_l if wink < 0.05 else cols_r)
        for c in set(cols):
            W[pos : pos + n, c] = np.maximum(W[pos : pos + n, c], env)
        pos += n + int(round(rng.uniform(*interval) * fps))


def _enforce(W: np.ndarray, idx: _Index) -> np.ndarray:
    """The rig rules on every frame (see the module docstring)."""
    np.clip(W, 0.0, 1.0, out=W)
    for side in ("Left", "Right", ""):
        blink, wide = idx.by_base.get("eyeblink", {}).get(side), idx.by_base.get("eyewide", {}).get(side)
        if blink is not None and wide is not None:
            W[:, wide] *= 1.0 - W[:, blink]
    close, jaw = idx.one("mouthClose"), idx.one("jawOpen")
    if close is not None:
        W[:, close] = 0.0 if jaw is None else np.minimum(W[:, close], W[:, jaw])
    for a, b in _OPPOSED:
        for side in ("Left", "Right", ""):
            ca, cb = idx.by_base.get(a.lower(), {}).get(side), idx.by_base.get(b.lower(), {}).get(side)
            if ca is not None and cb is not None:
                both = np.minimum(W[:, ca], W[:, cb])
                W[:, ca] -= both
                W[:, cb] -= both
    return W


@dataclass(frozen=True)
class _Segment:
    phase: str
    cols: tuple[int, ...]
    peaks: tuple[float, ...]
    nominal: float  # seconds before compression


def _scripted(names: list[str], idx: _Index, rng: np.random.Generator) -> list[_Segment]:
    """The ROM's single, pair and combination segments, in order."""
    jaw, close = idx.one("jawOpen"), idx.one("mouthClose")
    segs = []
    for c in range(len(names)):
        if c == close and jaw is not None:
            peak = rng.uniform(0.6, 1.0)
            segs.append(_Segment("single", (jaw, c), (peak, peak * rng.uniform(0.85, 1.0)), _SINGLE_S))
        else:
            segs.append(_Segment("single", (c,), (rng.uniform(0.55, 1.0),), _SINGLE_S))
    for base in sorted(idx.by_base):
        sides = idx.by_base[base]
        if "Left" in sides and "Right" in sides and base not in ("eyelookin", "eyelookout"):
            peak = rng.uniform(0.55, 1.0)
            segs.append(_Segment("pair", (sides["Left"], sides["Right"]),
                                 (peak, peak * rng.uniform(0.9, 1.0)), _PAIR_S))
    for name in _COMBOS:
        cols = idx.combo(name)
        if len(cols) < 2:  # one shape alone is already in the single phase
            continue
        scale = rng.uniform(0.75, 1.0)
        segs.append(_Segment("combo:" + name, tuple(c for c, _ in cols), tuple(scale * w for _, w in cols), _COMBO_S))
    return segs


def _random_phase(W: np.ndarray, idx: _Index, rng: np.random.Generator, sl: slice, fps: float,
                  active: float = 4.0) -> None:
    """Random smooth co-activations: single groups, symmetric pairs and expressions."""
    n = sl.stop - sl.start
    if n < 4:
        return
    S = np.zeros((n, W.shape[1]))
    groups = [sides for base, sides in sorted(idx.by_base.items()) if base not in _SPECIAL]
    combos = [name for name in _COMBOS if not name.startswith("gaze") and len(idx.combo(name)) >= 2]
    mean_len = 1.35
    n_events = rng.poisson(active * (n / fps) / mean_len)
    for _ in range(n_events):
        length = min(n, max(4, int(round(rng.uniform(0.5, 2.2) * fps))))
        start = int(rng.integers(0, n - length + 1))
        rise = rng.uniform(0.2, 0.45)
        env = _envelope(length, rest=0.0, rise=rise, hold=max(0.0, 1 - 2 * rise - 0.02), fall=rise)
        amp = rng.uniform(0.3, 1.0)
        if combos and rng.random() < 0.35:
            for c, w in idx.combo(combos[rng.integers(len(combos))]):
                S[start : start + length, c] += amp * w * env
        elif groups:
            sides = groups[rng.integers(len(groups))]
            cols = list(sides.values())
            if len(cols) > 1 and rng.random() < 0.35:
                cols = [cols[rng.integers(len(cols))]]
            for c in cols:
                S[start : start + length, c] += amp * rng.uniform(0.8, 1.0) * env
    W[sl] = _softclip(S)
    jaw, close = idx.one("jawOpen"), idx.one("mouthClose")
    if close is not None and jaw is not None:
        frac = np.zeros(n)
        for _ in range(rng.poisson(0.5 * n / fps)):
            length = min(n, max(4, int(round(rng.uniform(0.5, 2.0) * fps))))
            start = int(rng.integers(0, n - length + 1))
            frac[start : start + length] += rng.uniform(0.5, 1.0) * _envelope(length, rest=0.0)
        W[sl, close] = W[sl, jaw] * _softclip(frac)
    _gaze_into(W, idx, rng, sl, fps)
    _lateral_into(W, idx, rng, sl, fps, rate=0.25, amp=(0.3, 0.9))
    _blinks_into(W, idx, rng, sl, fps, (2.0, 5.0))


def rom(shape_names: Sequence[str], *, seconds: float = 100.0, fps: float = 30.0, seed: int = 0) -> Curves:
    """A synthetic range-of-motion take for a shape set.

    Phases, in order: every shape alone (raised-cosine onset, hold, release;
    peak in (0.55, 1]; ``mouthClose`` always rides on a ``jawOpen`` of at least
    its value), every left/right pair together, the FACS combinations the set
    supports (smile, surprise, anger, disgust, sadness, fear, pucker, funnel,
    jaw open with closed lips, puffed cheeks, one-sided smirks, gaze left and
    right) with blinks sprinkled in, then random smooth co-activations until
    ``seconds``. The scripted phases take 1.5 s per shape or pair and 2.5 s
    per combination; when that exceeds 75 % of ``seconds`` all their segments
    shrink by the same factor so that 25 % is left for co-activations.

    Parameters
    ----------
    shape_names : sequence of str
        The rig's shape names (any ARKit spelling; unknown names are explored alone).
    seconds : float, default=100.0
    fps : float, default=30.0
    seed : int, default=0
        Same seed, same curves.

    Returns
    -------
    Curves
        ``meta`` holds ``generator``, ``version``, ``seed``, ``seconds`` and
        ``segments`` (phase, shapes, start and stop frames of each scripted segment).

    Raises
    ------
    MocapError
        Empty or duplicate names, non-positive durations, or ``seconds`` too
        short for 8 frames per scripted segment.
    """
    names, n = _check(shape_names, seconds, fps, "rom")
    rng = np.random.default_rng(seed)
    idx = _Index(names)
    segs = _scripted(names, idx, rng)
    nominal = sum(s.nominal for s in segs)
    factor = min(1.0, (1 - _RANDOM_SHARE) * seconds / nominal)
    # Round the segment boundaries, not the lengths, so rounding does not accumulate.
    bounds = np.round(np.cumsum([0.0] + [s.nominal * factor * fps for s in segs])).astype(np.int64)
    lengths = np.diff(bounds).tolist()
    if min(lengths) < _MIN_SEGMENT_FRAMES:
        need = _MIN_SEGMENT_FRAMES / (_SINGLE_S * fps) * nominal / (1 - _RANDOM_SHARE)
        raise MocapError(
            f"rom: {seconds:g} s at {fps:g} fps is too short for {len(names)} shapes "
            f"(needs at least {np.ceil(need):.0f} s)"
        )
    W = np.zeros((n, len(names)))
    pos = 0
    records = []
    combo_start = None
    for seg, length in zip(segs, lengths):
        env = _envelope(length)
        for c, peak in zip(seg.cols, seg.peaks):
            W[pos : pos + length, c] = peak * env
        if combo_start is None and seg.phase.startswith("combo"):
            combo_start = pos
        records.append({"phase": seg.phase, "shapes": [names[c] for c in seg.cols],
                        "start": pos, "stop": pos + length})
        pos += length
    if combo_start is not None:
        _blinks_into(W, idx, rng, slice(combo_start, pos), fps, (2.0, 5.0))
    _random_phase(W, idx, rng, slice(pos, n), fps)
    _enforce(W, idx)
    meta = {"generator": "mocaptools.synth.rom", "version": SYNTH_VERSION, "seed": int(seed),
            "seconds": float(seconds), "compression": float(factor), "segments": records}
    return Curves(W, names, fps, meta=meta)


def _speech(W: np.ndarray, idx: _Index, rng: np.random.Generator, fps: float) -> list[tuple[int, int]]:
    """Phrases of syllables at 3-6 Hz (a viseme per syllable); returns the phrase spans."""
    n = W.shape[0]
    visemes = [[(c, w) for base, w in v for c in idx.cols(base)] for v in _VISEMES]
    visemes = [v for v in visemes if v]
    spans = []
    pos = int(round(rng.uniform(0.2, 0.8) * fps))
    while visemes and pos < n - 4:
        length = min(n - pos, int(round(rng.uniform(1.5, 4.0) * fps)))
        rate = rng.uniform(3.0, 6.0) * np.exp(np.cumsum(rng.normal(0.0, 0.03, length)))
        phase = np.cumsum(np.clip(rate, 3.0, 6.0)) / fps  # syllables since the phrase start
        syl = np.floor(phase).astype(np.int64)
        shape = 0.5 - 0.5 * np.cos(2 * np.pi * (phase - syl))
        n_syl = syl[-1] + 1
        amp = rng.uniform(0.6, 1.3, n_syl)
        kind = rng.integers(len(visemes), size=n_syl)
        edge = min(length // 2, max(1, int(round(0.12 * fps))))
        window = np.ones(length)
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(edge) / edge)
        window[:edge], window[length - edge :] = ramp, ramp[::-1]
        drive = amp[syl] * shape * window
        for k, v in enumerate(visemes):
            on = drive * (kind[syl] == k)
            for c, w in v:
                W[pos : pos + length, c] += w * on
        spans.append((pos, pos + length))
        pos += length + int(round(rng.uniform(0.3, 1.0) * fps))
    return spans


def performance(shape_names: Sequence[str], *, seconds: float = 20.0, fps: float = 30.0, seed: int = 0) -> Curves:
    """A synthetic test take: speech, expressions, brow emphasis, blinks and gaze.

    Speech is phrases of 1.5-4 s with pauses, at a 3-6 Hz syllable rhythm,
    one viseme per syllable (open vowel, spread, rounded, bilabial with
    ``mouthClose``, labiodental). On top: an expression every ~6 s (smile,
    surprise, anger, disgust, sadness, fear, smirks; slightly asymmetric),
    brow raises at phrase onsets, blinks every 2-6 s, saccadic gaze, a slow
    low-level "tonic" activity of a few shapes, and occasional small
    activations of shapes the models above do not use, and some sideways
    jaw and mouth motion. Same rules as :func:`rom`.

    Parameters
    ----------
    shape_names : sequence of str
    seconds : float, default=20.0
    fps : float, default=30.0
    seed : int, default=0

    Returns
    -------
    Curves
        ``meta``: ``generator``, ``version``, ``seed``, ``seconds``, ``phrases``
        and ``expressions`` (start/stop frames).
    """
    names, n = _check(shape_names, seconds, fps, "performance")
    rng = np.random.default_rng(seed)
    idx = _Index(names)
    L = len(names)
    S = np.zeros((n, L))
    spans = _speech(S, idx, rng, fps)

    expressions = []
    pos = int(round(rng.uniform(0.5, 3.0) * fps))
    available = [e for e in _PERFORMANCE_EXPRESSIONS if idx.combo(e)]
    while available and pos < n - 4:
        name = available[rng.integers(len(available))]
        length = min(n - pos, int(round(rng.uniform(1.8, 4.5) * fps)))
        env = _envelope(length, rest=0.0, rise=rng.uniform(0.15, 0.3), hold=0.4, fall=rng.uniform(0.2, 0.35))
        amp = rng.uniform(0.4, 0.9)
        for c, w in idx.combo(name):
            S[pos : pos + length, c] += amp * w * rng.uniform(0.85, 1.0) * env
        expressions.append({"expression": name, "start": pos, "stop": pos + length})
        pos += length + int(round(rng.uniform(0.8, 3.0) * fps))

    brows = idx.cols("browInnerUp") + idx.cols("browOuterUp")
    for start, _ in spans:
        if brows and rng.random() < 0.5:
            length = min(n - start, int(round(rng.uniform(0.4, 0.9) * fps)))
            env = rng.uniform(0.25, 0.6) * _envelope(length, rest=0.0)
            for c in brows:
                S[start : start + length, c] += env

    known = {c for e in _COMBOS for c, _ in idx.combo(e)}
    known |= {c for v in _VISEMES for base, _ in v for c in idx.cols(base)}
    known |= {c for base in _SPECIAL for c in idx.cols(base)}
    tonic = rng.choice(L, size=min(3, L), replace=False)
    t = np.arange(n) / fps
    for c in tonic:
        period = rng.uniform(6.0, 15.0)
        S[:, c] += rng.uniform(0.05, 0.15) * (0.5 - 0.5 * np.cos(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi)))
    for c in sorted(set(range(L)) - known):
        for _ in range(rng.poisson(max(0.3, 0.1 * n / fps))):
            length = min(n, max(4, int(round(rng.uniform(0.5, 1.5) * fps))))
            start = int(rng.integers(0, n - length + 1))
            S[start : start + length, c] += rng.uniform(0.1, 0.4) * _envelope(length, rest=0.0)

    W = _softclip(S)
    full = slice(0, n)
    _gaze_into(W, idx, rng, full, fps)
    _lateral_into(W, idx, rng, full, fps, rate=0.1, amp=(0.1, 0.4))
    _blinks_into(W, idx, rng, full, fps, (2.0, 6.0))
    _enforce(W, idx)
    meta = {"generator": "mocaptools.synth.performance", "version": SYNTH_VERSION, "seed": int(seed),
            "seconds": float(seconds), "phrases": [list(s) for s in spans], "expressions": expressions}
    return Curves(W, names, fps, meta=meta)
