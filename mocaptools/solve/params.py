"""Hyperparameter checks for solvers: :mod:`mocaptools.params` with :class:`SolverParameterError`."""

from __future__ import annotations

from functools import partial

from .. import params as _params
from ..errors import SolveError


class SolverParameterError(SolveError, ValueError):
    """A solver hyperparameter is out of range: a :class:`SolveError` and a ``ValueError``."""


check_number = partial(_params.check_number, error=SolverParameterError)
check_choice = partial(_params.check_choice, error=SolverParameterError)
