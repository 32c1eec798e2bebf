"""Weight curves: N frames × L blendshape weights at a frame rate.

Live Link Face also records head and eye rotations per frame; they travel in
``channels`` (name → (N,) array) so a CSV → glTF → CSV trip keeps them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MocapError, ShapeNameError
from .names import shape_matrix


@dataclass(eq=False)
class Curves:
    """A weight-curve sequence.

    Parameters
    ----------
    weights : array of shape (n_frames, n_shapes)
    shape_names : list of str
    fps : float
        Frames per second, > 0.
    timecode : list of str, optional
        One SMPTE-like timecode per frame (Live Link Face ``HH:MM:SS:FF.fff``).
    channels : dict of str to array of shape (n_frames,)
        Extra per-frame values kept alongside (head yaw/pitch/roll, eye angles).
    meta : dict
        Provenance (source file, generator and seed...).
    """

    weights: np.ndarray
    shape_names: list[str]
    fps: float
    timecode: list[str] | None = None
    channels: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.weights = np.ascontiguousarray(self.weights, dtype=np.float64)
        self.shape_names = [str(s) for s in self.shape_names]
        self.fps = float(self.fps)
        if self.weights.ndim != 2 or self.weights.shape[1] != len(self.shape_names):
            raise MocapError(
                f"curves: weights {self.weights.shape} do not match {len(self.shape_names)} shape names"
            )
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise MocapError(f"curves: frame rate must be a positive number, got {self.fps}")
        if not np.isfinite(self.weights).all():
            bad = np.argwhere(~np.isfinite(self.weights))[0]
            raise MocapError(
                f"curves: weight of {self.shape_names[bad[1]]!r} at frame {bad[0]} is not a finite number"
            )
        n = self.weights.shape[0]
        self.channels = {k: np.asarray(v, dtype=np.float64) for k, v in self.channels.items()}
        for k, v in self.channels.items():
            if v.shape != (n,):
                raise MocapError(f"curves: channel {k!r} has shape {v.shape}, expected ({n},)")
        if self.timecode is not None:
            self.timecode = [str(t) for t in self.timecode]
        if self.timecode is not None and len(self.timecode) != n:
            raise MocapError(f"curves: {len(self.timecode)} timecodes for {n} frames")

    @property
    def n_frames(self) -> int:
        return self.weights.shape[0]

    @property
    def n_shapes(self) -> int:
        return self.weights.shape[1]

    @property
    def duration(self) -> float:
        """Seconds from the first to one frame past the last."""
        return self.n_frames / self.fps

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_frames) / self.fps

    def resample(self, fps: float) -> "Curves":
        """The same motion at another frame rate (linear interpolation; timecode dropped)."""
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise MocapError(f"curves: frame rate must be a positive number, got {fps}")
        if self.n_frames == 0:
            return Curves(self.weights, list(self.shape_names), fps, None, dict(self.channels),
                          dict(self.meta, resampled_from=self.fps))
        n = int(np.floor((self.n_frames - 1) * fps / self.fps + 1e-9)) + 1  # never extrapolate past the last frame
        t_new = np.arange(n) / fps
        t_old = self.times
        W = np.stack([np.interp(t_new, t_old, w) for w in self.weights.T], axis=1)
        ch = {k: np.interp(t_new, t_old, v) for k, v in self.channels.items()}
        return Curves(W, list(self.shape_names), fps, None, ch, dict(self.meta, resampled_from=self.fps))

    def slice(self, start: int = 0, stop: int | None = None) -> "Curves":
        """Frames ``start:stop``."""
        tc = None if self.timecode is None else self.timecode[start:stop]
        ch = {k: v[start:stop] for k, v in self.channels.items()}
        return Curves(self.weights[start:stop], list(self.shape_names), self.fps, tc, ch, dict(self.meta))

    def conform(
        self,
        shape_names: Sequence[str],
        mapping: Mapping[str, Sequence[str]] | None = None,
        *,
        min_matched: float = 0.5,
        source: str = "curves",
    ) -> "Curves":
        """These curves expressed in another shape set (a rig's), via :func:`names.shape_matrix`.

        Raises :class:`ShapeNameError` when fewer than ``min_matched`` of the
        target shapes are driven: that is a wrong file, not a naming variant.
        """
        if list(shape_names) == self.shape_names:
            return self
        M, unmatched, undriven = shape_matrix(self.shape_names, shape_names, mapping)
        driven = len(shape_names) - len(undriven)
        if driven < min_matched * len(shape_names):
            raise ShapeNameError(
                f"{source}: shape names do not match the rig ({driven} of {len(shape_names)} rig shapes "
                f"driven; e.g. curves have {self.shape_names[:3]}, rig has {list(shape_names)[:3]}); "
                "pass a mapping file"
            )
        meta = dict(self.meta, unmatched_shapes=unmatched, undriven_shapes=undriven)
        return Curves(self.weights @ M, list(shape_names), self.fps, self.timecode, dict(self.channels), meta)
