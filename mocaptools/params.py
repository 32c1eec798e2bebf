"""Hyperparameter checks worded the same way everywhere: scikit-learn's.

Estimators (solvers, layout methods, noise models) declare a
``_parameter_constraints`` table of :class:`Interval` / :class:`StrOptions`
and check it with :func:`validate`; plain functions use scikit-learn's
:func:`validate_params` decorator. :func:`check_number` remains for the few
values that are not parameters (entries of a mapping, TOML fields).

"The 'alpha' parameter of X must be a float in the range [0, inf). Got -1
instead." Each package passes its own error class (a ``MocapError`` subclass
that is also a ``ValueError``, as scikit-learn's checks expect).

:class:`Interval` and :class:`StrOptions` take scikit-learn's arguments but
do not import scikit-learn (1.3 s of start-up: it imports scipy.stats and
pandas): a value that plainly satisfies a constraint (a number of the type
in range, one of the words, None where allowed, an instance of an allowed
type) passes here; any other is decided by scikit-learn's
``validate_parameter_constraints`` on the constraints made scikit-learn's,
and its message is the error's.
"""

from __future__ import annotations

import functools
import inspect
import numbers
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any

import numpy as np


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
        raise _as_raised(error)(
            f"The {name!r} parameter of {type(owner).__name__} must be {kind} in the range "
            f"{left}{low:g}, {high:g}]{extra}. Got {value!r} instead."
        )


def check_choice(owner: object, name: str, value: Any, choices: Sequence[str], *, error: type[Exception]) -> None:
    """Raise ``error`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise _as_raised(error)(f"The {name!r} parameter of {type(owner).__name__} must be one of {list(choices)}. "
                                f"Got {value!r} instead.")


# -- scikit-learn's validation: ``_parameter_constraints`` checked by ``validate_parameter_constraints`` --


@dataclass(frozen=True)
class Interval:
    """scikit-learn's ``Interval(type, left, right, closed=...)``: numbers of ``type`` between ``left`` and ``right``."""

    type: type
    left: float | None
    right: float | None
    closed: str = field(kw_only=True)

    def __post_init__(self) -> None:
        if self.type not in (Integral, Real) or self.closed not in ("left", "right", "both", "neither"):
            raise ValueError(f"Interval needs type Integral or Real and closed left, right, both or neither: {self}")

    def is_satisfied_by(self, val: Any) -> bool:
        """scikit-learn's test: ``val`` is of the type, not NaN, and within the bounds."""
        if not isinstance(val, self.type) or (not isinstance(val, Integral) and val != val):
            return False
        below = operator.lt if self.closed in ("left", "both") else operator.le
        above = operator.gt if self.closed in ("right", "both") else operator.ge
        return not ((self.left is not None and below(val, self.left)) or (self.right is not None and above(val, self.right)))

    def sklearn(self):
        from sklearn.utils._param_validation import Interval as _Sk

        return _Sk(self.type, self.left, self.right, closed=self.closed)


@dataclass(frozen=True)
class StrOptions:
    """scikit-learn's ``StrOptions(options, deprecated=None)``: one of a set of words."""

    options: frozenset[str]
    deprecated: frozenset[str] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", frozenset(self.options))
        if self.deprecated is not None:
            object.__setattr__(self, "deprecated", frozenset(self.deprecated))

    def is_satisfied_by(self, val: Any) -> bool:
        return isinstance(val, str) and val in self.options

    def sklearn(self):
        from sklearn.utils._param_validation import StrOptions as _Sk

        return _Sk(set(self.options), deprecated=None if self.deprecated is None else set(self.deprecated))


class InvalidParameterError(ValueError, TypeError):
    """A parameter outside its constraints; :func:`validate` raises it as scikit-learn's ``InvalidParameterError`` too."""


#: Constraints shared by the estimators' ``_parameter_constraints`` tables.
NON_NEGATIVE = Interval(Real, 0, None, closed="left")
POSITIVE = Interval(Real, 0, None, closed="neither")
COUNT = Interval(Integral, 1, None, closed="left")
NON_NEGATIVE_INT = Interval(Integral, 0, None, closed="left")
#: ``random_state``: a whole number (same number, same bytes); no global state, no ``None``.
RANDOM_STATE = Interval(Integral, 0, None, closed="left")


def _plainly(constraint: Any, val: Any) -> bool:
    """True when ``val`` satisfies ``constraint`` for sure; False leaves the decision to scikit-learn."""
    if constraint is None:
        return val is None
    if isinstance(constraint, (Interval, StrOptions)):
        return constraint.is_satisfied_by(val)
    if isinstance(constraint, type):
        return isinstance(val, constraint)
    if constraint == "boolean":
        return isinstance(val, bool)
    if constraint == "array-like":
        return isinstance(val, np.ndarray)
    return False


def _all_plain(constraints: dict[str, Any], params: dict[str, Any]) -> bool:
    return all(k not in constraints or constraints[k] == "no_validation" or any(_plainly(c, v) for c in constraints[k])
               for k, v in params.items())


def _for_sklearn(constraints: dict[str, Any]) -> dict[str, Any]:
    """The same table with this module's constraints made scikit-learn's."""
    return {k: c if c == "no_validation" else [x.sklearn() if isinstance(x, (Interval, StrOptions)) else x for x in c]
            for k, c in constraints.items()}


@functools.cache
def _raised_as(error: type[Exception]) -> type[Exception]:
    """``error`` that is also scikit-learn's ``InvalidParameterError`` (made when the first bad value is found).

    It pickles as ``error`` (a study's worker sends its errors back pickled).
    """
    from sklearn.utils._param_validation import InvalidParameterError as _Sk

    if issubclass(error, _Sk):
        return error
    return type(error.__name__, (error, _Sk), {"__module__": error.__module__, "__qualname__": error.__qualname__,
                                               "__reduce__": lambda self: (error, self.args)})


def _as_raised(error: type[Exception]) -> type[Exception]:
    """The class to raise for ``error``: a parameter error is also scikit-learn's (:func:`_raised_as`)."""
    return _raised_as(error) if issubclass(error, InvalidParameterError) else error


def validate(owner: Any, error: type[Exception], params: dict[str, Any] | None = None) -> None:
    """Check ``owner``'s parameters against its ``_parameter_constraints`` with scikit-learn's checker.

    The message is scikit-learn's ("The 'alpha' parameter of RidgeSolver must
    be a float in the range [0.0, inf) or None. Got -5.0 instead."), raised as
    ``error`` (a :class:`~mocaptools.errors.MocapError` that is also an
    ``InvalidParameterError``, so the CLI prints it as one line). ``params``
    defaults to ``owner.get_params(deep=False)`` (estimators) or the
    constrained attributes (dataclasses). Values that plainly satisfy their
    constraints are passed without importing scikit-learn.
    """
    constraints = owner._parameter_constraints
    if params is None:
        params = owner.get_params(deep=False) if hasattr(owner, "get_params") else {k: getattr(owner, k) for k in constraints}
    if _all_plain(constraints, params):
        return
    from sklearn.utils._param_validation import InvalidParameterError as _Sk, validate_parameter_constraints

    try:
        validate_parameter_constraints(_for_sklearn(constraints), params, caller_name=type(owner).__name__)
    except _Sk as exc:
        raise _raised_as(error)(str(exc)) from None


def validate_params(parameter_constraints: dict[str, Any], *, prefer_skip_nested_validation: bool):
    """scikit-learn's ``validate_params`` decorator, its checker run only for arguments not plainly valid."""

    def decorate(func):
        signature = inspect.signature(func)

        @functools.wraps(func)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            if _all_plain(parameter_constraints, bound.arguments):
                return func(*args, **kwargs)
            from sklearn.utils._param_validation import validate_params as _sk

            checked = _sk(_for_sklearn(parameter_constraints), prefer_skip_nested_validation=prefer_skip_nested_validation)
            return checked(func)(*args, **kwargs)

        return wrapper

    return decorate


__all__ = ["COUNT", "Integral", "Interval", "InvalidParameterError", "NON_NEGATIVE", "NON_NEGATIVE_INT", "POSITIVE",
           "RANDOM_STATE", "Real", "StrOptions", "check_choice", "check_number", "validate", "validate_params"]
