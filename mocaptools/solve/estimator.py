"""Plumbing shared by the solvers: scikit-learn tags, shapes, and the saved state (JSON values + arrays, no pickle)."""

from __future__ import annotations

from typing import Any

import numpy as np
from ..sklearn_api import check_array, check_is_fitted, check_X_y

from .linear import LinearMap
from .params import saved_params


def multi_output_tags(est, tags, *, allow_nan: bool = False):
    tags.target_tags.multi_output = True
    tags.target_tags.single_output = True
    tags.input_tags.allow_nan = allow_nan
    return tags


class StateMixin:
    """Save/restore a fitted estimator as JSON-able values plus numpy arrays (no pickle)."""

    _json_state: tuple[str, ...] = ()
    _array_state: tuple[str, ...] = ()

    def to_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        check_is_fitted(self)
        meta = {"params": self.get_params()} | {k: plain(getattr(self, k)) for k in self._json_state}
        arrays = {k: np.asarray(getattr(self, k)) for k in self._array_state}
        if getattr(self, "linear_", None) is not None:
            lin = self.linear_
            meta["linear_alpha"] = lin.alpha
            arrays |= {"lin_x_mean": lin.x_mean, "lin_y_mean": lin.y_mean, "lin_coef": lin.coef}
        return meta, arrays

    @classmethod
    def from_state(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
        est = cls(**saved_params(meta["params"]))
        for k in cls._json_state:
            if k in meta:  # a state added in a later version is absent from older files
                setattr(est, k, meta[k])
        for k in cls._array_state:
            setattr(est, k, np.asarray(arrays[k], dtype=np.float64))
        if "linear_alpha" in meta:
            est.linear_ = LinearMap(arrays["lin_x_mean"], arrays["lin_y_mean"], arrays["lin_coef"], float(meta["linear_alpha"]))
        elif getattr(cls, "_has_linear", False):
            est.linear_ = None
        return est


def plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return list(v)
    return v


def as_2d_y(Y: np.ndarray) -> tuple[np.ndarray, bool]:
    return (Y[:, None], True) if Y.ndim == 1 else (Y, False)


def check_training(est, X: np.ndarray, Y: np.ndarray, *, allow_nan: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``X, Y`` checked for ``fit`` (NaN allowed in X only with ``allow_nan``), Y as 2-D; sets ``y_1d_``,
    ``n_features_in_`` and ``n_outputs_``."""
    X, Y = check_X_y(X, Y, dtype=np.float64, multi_output=True, y_numeric=True,
                     ensure_all_finite="allow-nan" if allow_nan else True)
    if allow_nan and np.isnan(Y).any():
        raise ValueError("Input Y contains NaN.")
    Y, est.y_1d_ = as_2d_y(Y)
    est.n_features_in_, est.n_outputs_ = X.shape[1], Y.shape[1]
    return X, Y


def check_features(est, X: np.ndarray, *, allow_nan: bool = False) -> np.ndarray:
    X = check_array(X, dtype=np.float64, ensure_all_finite="allow-nan" if allow_nan else True)
    if X.shape[1] != est.n_features_in_:
        raise ValueError(f"X has {X.shape[1]} features, but {type(est).__name__} is expecting {est.n_features_in_} features as input")
    return X
