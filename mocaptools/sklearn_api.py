"""scikit-learn's estimator API without importing scikit-learn until something needs it.

Importing anything from scikit-learn costs about 1.3 s (it imports
scipy.stats, and pandas when installed): more than a solver's start-up
otherwise needs. The classes here give the solvers scikit-learn's API —
``get_params``/``set_params`` (the same code as ``sklearn.base``), tags,
``repr``, ``score`` — and the input checks a fitted solver runs on each
call, so that loading a model and predicting import scikit-learn only when
an algorithm uses it (a GP's kernel fit, a K-means layout):

- :class:`BaseEstimator`, :class:`RegressorMixin`: the introspection of
  ``__init__``, the nested ``a__b`` parameters and ``repr`` (the parameters
  that differ from their defaults) are here; tags, metadata routing and
  ``score`` are scikit-learn's, imported on first use;
- :func:`check_is_fitted`, :func:`check_array`, :func:`check_X_y`: an
  input that plainly passes (a finite float64 ndarray of the right shape,
  an estimator with the named attributes) is returned as scikit-learn
  would return it; anything else goes to scikit-learn's function, which
  decides and words the error.
"""

from __future__ import annotations

import inspect
from collections import defaultdict
from typing import Any

import numpy as np


class BaseEstimator:
    """``sklearn.base.BaseEstimator``'s API: parameters from ``__init__``'s signature, tags, ``repr``."""

    @classmethod
    def _get_param_names(cls) -> list[str]:
        init = cls.__init__
        if init is object.__init__:
            return []
        params = [p for p in inspect.signature(init).parameters.values() if p.name != "self" and p.kind != p.VAR_KEYWORD]
        if any(p.kind == p.VAR_POSITIONAL for p in params):
            raise RuntimeError(f"scikit-learn estimators should always specify their parameters in the signature of "
                               f"their __init__ (no varargs). {cls} doesn't follow this convention.")
        return sorted(p.name for p in params)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Parameter names mapped to their values (with ``deep``, those of contained estimators as ``name__key``)."""
        out: dict[str, Any] = {}
        for key in self._get_param_names():
            value = getattr(self, key)
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update((f"{key}__{k}", v) for k, v in value.get_params().items())
            out[key] = value
        return out

    def set_params(self, **params: Any) -> "BaseEstimator":
        """Set parameters (``name__key`` for a contained estimator's); returns self."""
        if not params:
            return self
        valid = self.get_params(deep=True)
        nested: dict[str, dict[str, Any]] = defaultdict(dict)
        for full, value in params.items():
            key, delim, sub = full.partition("__")
            if key not in valid:
                raise ValueError(f"Invalid parameter {key!r} for estimator {self}. Valid parameters are: "
                                 f"{self._get_param_names()!r}.")
            if delim:
                nested[key][sub] = value
            else:
                setattr(self, key, value)
                valid[key] = value
        for key, sub_params in nested.items():
            valid[key].set_params(**sub_params)
        return self

    def __repr__(self) -> str:
        """``Name(param=value, ...)`` with the parameters that differ from their defaults (scikit-learn's default)."""
        init = type(self).__init__
        defaults = {} if init is object.__init__ else {p.name: p.default for p in inspect.signature(init).parameters.values()}
        changed = [f"{k}={v!r}" for k, v in self.get_params(deep=False).items()
                   if k not in defaults or repr(v) != repr(defaults[k])]
        return f"{type(self).__name__}({', '.join(changed)})"

    def __sklearn_tags__(self):
        from sklearn.base import BaseEstimator as _Sk

        return _Sk.__sklearn_tags__(self)

    def _validate_params(self) -> None:
        """Check the parameters against ``_parameter_constraints`` (:func:`mocaptools.params.validate`)."""
        from .params import InvalidParameterError, validate

        validate(self, InvalidParameterError)

    def get_metadata_routing(self):
        from sklearn.utils._metadata_requests import _MetadataRequester

        return _MetadataRequester.get_metadata_routing(self)


class RegressorMixin:
    """``sklearn.base.RegressorMixin``: the regressor tags and ``score`` (R²); put it before :class:`BaseEstimator`."""

    def __sklearn_tags__(self):
        from sklearn.utils import RegressorTags

        tags = super().__sklearn_tags__()  # type: ignore[misc]
        tags.estimator_type = "regressor"
        tags.regressor_tags = RegressorTags()
        tags.target_tags.required = True
        return tags

    def score(self, X, y, sample_weight=None) -> float:
        """R² of ``self.predict(X)`` against ``y`` (scikit-learn's ``r2_score``)."""
        from sklearn.metrics import r2_score

        return r2_score(y, self.predict(X), sample_weight=sample_weight)  # type: ignore[attr-defined]


def check_is_fitted(estimator: Any, attributes: str | list[str] | None = None) -> None:
    """scikit-learn's ``check_is_fitted``: return when ``estimator`` has the attributes, else its ``NotFittedError``."""
    if not isinstance(estimator, type) and hasattr(estimator, "fit") and not hasattr(estimator, "__sklearn_is_fitted__"):
        names = [attributes] if isinstance(attributes, str) else attributes
        if names is None:
            if any(v.endswith("_") and not v.startswith("__") for v in vars(estimator)):
                return
        elif all(hasattr(estimator, a) for a in names):
            return
    from sklearn.utils.validation import check_is_fitted as _sk

    _sk(estimator, attributes)


def _plain(X: Any, allow_nan: bool) -> bool:
    """True when ``X`` is a float64 ndarray with no infinity (and no NaN unless allowed)."""
    if type(X) is not np.ndarray or X.dtype != np.float64:
        return False
    return not np.isinf(X).any() if allow_nan else bool(np.isfinite(X).all())


def _allow_nan(ensure_all_finite: bool | str) -> bool | None:
    """``allow_nan`` of scikit-learn's ``ensure_all_finite`` (None for ``False``: left to scikit-learn)."""
    if ensure_all_finite is True:
        return False
    return True if ensure_all_finite == "allow-nan" else None


def check_array(X: Any, dtype: Any = np.float64, ensure_all_finite: bool | str = True, **kwargs: Any) -> np.ndarray:
    """scikit-learn's ``check_array``; a finite float64 2-D ndarray with a sample and a feature is returned as is."""
    allow_nan = _allow_nan(ensure_all_finite)
    if (not kwargs and dtype is np.float64 and allow_nan is not None and _plain(X, allow_nan) and X.ndim == 2
            and X.shape[0] >= 1 and X.shape[1] >= 1):
        return X
    from sklearn.utils.validation import check_array as _sk

    return _sk(X, dtype=dtype, ensure_all_finite=ensure_all_finite, **kwargs)


def check_X_y(X: Any, y: Any, dtype: Any = np.float64, multi_output: bool = False, y_numeric: bool = False,
              ensure_all_finite: bool | str = True, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """scikit-learn's ``check_X_y``; a checked-looking pair (float64 ndarrays, y finite, same length) is returned as is."""
    if (not kwargs and multi_output and y_numeric and _plain(y, False)
            and y.ndim in (1, 2) and min(y.shape) >= 1):
        allow_nan = _allow_nan(ensure_all_finite)
        if (dtype is np.float64 and allow_nan is not None and _plain(X, allow_nan) and X.ndim == 2
                and X.shape[0] >= 1 and X.shape[1] >= 1 and y.shape[0] == X.shape[0]):
            return X, y
    from sklearn.utils.validation import check_X_y as _sk

    return _sk(X, y, dtype=dtype, multi_output=multi_output, y_numeric=y_numeric, ensure_all_finite=ensure_all_finite,
               **kwargs)


__all__ = ["BaseEstimator", "RegressorMixin", "check_X_y", "check_array", "check_is_fitted"]
