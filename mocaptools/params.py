"""Hyperparameter checks worded the same way everywhere: scikit-learn's.

Estimators (solvers, layout methods, noise models) declare a
``_parameter_constraints`` table of :class:`Interval` / :class:`StrOptions`
and check it with :func:`validate`; plain functions use scikit-learn's
:func:`validate_params` decorator. :func:`check_number` remains for the few
values that are not parameters (entries of a mapping, TOML fields).

"The 'alpha' parameter of X must be a float in the range [0, inf). Got -1
instead." Each package passes its own error class (a ``MocapError`` subclass
that is also a ``ValueError``, as scikit-learn's checks expect).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from numbers import Integral, Real
from typing import Any

from sklearn.utils._param_validation import (Interval, InvalidParameterError, StrOptions, validate_parameter_constraints,
                                            validate_params)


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


# -- scikit-learn's validation: ``_parameter_constraints`` checked by ``validate_parameter_constraints`` --


#: Constraints shared by the estimators' ``_parameter_constraints`` tables.
NON_NEGATIVE = Interval(Real, 0, None, closed="left")
POSITIVE = Interval(Real, 0, None, closed="neither")
COUNT = Interval(Integral, 1, None, closed="left")
NON_NEGATIVE_INT = Interval(Integral, 0, None, closed="left")
#: ``random_state``: a whole number (same number, same bytes); no global state, no ``None``.
RANDOM_STATE = Interval(Integral, 0, None, closed="left")


def validate(owner: Any, error: type[Exception], params: dict[str, Any] | None = None) -> None:
    """Check ``owner``'s parameters against its ``_parameter_constraints`` with scikit-learn's checker.

    The message is scikit-learn's ("The 'alpha' parameter of RidgeSolver must
    be a float in the range [0.0, inf) or None. Got -5.0 instead."), raised as
    ``error`` (a :class:`~mocaptools.errors.MocapError` that is also an
    ``InvalidParameterError``, so the CLI prints it as one line). ``params``
    defaults to ``owner.get_params(deep=False)`` (estimators) or the
    constrained attributes (dataclasses).
    """
    constraints = owner._parameter_constraints
    if params is None:
        params = owner.get_params(deep=False) if hasattr(owner, "get_params") else {k: getattr(owner, k) for k in constraints}
    try:
        validate_parameter_constraints(constraints, params, caller_name=type(owner).__name__)
    except InvalidParameterError as exc:
        raise error(str(exc)) from None


__all__ = ["COUNT", "Integral", "Interval", "InvalidParameterError", "NON_NEGATIVE", "NON_NEGATIVE_INT", "POSITIVE",
           "RANDOM_STATE", "Real", "StrOptions", "check_choice", "check_number", "validate", "validate_params"]
