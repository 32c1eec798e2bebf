"""Hyperparameter checks for solvers: :mod:`mocaptools.params` with :class:`SolverParameterError`."""

from __future__ import annotations

from functools import partial

from .. import params as _params
from ..errors import SolveError


class SolverParameterError(SolveError, _params.InvalidParameterError):
    """A solver hyperparameter is out of range: a :class:`SolveError` and scikit-learn's ``InvalidParameterError``."""


check_number = partial(_params.check_number, error=SolverParameterError)
check_choice = partial(_params.check_choice, error=SolverParameterError)
validate = partial(_params.validate, error=SolverParameterError)


def saved_params(params: dict) -> dict:
    """A saved solver's parameters as the estimator takes them now (``seed`` became ``random_state``)."""
    out = dict(params)
    if "seed" in out:
        out["random_state"] = out.pop("seed")
    return out

#: Marker noise (mm, σ per axis) assumed when nothing better is known: the middle of the
#: 0.1–0.5 mm that optical systems leave on facial markers. Learned solvers are trained with it
#: by default, and the ``prior`` solver chooses its prior strength on ROM frames carrying it.
TYPICAL_NOISE_MM = 0.2
