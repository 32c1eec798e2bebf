"""The one selection loop of the error-driven layout methods: pick, take, update, until the layout is full.

Greedy D-optimal, QR pivoting, the robust layout and plugins (farthest-point
sampling) differ only in how they score the candidates and what a pick
changes; the loop, the constraints (:class:`~mocaptools.layout.constraints.Picker`:
spacing, mirror pairs, blocked zones), the progress reports and the error
when the constraints cannot be met are written here once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from .constraints import Picker

Progress = Callable[[str, int, int], None]


class Criterion(Protocol):
    """What a method plugs into :func:`select`."""

    def score(self, idx: np.ndarray, partner: np.ndarray) -> np.ndarray | None:
        """Score per marker of the feasible candidates ``idx`` (their partners ``partner``; a pair's score is per marker).

        None: no pick this round (the criterion restarted itself, as QR does when the weight space is spanned).
        """

    def update(self, units: list[int]) -> None:
        """The candidates ``units`` (one, or a mirror pair) were taken."""


def select(picker: Picker, n_free: int, criterion: Criterion, *, method: str,
           progress: Progress | None = None) -> tuple[list[list[int]], list[float]]:
    """Take ``n_free`` markers, each time the feasible candidate of highest score (the first on ties).

    Returns the picks (candidate indices: one per marker, two for a mirror
    pair) and the best score of each pick.
    """
    picks: list[list[int]] = []
    best_scores: list[float] = []
    placed = 0
    while placed < n_free:
        if progress:
            progress(method, placed, n_free)
        idx = np.flatnonzero(picker.feasible(n_free - placed))
        if not idx.size:
            raise picker.fail(n_free, placed)
        score = criterion.score(idx, picker.partner[idx])
        if score is None:
            continue
        k = int(np.argmax(score))
        best_scores.append(float(score[k]))
        units = picker.take(int(idx[k]))
        criterion.update(units)
        picks.append(units)
        placed += len(units)
    if progress:
        progress(method, placed, n_free)
    return picks, best_scores


def per_marker(score: np.ndarray, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
    """A candidate's score per marker it places: halved for a mirror pair."""
    return score / np.where(partner != idx, 2, 1)


__all__ = ["Criterion", "Progress", "per_marker", "select"]
