"""A well-posed Gaussian weight prior from a ROM, whatever the ROM's channels look like.

Real ROMs are not full rank: a Live Link Face CSV has one column for the two
halves of ``browInnerUp`` and ``cheekPuff`` (the two rig shapes move exactly
together), some shapes are never moved (``tongueOut``, or a shape the file
lacks and :meth:`Curves.conform` filled with zeros), and a short ROM has fewer
frames than the rig has shapes. The sample covariance is then singular and a
MAP solve cannot invert it.

:func:`rom_prior` fixes this at the mechanism: the correlations are shrunk
towards the identity by the Ledoit–Wolf estimate (scikit-learn), which is
positive definite for any data, and a shape the ROM never moves gets the
variance of a weight uniform on its bounds (the prior then says nothing about
it, rather than pinning it at zero). :func:`diagnose_rom` names the channels
that were tied or filled, for one warning at training time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: A shape whose ROM weight moves less than this (standard deviation) is "never moved".
STILL_STD = 1e-6
#: Two shapes whose ROM weights correlate above this are "tied" (driven by one channel).
TIED_CORRELATION = 0.9999
#: Smallest eigenvalue of the prior's correlation matrix, after shrinkage (numerical safety).
EIGEN_FLOOR = 1e-6


@dataclass(frozen=True)
class RomDiagnosis:
    """What a ROM's channels look like to a prior: tied pairs and still shapes."""

    tied: list[tuple[str, str]] = field(default_factory=list)
    still: list[str] = field(default_factory=list)

    def message(self, source: str = "ROM") -> str | None:
        """One line for the user, or None when every channel moves on its own."""
        parts = []
        if self.tied:
            pairs = ", ".join(f"{a}={b}" for a, b in self.tied[:4]) + (" ..." if len(self.tied) > 4 else "")
            parts.append(f"{len(self.tied)} shape pair(s) move together ({pairs}), so the prior cannot tell them apart "
                         "and ties them (the markers decide)")
        if self.still:
            names = ", ".join(self.still[:4]) + (" ..." if len(self.still) > 4 else "")
            parts.append(f"{len(self.still)} shape(s) never move ({names}), so the prior is left flat for them")
        return f"{source}: " + "; ".join(parts) if parts else None


def diagnose_rom(W: np.ndarray, shape_names: Sequence[str]) -> RomDiagnosis:
    """Tied and still channels of ROM weights ``W`` (N, L)."""
    W = np.asarray(W, dtype=np.float64)
    std = W.std(0)
    moving = np.flatnonzero(std > STILL_STD)
    still = [shape_names[i] for i in np.flatnonzero(std <= STILL_STD)]
    tied = []
    if moving.size > 1:
        Z = (W[:, moving] - W[:, moving].mean(0)) / std[moving]
        R = (Z.T @ Z) / W.shape[0]
        for i, j in zip(*np.nonzero(np.triu(R, 1) > TIED_CORRELATION)):
            tied.append((shape_names[moving[i]], shape_names[moving[j]]))
    return RomDiagnosis(tied, still)


def rom_prior(W: np.ndarray, lo: np.ndarray | None = None, hi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean (L,) and positive-definite covariance (L, L) of ROM weights ``W`` (N, L).

    Correlations of the moving shapes are shrunk by Ledoit–Wolf (its optimal
    shrinkage intensity, no setting to choose) and floored at
    :data:`EIGEN_FLOOR`; variances are the ROM's own. Still shapes get the
    variance of a uniform weight on ``[lo, hi]`` (default [0, 1]) and no
    correlation. Works for any N ≥ 1.
    """
    from sklearn.covariance import ledoit_wolf

    W = np.asarray(W, dtype=np.float64)
    if W.ndim != 2 or W.shape[0] < 1:
        raise ValueError(f"ROM weights must be (n_frames >= 1, n_shapes), got {W.shape}")
    L = W.shape[1]
    lo = np.zeros(L) if lo is None else np.broadcast_to(np.asarray(lo, dtype=np.float64), (L,))
    hi = np.ones(L) if hi is None else np.broadcast_to(np.asarray(hi, dtype=np.float64), (L,))
    mean = W.mean(0)
    std = W.std(0)
    moving = std > STILL_STD
    flat = np.where(hi > lo, (hi - lo) ** 2 / 12.0, 1.0 / 12.0)
    cov = np.diag(flat)
    if moving.any():
        Z = (W[:, moving] - mean[moving]) / std[moving]
        R = ledoit_wolf(Z, assume_centered=True)[0] if W.shape[0] > 1 else np.eye(int(moving.sum()))
        lam, Q = np.linalg.eigh((R + R.T) / 2.0)
        R = (Q * np.maximum(lam, EIGEN_FLOOR)) @ Q.T
        s = std[moving]
        cov[np.ix_(moving, moving)] = R * np.outer(s, s)
    return mean, (cov + cov.T) / 2.0
