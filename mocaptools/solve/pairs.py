"""Training pairs for the marker → weight mapping (paper §3.1, §4.3).

A frame's input is the 3K marker coordinates flattened ``x1, y1, z1, x2, ...``;
its output is the L blendshape weights. Learned solvers see the inputs
centred and scaled by the statistics of the range-of-motion (ROM) sequence
of the same actor and layout (§4.3); :class:`Normaliser` holds those
statistics and travels with the trained model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SolveError


def flatten_markers(positions: np.ndarray) -> np.ndarray:
    """Marker positions (N, K, 3) → inputs (N, 3K) ordered x, y, z per marker."""
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise SolveError(f"markers must be (n_frames, n_markers, 3), got {P.shape}")
    return P.reshape(P.shape[0], -1)


def unflatten_markers(X: np.ndarray) -> np.ndarray:
    """Inputs (N, 3K) → marker positions (N, K, 3)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] % 3:
        raise SolveError(f"inputs must be (n_frames, 3 * n_markers), got {X.shape}")
    return X.reshape(X.shape[0], -1, 3)


def training_pairs(rig, layout, curves) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free pairs (X (N, 3K), Y (N, L)) from virtual markers of ``layout`` on ``rig``.

    ``curves`` are conformed to the rig's shapes first (ARKit spellings, split
    shapes); a set of curves that drives too few rig shapes raises
    :class:`~mocaptools.errors.ShapeNameError`.
    """
    source = str(curves.meta.get("source", "curves"))
    conformed = curves.conform(rig.shape_names, source=source)
    W = conformed.weights
    return flatten_markers(layout.tracks(rig, W)), W


@dataclass
class Normaliser:
    """Per-input centring and scaling learned on a ROM (paper §4.3).

    ``scale`` is the ROM standard deviation of each input, floored at
    ``floor`` times the median standard deviation: a marker coordinate that
    hardly moves in the ROM (a forehead marker's depth) would otherwise
    turn sub-millimetre noise into many standard deviations.

    Parameters
    ----------
    mean : array of shape (n_inputs,)
    scale : array of shape (n_inputs,)
    """

    mean: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, dtype=np.float64).ravel()
        self.scale = np.asarray(self.scale, dtype=np.float64).ravel()
        if self.mean.shape != self.scale.shape:
            raise SolveError(f"normaliser: mean {self.mean.shape} and scale {self.scale.shape} differ")
        if not (np.isfinite(self.scale).all() and (self.scale > 0).all() and np.isfinite(self.mean).all()):
            raise SolveError("normaliser: mean and scale must be finite, scale > 0")

    @classmethod
    def fit(cls, X: np.ndarray, *, floor: float = 0.05) -> "Normaliser":
        """Statistics of ROM inputs ``X`` (N, n_inputs); NaN entries (missing samples) are ignored."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 2:
            raise SolveError(f"normaliser: need at least 2 frames of (n_frames, n_inputs) inputs, got {X.shape}")
        if np.isnan(X).all(0).any():
            raise SolveError(f"normaliser: inputs {np.flatnonzero(np.isnan(X).all(0))[:5].tolist()} are missing in every frame")
        mean = np.nanmean(X, axis=0)
        std = np.nanstd(X, axis=0)
        ref = float(np.median(std))
        if not ref > 0:
            ref = float(std.max()) if std.max() > 0 else 1.0
        return cls(mean, np.maximum(std, floor * ref))

    @property
    def n_inputs(self) -> int:
        return self.mean.size

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Centred and scaled inputs, same shape as ``X`` (N, n_inputs)."""
        X = self._check(X)
        return (X - self.mean) / self.scale

    def inverse_transform(self, Z: np.ndarray) -> np.ndarray:
        Z = self._check(Z)
        return Z * self.scale + self.mean

    def _check(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_inputs:
            raise SolveError(f"inputs must be (n_frames, {self.n_inputs}), got {X.shape}")
        return X

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "scale": self.scale}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "Normaliser":
        return cls(arrays["mean"], arrays["scale"])
