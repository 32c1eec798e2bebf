"""Reading weight curves from a glTF animation (the ``weights`` channel), resampled to a fixed rate."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ...curves import Curves
from ...errors import ReadError
from .container import _Source, _accessor, _malformed, _open, _samples_of
from .read import _n_targets, _target_names

def _weights_channel(src: _Source, animation: str | None) -> tuple[int, dict, dict]:
    """(animation index, channel, sampler) of the morph-weight channel to read."""
    anims = src.items("animations")
    if not anims:
        raise src.error("has no animation (expected a morph-target 'weights' channel)")
    order = list(range(len(anims)))
    if animation is not None:
        order = [i for i in order if isinstance(anims[i], dict) and anims[i].get("name") == animation]
        if not order:
            names = [a.get("name") or f"#{i}" for i, a in enumerate(anims) if isinstance(a, dict)]
            raise src.error(f"no animation named {animation!r} (animations: {', '.join(map(str, names))})")
    for i in order:
        anim = src.item("animations", i)
        best = None
        face = (anim.get("extras") or {}).get("node") if isinstance(anim.get("extras"), dict) else None
        for ch in anim.get("channels", []):
            target = ch.get("target") or {}
            if target.get("path") != "weights" or target.get("node") is None:
                continue
            mesh = src.item("nodes", target["node"]).get("mesh")
            n = _n_targets(src.item("meshes", mesh)) if mesh is not None else 0
            n = math.inf if n and target["node"] == face else n  # the face node written by mocaptools
            if n and (best is None or n > best[0]):
                best = (n, ch)
        if best is not None:
            samplers = anim.get("samplers") or []
            s = best[1].get("sampler")
            if not isinstance(s, int) or not 0 <= s < len(samplers):
                raise src.error(f"animation {i} channel refers to a missing sampler {s}")
            return i, best[1], samplers[s]
    raise src.error("has no animation with a morph-target 'weights' channel")


def _fps_from_times(times: np.ndarray) -> float:
    """Frame rate from key times (float32 in the file).

    Each key spacing, divided by the median spacing, counts the frames it
    spans (so dropped frames do not bias the rate); a least-squares line
    through all keys gives the period. The result snaps to the closest
    common rate (integer, NTSC n·1000/1001 or its 29.97-style rounding) that
    the float32 noise of the times cannot tell apart, else it is rounded to 1e-6.
    """
    gaps = np.diff(times)
    step = float(np.median(gaps))
    if step <= 0 or np.any(gaps <= 0):
        raise ReadError("key times do not increase")
    frames = np.concatenate([[0.0], np.cumsum(np.maximum(np.round(gaps / step), 1.0))])
    slope = float(np.polyfit(frames, times, 1)[0]) if len(times) > 2 else float(gaps[0])
    fps = 1.0 / slope
    noise = np.finfo(np.float32).eps * float(np.abs(times).max())
    tol = fps * max(1e-7, 6 * noise * math.sqrt(12 / len(times)) / (frames[-1] * slope))
    ntsc = round(fps * 1.001) / 1.001
    candidates = [c for c in (round(fps), ntsc, round(ntsc, 2), round(ntsc, 3)) if c > 0 and abs(c - fps) <= tol]
    if candidates:
        return float(round(min(candidates, key=lambda c: abs(c - fps)), 6))
    return round(fps, 6)


def _resample(times: np.ndarray, values: np.ndarray, grid: np.ndarray, interpolation: str,
              tangents: tuple[np.ndarray, np.ndarray] | None, tol: float) -> np.ndarray:
    """Sample keyed values (N, L) at ``grid`` with the sampler's interpolation.

    A grid time within ``tol`` (the float32 noise) of a key counts as that key.
    """
    k = np.clip(np.searchsorted(times, grid + tol, side="right") - 1, 0, len(times) - 1)
    if interpolation == "STEP" or len(times) == 1:
        return values[k]
    k = np.minimum(k, len(times) - 2)
    dt = times[k + 1] - times[k]
    u = np.clip((grid - times[k]) / dt, 0.0, 1.0)[:, None]
    if interpolation == "CUBICSPLINE" and tangents is not None:
        a_in, b_out = tangents
        u2, u3 = u * u, u * u * u
        return ((2 * u3 - 3 * u2 + 1) * values[k] + (u3 - 2 * u2 + u) * dt[:, None] * b_out[k]
                + (-2 * u3 + 3 * u2) * values[k + 1] + (u3 - u2) * dt[:, None] * a_in[k + 1])
    return values[k] * (1 - u) + values[k + 1] * u


def read_curves(path: str | Path, *, animation: str | None = None) -> Curves:
    """Read morph-target weight curves from a glTF animation.

    Takes the first animation (or the one named ``animation``) with a
    ``weights`` channel; shape names come from the animated mesh's
    targetNames, fps from the animation's extras or the key spacing. Keys
    not on a regular grid are resampled at that rate with the sampler's
    interpolation (LINEAR, STEP, CUBICSPLINE).
    """
    src = _open(path)
    with _malformed(src.path):
        return _read_curves(src, animation)


def _read_curves(src: _Source, animation: str | None) -> Curves:
    path = src.path
    index, channel, sampler = _weights_channel(src, animation)
    anim = src.item("animations", index)
    node = channel["target"]["node"]
    mesh_index = src.item("nodes", node).get("mesh")
    names = _target_names(src, mesh_index)
    L = len(names)
    times = _accessor(src, sampler.get("input"), "animation input").astype(np.float64).ravel()
    values = _accessor(src, sampler.get("output"), "animation output").astype(np.float64).ravel()
    interpolation = sampler.get("interpolation", "LINEAR")
    if interpolation not in ("LINEAR", "STEP", "CUBICSPLINE"):
        raise src.error(f"animation {index} has unknown interpolation {interpolation!r}")
    N = times.size
    if N == 0:
        raise src.error(f"animation {index} has no keys")
    per_key = 3 * L if interpolation == "CUBICSPLINE" else L
    if values.size != N * per_key:
        raise src.error(f"animation {index} has {values.size} weight values for {N} keys × {L} targets"
                        + (" × 3 (CUBICSPLINE)" if interpolation == "CUBICSPLINE" else ""))
    tangents = None
    if interpolation == "CUBICSPLINE":
        cubic = values.reshape(N, 3, L)
        W, tangents = cubic[:, 1], (cubic[:, 0], cubic[:, 2])
    else:
        W = values.reshape(N, L)
    if N > 1 and np.any(np.diff(times) <= 0):
        raise src.error(f"animation {index} key times do not increase")
    extras = anim.get("extras") if isinstance(anim.get("extras"), dict) else {}
    fps = extras.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
        if N < 2:
            raise src.error(f"animation {index} has a single key and no fps in its extras: frame rate unknown")
        try:
            fps = _fps_from_times(times)
        except ReadError as exc:
            raise src.error(str(exc)) from None
    fps = float(fps)
    t0 = float(times[0])
    n_frames = int(round((times[-1] - t0) * fps)) + 1
    grid = t0 + np.arange(n_frames) / fps
    tol = max(1e-3 / fps, 8 * np.finfo(np.float32).eps * max(1.0, abs(float(times[-1]))))
    regular = n_frames == N and np.all(np.abs(times - grid) <= tol)
    meta: dict[str, Any] = dict(extras.get("meta") or {})
    if "source" in meta:
        meta["derived_from"] = meta.pop("source")
    meta.update({"source": str(path), "format": "gltf", "animation": anim.get("name") or f"#{index}",
                 "mesh": src.item("meshes", mesh_index).get("name") or f"#{mesh_index}",
                 "interpolation": interpolation})
    if t0:
        meta["start_time"] = t0
    if extras.get("source_shape_names"):
        meta["source_shape_names"] = list(extras["source_shape_names"])
    timecode = extras.get("timecode")
    stored = extras.get("channels")
    decoded = {k: _samples_of(v) for k, v in stored.items()} if isinstance(stored, dict) else {}
    channels = {k: v for k, v in decoded.items() if v is not None}
    if not regular:
        W = _resample(times, W, grid, interpolation, tangents, tol)
        meta["resampled_from_keys"] = N
        timecode, channels = None, {}
    if not isinstance(timecode, list) or len(timecode) != W.shape[0]:
        timecode = None
    channels = {k: v for k, v in channels.items() if v.shape == (W.shape[0],)}
    return Curves(W, names, fps, [str(t) for t in timecode] if timecode else None, channels, meta)
