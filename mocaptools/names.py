"""Blendshape names: one normaliser for the ARKit spellings, and shape mapping.

Rigs and recordings spell the same ARKit shape differently: ``eyeBlinkLeft``
(ARKit), ``EyeBlinkLeft`` (Live Link Face CSV), ``eyeBlink_L`` (ICT-FaceKit),
``eyeBlink_l``. Some rigs split symmetric shapes in two (``browInnerUp`` →
``browInnerUp_L`` + ``browInnerUp_R``). :func:`shape_matrix` turns all of this
into one matrix ``M`` so that ``W_target = W_source @ M``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .errors import ReadError, ShapeNameError
from .files import read_json

#: The 52 ARKit blendshapes, spelt and ordered as Live Link Face CSV columns.
ARKIT_52: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen",
    "MouthClose", "MouthFunnel", "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft",
    "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft",
    "MouthStretchRight", "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
    "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
)

# Suffixes meaning the subject's left / right side, longest first.
_SIDE_SUFFIXES = (
    ("_left", "Left"), ("_right", "Right"), ("left", "Left"), ("right", "Right"),
    ("_l", "Left"), ("_r", "Right"), (".l", "Left"), (".r", "Right"),
)
# ARKit shapes whose trailing Left/Right is a direction, not a side.
_DIRECTIONAL = {"jawleft", "jawright", "mouthleft", "mouthright"}


def split_side(name: str) -> tuple[str, str]:
    """Split a shape name into (base, side) with side ``"Left"``, ``"Right"`` or ``""``.

    >>> split_side("eyeBlink_L")
    ('eyeBlink', 'Left')
    >>> split_side("mouthLeft")
    ('mouthLeft', '')
    """
    stripped = name.strip()
    low = stripped.lower()
    if low in _DIRECTIONAL:
        return stripped, ""
    for suffix, side in _SIDE_SUFFIXES:
        if low.endswith(suffix) and len(low) > len(suffix):
            return stripped[: -len(suffix)], side
    return stripped, ""


def canonical(name: str) -> str:
    """The ARKit spelling of a shape name: ``EyeBlink_l`` → ``eyeBlinkLeft``."""
    base, side = split_side(name)
    base = re.sub(r"[\s_.-]+", "", base)
    if not base:
        return name
    return base[0].lower() + base[1:] + side


def key(name: str) -> str:
    """Case-insensitive comparison key of :func:`canonical`."""
    return canonical(name).lower()


def read_mapping(path: str | Path) -> dict[str, list[str]]:
    """Read a user mapping file: JSON ``{"source": "target" | ["t1", "t2"]}``.

    Sources absent from the file are matched by name as usual; a target list
    means the source drives every listed shape.
    """
    path = Path(path)
    raw = read_json(path, "mapping file")
    if not isinstance(raw, dict):
        raise ReadError(f"{path}: a mapping file must hold one JSON object")
    out: dict[str, list[str]] = {}
    for src, dst in raw.items():
        targets = [dst] if isinstance(dst, str) else dst
        if not isinstance(targets, list) or not all(isinstance(t, str) for t in targets):
            raise ReadError(f"{path}: mapping for {src!r} must be a name or a list of names")
        out[str(src)] = targets
    return out


def shape_matrix(
    source: Sequence[str],
    target: Sequence[str],
    mapping: Mapping[str, Sequence[str]] | None = None,
) -> tuple[np.ndarray, list[str], list[str]]:
    """Matrix ``M`` (len(source) × len(target)) with ``W_target = W_source @ M``.

    Rules, in order: an explicit ``mapping`` entry; the same canonical name;
    a source without side driving both sides of a split target
    (``browInnerUp`` → ``_L`` and ``_R``); two sided sources averaged into an
    unsplit target. Returns ``(M, unmatched_sources, undriven_targets)``.
    """
    mapping = dict(mapping or {})
    tkeys = {key(t): j for j, t in enumerate(target)}
    M = np.zeros((len(source), len(target)))
    for i, s in enumerate(source):
        if s in mapping:
            targets = mapping[s]
            for t in [targets] if isinstance(targets, str) else targets:
                j = tkeys.get(key(t))
                if j is None:
                    raise ShapeNameError(f"mapping sends {s!r} to {t!r}, which the target does not have")
                M[i, j] = 1.0
            continue
        k = key(s)
        if k in tkeys:
            M[i, tkeys[k]] = 1.0
            continue
        base, side = split_side(canonical(s))
        if not side:
            for sd in ("Left", "Right"):
                j = tkeys.get(key(base + sd))
                if j is not None:
                    M[i, j] = 1.0
        else:
            j = tkeys.get(key(base))
            if j is not None:
                M[i, j] = 0.5
    unmatched = [s for i, s in enumerate(source) if not M[i].any()]
    undriven = [t for j, t in enumerate(target) if not M[:, j].any()]
    return M, unmatched, undriven


def _swap_side_word(word: str) -> str:
    """``Left`` ↔ ``Right`` (or ``L`` ↔ ``R``) keeping the letter case of ``word``."""
    low = word.lower()
    other = {"left": "right", "right": "left", "l": "r", "r": "l"}[low]
    if word.isupper():
        return other.upper()
    if word[0].isupper():
        return other.capitalize()
    return other


def mirror_name(name: str) -> str:
    """The shape (or marker) name of the other side, or the name itself.

    ``eyeBlink_L`` ↔ ``eyeBlink_R``, ``EyeBlinkLeft`` ↔ ``EyeBlinkRight``; the
    directional ARKit shapes swap too (``jawLeft`` ↔ ``jawRight``): a mirrored
    face moves its jaw the other way. Letter case and surrounding whitespace
    are kept, so ``mirror_name(mirror_name(n)) == n``.
    """
    core = name.strip()
    lead = name[: len(name) - len(name.lstrip())]
    trail = name[len(name.rstrip()):]
    base, side = split_side(core)
    if not side:
        if core.lower() not in _DIRECTIONAL:
            return name
        n = 4 if core.lower().endswith("left") else 5
        return lead + core[:-n] + _swap_side_word(core[-n:]) + trail
    tail = core[len(base):]
    n = 4 if tail.lower().endswith("left") else 5 if tail.lower().endswith("right") else 1
    return lead + base + tail[:-n] + _swap_side_word(tail[-n:]) + trail
