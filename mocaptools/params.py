"""Hyperparameter checks worded the same way everywhere (scikit-learn's pattern).

"The 'alpha' parameter of X must be a float in the range [0, inf). Got -1
instead." Each package passes its own error class (a ``MocapError`` subclass
that is also a ``ValueError``, as scikit-learn's checks expect).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any


def check_number(owner: object, name: str, value: Any, *, error: type[Exception], low: float = float("-inf"),
                 high: float = float("inf"), integer: bool = False, low_open: bool = False,
                 allow_none: bool = False, choices: Sequence[str] = ()) -> None:
    """Raise ``error`` unless ``value`` is a number in range (or None / an allowed word when permitted)."""
    if value is None and allow_none:
        return
    if isinstance(value, str) and value in choices:
        return
    kind = "an int" if integer else "a float"
    ok = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool) and value == value
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        left = "(" if low_open else "["
        extra = "".join(f" or {c!r}" for c in choices) + (" or None" if allow_none else "")
        raise error(
            f"The {name!r} parameter of {type(owner).__name__} must be {kind} in the range "
            f"{left}{low:g}, {high:g}]{extra}. Got {value!r} instead."
        )


def check_choice(owner: object, name: str, value: Any, choices: Sequence[str], *, error: type[Exception]) -> None:
    """Raise ``error`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise error(f"The {name!r} parameter of {type(owner).__name__} must be one of {list(choices)}. Got {value!r} instead.")
