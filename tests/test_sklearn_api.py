"""scikit-learn's estimator API without importing scikit-learn: the same answers as scikit-learn's, and no import."""

from __future__ import annotations

import pickle
import subprocess
import sys
import textwrap
from numbers import Integral, Real

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from sklearn import base as skbase
from sklearn.exceptions import NotFittedError
from sklearn.utils import _param_validation as skpv
from sklearn.utils import validation as skval

from mocaptools import params, sklearn_api
from mocaptools.solve.params import SolverParameterError
from mocaptools.solve.rigaware import BoundedLSQSolver, PriorLSQSolver
from mocaptools.solve.sogp import SOGPRegressor
from solve_helpers import jittered, per_shape_layout, rom, take

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
ARRAYS = st.one_of(
    hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4), elements=FLOATS),
    hnp.arrays(st.sampled_from([np.float32, np.int64]), hnp.array_shapes(min_dims=2, max_dims=2, max_side=4)),
)


def _outcome(f, *args, **kwargs):
    """(result, None) or (None, the exception's type and message)."""
    try:
        return f(*args, **kwargs), None
    except Exception as exc:  # the two functions must fail alike
        return None, (type(exc), str(exc))


def _same(a, b) -> None:
    (ra, ea), (rb, eb) = a, b
    assert ea == eb
    if ea is None:
        for x, y in zip(ra if isinstance(ra, tuple) else (ra,), rb if isinstance(rb, tuple) else (rb,)):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)


@given(ARRAYS, st.sampled_from([True, "allow-nan", False]))
def test_check_array_answers_as_scikit_learn(X, finite):
    _same(_outcome(sklearn_api.check_array, X, dtype=np.float64, ensure_all_finite=finite),
          _outcome(skval.check_array, X, dtype=np.float64, ensure_all_finite=finite))


@given(ARRAYS, ARRAYS, st.sampled_from([True, "allow-nan"]))
def test_check_x_y_answers_as_scikit_learn(X, Y, finite):
    kw = dict(dtype=np.float64, multi_output=True, y_numeric=True, ensure_all_finite=finite)
    _same(_outcome(sklearn_api.check_X_y, X, Y, **kw), _outcome(skval.check_X_y, X, Y, **kw))


def test_a_plain_input_is_returned_as_is():
    X = np.random.default_rng(0).normal(size=(5, 3))
    assert sklearn_api.check_array(X) is X
    X[0, 0] = np.nan
    assert sklearn_api.check_array(X, ensure_all_finite="allow-nan") is X
    with pytest.raises(ValueError, match="NaN"):
        sklearn_api.check_array(X)


def test_check_is_fitted_as_scikit_learn():
    est = BoundedLSQSolver()
    with pytest.raises(NotFittedError, match="BoundedLSQSolver instance is not fitted yet"):
        sklearn_api.check_is_fitted(est, "A_")
    with pytest.raises(NotFittedError):
        sklearn_api.check_is_fitted(est)
    with pytest.raises(TypeError):
        sklearn_api.check_is_fitted(BoundedLSQSolver, "A_")
    est = BoundedLSQSolver.from_basis(np.zeros((2, 3)), np.ones((1, 2, 3)))
    sklearn_api.check_is_fitted(est, "A_")
    sklearn_api.check_is_fitted(est)


VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), FLOATS, st.sampled_from(["rbf", "ml", "x", ""]),
                   st.just([1, 2]), st.just({"a": 1}), st.just(np.float64(0.5)), st.just(np.int64(3)))
CONSTRAINTS = [params.NON_NEGATIVE, params.POSITIVE, params.COUNT, params.NON_NEGATIVE_INT,
               params.Interval(Real, 0, 1, closed="both"), params.Interval(Real, -1, 1, closed="right"),
               params.Interval(Integral, None, 5, closed="right"), params.StrOptions({"rbf", "matern52"}), None, list,
               dict, float, str, "boolean", "array-like"]


class _Owner:
    _parameter_constraints: dict = {}


@given(st.lists(st.sampled_from(CONSTRAINTS), min_size=1, max_size=3), VALUES)
def test_validate_decides_as_scikit_learn(constraints, value):
    """A value passed without scikit-learn is one scikit-learn accepts; a refused one gets scikit-learn's message."""
    table = {"p": constraints}
    theirs = _outcome(skpv.validate_parameter_constraints, params._for_sklearn(table), {"p": value}, caller_name="_Owner")
    if params._all_plain(table, {"p": value}):
        assert theirs[1] is None, (constraints, value)
    owner = _Owner()
    owner._parameter_constraints = table
    ours = _outcome(params.validate, owner, SolverParameterError, {"p": value})
    assert (ours[1] is None) == (theirs[1] is None)
    if ours[1] is not None:
        assert ours[1][1] == theirs[1][1] and issubclass(ours[1][0], (SolverParameterError, skpv.InvalidParameterError))


def test_a_bad_value_is_scikit_learns_error_and_message():
    with pytest.raises(SolverParameterError) as info:
        SOGPRegressor(novelty=2.0).fit(np.zeros((4, 2)), np.zeros((4, 1)))
    assert isinstance(info.value, skpv.InvalidParameterError)
    with pytest.raises(skpv.InvalidParameterError) as theirs:
        skpv.validate_parameter_constraints(params._for_sklearn(SOGPRegressor._parameter_constraints),
                                            SOGPRegressor(novelty=2.0).get_params(), caller_name="SOGPRegressor")
    assert str(info.value) == str(theirs.value)
    back = pickle.loads(pickle.dumps(info.value))  # a study's worker sends it back pickled
    assert type(back) is SolverParameterError and str(back) == str(info.value)
    from mocaptools.solve.params import check_number

    with pytest.raises(skpv.InvalidParameterError, match="'x' parameter of object must be a float"):
        check_number(object(), "x", -1.0, low=0.0)  # a check outside the constraint tables: the same error


class _Toy(sklearn_api.RegressorMixin, sklearn_api.BaseEstimator):
    def __init__(self, alpha=1.0, inner=None, name="a"):
        self.alpha, self.inner, self.name = alpha, inner, name


class _SkToy(skbase.RegressorMixin, skbase.BaseEstimator):
    def __init__(self, alpha=1.0, inner=None, name="a"):
        self.alpha, self.inner, self.name = alpha, inner, name


def test_params_repr_tags_and_clone_as_scikit_learns():
    ours, theirs = _Toy(alpha=2.0, inner=_Toy(name="b")), _SkToy(alpha=2.0, inner=_SkToy(name="b"))
    assert ours.get_params().keys() == theirs.get_params().keys()
    assert repr(ours).replace("_Toy", "") == repr(theirs).replace("_SkToy", "")
    ours.set_params(inner__alpha=5.0, name="c")
    assert ours.inner.alpha == 5.0 and ours.name == "c"
    with pytest.raises(ValueError, match="Invalid parameter 'beta'"):
        ours.set_params(beta=1)
    copy = skbase.clone(ours)
    assert copy is not ours and copy.inner is not ours.inner and copy.get_params(deep=False).keys() == {"alpha", "inner", "name"}
    assert skbase.is_regressor(ours) and repr(PriorLSQSolver(smooth=2.0)) == "PriorLSQSolver(smooth=2.0)"


def test_loading_a_model_and_predicting_imports_no_scikit_learn(sample_rig, tmp_path):
    """The CLI, a saved lsq / prior / sogp model and its predictions: scikit-learn is never imported."""
    from mocaptools.solve import save_model, train_model

    layout = per_shape_layout(sample_rig)
    markers = jittered(layout.tracks(sample_rig, take(sample_rig, 1.0).weights), 0.05, seed=9)
    np.save(tmp_path / "markers.npy", markers)
    for solver, kw in {"lsq": {}, "prior": {}, "sogp": {"capacity": 40}}.items():
        model = train_model(sample_rig, layout, rom(sample_rig, 20.0), solver=solver, params=kw, jitter_mm=0.05, seed=3)
        save_model(model, tmp_path / f"{solver}.npz")
        np.save(tmp_path / f"{solver}.npy", model.predict(markers))
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        import mocaptools.cli.main, mocaptools.session
        from mocaptools.solve import load_model
        markers = np.load({str(tmp_path / "markers.npy")!r})
        for solver in ("lsq", "prior", "sogp"):
            W = load_model({str(tmp_path)!r} + f"/{{solver}}.npz").predict(markers)
            np.testing.assert_array_equal(W, np.load({str(tmp_path)!r} + f"/{{solver}}.npy"))
        print(sorted(m for m in sys.modules if m.split(".")[0] in ("sklearn", "pandas")))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
