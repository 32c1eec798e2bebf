"""Hyperparameter checks worded the same way for every solver (scikit-learn's pattern)."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

from ..errors import SolveError


class SolverParameterError(SolveError, ValueError):
    """A solver hyperparameter is out of range: a :class:`SolveError` and a ``ValueError``."""


def check_number(
    owner: object,
    name: str,
    value: Any,
    *,
    low: float = float("-inf"),
    high: float = float("inf"),
    integer: bool = False,
    low_open: bool = False,
    allow_none: bool = False,
    choices: Sequence[str] = (),
) -> None:
    """Raise :class:`SolverParameterError` unless ``value`` is a number in range (or an allowed word)."""
    if value is None and allow_none:
        return
    if isinstance(value, str) and value in choices:
        return
    kind = "an int" if integer else "a float"
    ok_type = isinstance(value, numbers.Integral) if integer else isinstance(value, numbers.Real)
    ok = ok_type and not isinstance(value, bool) and value == value
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        left = "(" if low_open else "["
        extra = "".join(f" or {c!r}" for c in choices) + (" or None" if allow_none else "")
        raise SolverParameterError(
            f"The {name!r} parameter of {type(owner).__name__} must be {kind} in the range "
            f"{left}{low:g}, {high:g}]{extra}. Got {value!r} instead."
        )


def check_choice(owner: object, name: str, value: Any, choices: Sequence[str]) -> None:
    if value not in choices:
        raise SolverParameterError(
            f"The {name!r} parameter of {type(owner).__name__} must be one of {list(choices)}. Got {value!r} instead."
        )
