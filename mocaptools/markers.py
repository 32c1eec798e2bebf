"""Marker tracks: K labelled 3D points over N frames, the data a capture gives.

Positions are metres in the rig's frame (C3D files are converted on read and
write); a missing sample is NaN in all three coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MocapError

#: Metres per unit of length, as capture files and options spell them: the one unit table (C3D ``POINT:UNITS``,
#: ``solve --units``, BVH output).
METRES_PER_UNIT = {"mm": 1e-3, "millimeters": 1e-3, "millimetres": 1e-3, "cm": 1e-2, "dm": 0.1, "m": 1.0,
                   "meters": 1.0, "metres": 1.0}
#: The units a user may name (an override of what a file declares, BVH output).
UNIT_NAMES = ("mm", "cm", "m")


@dataclass(eq=False)
class MarkerTake:
    """Marker trajectories.

    Parameters
    ----------
    positions : array of shape (n_frames, n_markers, 3)
        Metres; NaN rows are missing samples (occluded, or never seen).
    labels : list of str
    rate : float
        Samples per second, > 0.
    meta : dict
        What the file recorded (source, vendor, units, skipped parameters,
        simulation settings...).
    """

    positions: np.ndarray
    labels: list[str]
    rate: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.labels = [str(s) for s in self.labels]
        self.rate = float(self.rate)
        if self.positions.ndim != 3 or self.positions.shape[2] != 3:
            raise MocapError(f"markers: positions must be (n_frames, n_markers, 3), got {self.positions.shape}")
        if self.positions.shape[1] != len(self.labels):
            raise MocapError(f"markers: {len(self.labels)} labels for {self.positions.shape[1]} markers")
        if not np.isfinite(self.rate) or self.rate <= 0:
            raise MocapError(f"markers: rate must be a positive number, got {self.rate}")
        # a sample is missing as a whole
        self.positions[np.isnan(self.positions).any(-1)] = np.nan

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def n_markers(self) -> int:
        return self.positions.shape[1]

    @property
    def missing(self) -> np.ndarray:
        """Boolean (n_frames, n_markers): True where a sample is missing."""
        return np.isnan(self.positions[..., 0])

    def select(self, labels: list[str]) -> "MarkerTake":
        """Markers in the given label order."""
        idx = {l: i for i, l in enumerate(self.labels)}
        missing = [l for l in labels if l not in idx]
        if missing:
            raise MocapError(f"markers: no marker labelled {missing}")
        cols = [idx[l] for l in labels]
        return MarkerTake(self.positions[:, cols], list(labels), self.rate, dict(self.meta))


def jitter(positions: np.ndarray, sigma_mm: float, rng: np.random.Generator) -> np.ndarray:
    """``positions`` (metres) plus white Gaussian noise of σ ``sigma_mm`` per axis.

    The one virtual-marker jitter of the suite: training pairs, simulated
    captures (the ``jitter`` noise model), evaluation and the paper's cells
    draw it here, so the same generator state gives the same noise everywhere.
    """
    positions = np.asarray(positions)
    return positions + rng.normal(scale=float(sigma_mm) / 1000.0, size=positions.shape)
