"""One validation idiom: scikit-learn's ``_parameter_constraints`` on every solver, layout method and noise model."""

from __future__ import annotations

import inspect

import pytest
from sklearn.utils._param_validation import InvalidParameterError

from mocaptools import registry
from mocaptools.errors import MocapError
from mocaptools.params import Interval

GROUPS = ("mocaptools.solvers", "mocaptools.layouts", "mocaptools.noise")


def _classes():
    for group in GROUPS:
        for name in registry.names(group):
            yield group, name, registry.get(group, name)


def _init_params(cls) -> set[str]:
    return {p for p, v in inspect.signature(cls).parameters.items() if v.kind is v.KEYWORD_ONLY or v.kind is v.POSITIONAL_OR_KEYWORD}


@pytest.mark.parametrize("group,name,cls", list(_classes()), ids=lambda x: x if isinstance(x, str) else "")
def test_every_parameter_has_a_constraint(group, name, cls):
    constraints = getattr(cls, "_parameter_constraints", None)
    assert constraints is not None, f"{cls.__name__} has no _parameter_constraints"
    assert set(constraints) == _init_params(cls), cls.__name__
    assert "seed" not in constraints  # estimators take random_state


def _refuse(group: str, cls, **kwargs) -> None:
    """Make the estimator and run the check its users run: noise models when made, layouts and solvers at fit."""
    import numpy as np

    est = cls(**kwargs)
    if group == "mocaptools.layouts":
        est._validate()
    elif group == "mocaptools.solvers":
        est.fit(np.zeros((6, 3)), np.zeros((6, 2)))


@pytest.mark.parametrize("group,name,cls", list(_classes()), ids=lambda x: x if isinstance(x, str) else "")
def test_a_bad_value_is_one_mocaptools_error_naming_the_parameter(group, name, cls):
    """Every numeric parameter set to -5 is refused by scikit-learn's checker, as a one-line MocapError."""
    numeric = [k for k, c in cls._parameter_constraints.items() if any(isinstance(x, Interval) for x in c)]
    assert numeric, cls.__name__
    for key in numeric:
        with pytest.raises(MocapError) as info:
            _refuse(group, cls, **{key: -5})
        assert isinstance(info.value, InvalidParameterError)
        msg = str(info.value)
        assert msg.startswith(f"The '{key}' parameter of {cls.__name__} must be") and "\n" not in msg, msg


def test_sogp_uses_the_shared_validate_params():
    from mocaptools.sklearn_api import BaseEstimator
    from mocaptools.solve.sogp import SOGPRegressor

    assert "_validate_params" not in vars(SOGPRegressor)
    assert SOGPRegressor._validate_params is BaseEstimator._validate_params
    with pytest.raises(InvalidParameterError, match="'novelty' parameter of SOGPRegressor"):
        SOGPRegressor(novelty=2.0)._validate_params()


def test_random_state_replaces_seed_and_old_models_still_load():
    import numpy as np

    from mocaptools.solve.learned import ExactGPSolver
    from mocaptools.solve.sogp import SOGPRegressor

    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(80, 3)), rng.normal(size=(80, 2))
    for est in (SOGPRegressor(capacity=20, random_state=3), ExactGPSolver(n_subsample=40, optimize=False, random_state=3)):
        est.fit(X, Y)
        meta, arrays = est.to_state()
        assert meta["params"]["random_state"] == 3
        meta["params"]["seed"] = meta["params"].pop("random_state")  # a model file written before the rename
        back = type(est).from_state(meta, arrays)
        assert back.random_state == 3
        np.testing.assert_array_equal(back.predict(X), est.predict(X))


def test_robust_layout_is_in_the_lazy_map():
    import mocaptools.layout as layout
    from mocaptools.layout.robust import RobustLayout

    assert layout.RobustLayout is RobustLayout and "RobustLayout" in layout.__all__


def test_fit_ridge_checks_its_penalty_the_same_way():
    import numpy as np

    from mocaptools.solve.linear import fit_ridge

    with pytest.raises(InvalidParameterError, match="'alpha' parameter of fit_ridge must be a float in the range"):
        fit_ridge(np.zeros((4, 2)), np.zeros((4, 1)), alpha=-1.0)
