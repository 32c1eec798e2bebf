"""SOGP (Csató & Opper 2002) against the exact GP, deletions, online use and noise-free marker data."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern
from sklearn.utils.estimator_checks import parametrize_with_checks

from mocaptools.errors import SolveError
from mocaptools.solve import Normaliser, SOGPRegressor, SolverParameterError, training_pairs
from mocaptools.solve.kernels import kernel_matrix, median_length_scale
from solve_helpers import per_shape_layout, rom


def toy(n: int = 60, d: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Y = np.c_[np.sin(X[:, 0]), X[:, 1] * X[:, 2], np.cos(X[:, 3]) + 0.1 * rng.normal(size=n)]
    return X, Y


SK_KERNELS = {"rbf": lambda ls, sv: ConstantKernel(sv, "fixed") * RBF(ls, "fixed"),
              "matern52": lambda ls, sv: ConstantKernel(sv, "fixed") * Matern(ls, "fixed", nu=2.5)}


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
@pytest.mark.parametrize("shuffle", [False, True])
def test_unlimited_sogp_equals_the_exact_gp(kernel, shuffle):
    X, Y = toy()
    if shuffle:  # "after N points in any order"
        order = np.random.default_rng(3).permutation(len(X))
        X, Y = X[order], Y[order]
    ls, sv, s2 = 1.3, 0.7, 0.05
    m = SOGPRegressor(kernel=kernel, novelty=0.0, capacity=None, linear=False, length_scale=ls,
                      signal_variance=sv, noise=s2, refresh_every=0).fit(X, Y)
    assert m.n_basis_ == len(X) and m.n_deletions_ == 0
    T = (Y - m.y_mean_) / m.y_scale_
    K = kernel_matrix(X, X, kind=kernel, length_scale=ls, signal_variance=sv)
    inv = np.linalg.inv(K + s2 * np.eye(len(X)))
    np.testing.assert_allclose(m.alpha_, inv @ T, atol=1e-8)
    np.testing.assert_allclose(m.C_, -inv, atol=1e-8)
    np.testing.assert_allclose(m.Q_ @ K, np.eye(len(X)), atol=1e-8)
    np.testing.assert_allclose(m.gram_, K, atol=1e-12)

    # the GP models the centred outputs (a constant mean function, as with linear=False)
    gp = GaussianProcessRegressor(SK_KERNELS[kernel](ls, sv), alpha=s2, optimizer=None).fit(X, Y - m.y_mean_)
    Xt = np.random.default_rng(1).normal(size=(40, X.shape[1]))
    mean, std = m.predict(Xt, return_std=True)
    want_mean, want_std = gp.predict(Xt, return_std=True)
    np.testing.assert_allclose(mean, want_mean + m.y_mean_, atol=1e-8)
    np.testing.assert_allclose(std / m.y_scale_, want_std, atol=1e-8)


def test_partial_fit_is_online_learning():
    X, Y = toy(90)
    params = dict(capacity=None, novelty=0.0, linear=False, length_scale=1.2, noise=0.05, refresh_every=0)
    one = SOGPRegressor(**params).fit(X, Y)
    np.testing.assert_array_equal(SOGPRegressor(**params).partial_fit(X, Y).predict(X), one.predict(X))
    online = SOGPRegressor(**params)
    for s in range(0, 90, 30):  # the first batch fixes the target scaling; later ones only update the posterior
        online.partial_fit(X[s : s + 30], Y[s : s + 30])
    assert online.n_seen_ == 90 and online.n_basis_ == 90
    T = (Y - online.y_mean_) / online.y_scale_
    K = kernel_matrix(X, X, kind="rbf", length_scale=1.2, signal_variance=1.0)
    np.testing.assert_allclose(online.alpha_, np.linalg.solve(K + 0.05 * np.eye(90), T), atol=1e-8)
    with pytest.raises(ValueError, match="features"):
        online.partial_fit(X[:5, :2], Y[:5])


def test_deletions_keep_the_inverse_gram_exact():
    X, Y = toy(600, seed=2)
    m = SOGPRegressor(capacity=25, novelty=1e-4, length_scale=1.0, noise=0.05, refresh_every=0).fit(X, Y)
    assert m.n_basis_ == 25 and m.n_deletions_ >= 100
    assert m.inverse_error() < 1e-7
    # C and Q stay symmetric, and Q + C (the posterior precision gain) is positive semi-definite
    assert np.array_equal(m.C_, m.C_.T) and np.array_equal(m.Q_, m.Q_.T)
    assert np.linalg.eigvalsh(m.Q_ + m.C_).min() > -1e-9
    np.testing.assert_allclose(m.gram_, kernel_matrix(m.basis_, m.basis_, kind="rbf", length_scale=1.0,
                                                      signal_variance=1.0), atol=1e-12)


def test_deletion_scores_follow_the_spec():
    X, Y = toy(80)
    m = SOGPRegressor(capacity=None, novelty=0.0, length_scale=1.0, noise=0.1).fit(X, Y)
    want = (m.alpha_ ** 2).sum(1) / (np.diag(m.Q_) + np.diag(m.C_))
    np.testing.assert_allclose(m.scores(), want, rtol=1e-10)


def noise_free_pairs(rig, seconds=60.0):
    layout = per_shape_layout(rig)
    X, Y = training_pairs(rig, layout, rom(rig, seconds))
    return Normaliser.fit(X).transform(X), Y


def test_noise_free_marker_inputs_stay_healthy(sample_rig):
    Z, Y = noise_free_pairs(sample_rig)
    m = SOGPRegressor(capacity=200).fit(Z, Y)
    assert m.n_deletions_ > 0
    assert m.q_drift_ < 1e-3 and m.inverse_error() < 1e-3
    W = m.predict(Z)
    assert np.isfinite(W).all()
    assert np.sqrt(np.mean((W - Y) ** 2)) < 1e-3


def test_tiny_novelty_fails_loudly_or_stays_finite(sample_rig):
    Z, Y = noise_free_pairs(sample_rig, 30.0)
    try:
        m = SOGPRegressor(capacity=200, novelty=1e-12, linear=False, noise=1e-6, refresh_every=0).fit(Z, Y)
    except SolveError as exc:
        assert "novelty" in str(exc)
    else:
        assert np.isfinite(m.predict(Z)).all()


def test_linear_part_makes_it_never_worse_than_linear():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 6))
    B = rng.normal(size=(6, 3))
    Y_lin = X @ B + 0.5
    m = SOGPRegressor(capacity=50).fit(X, Y_lin)
    Xt = rng.normal(size=(100, 6))
    np.testing.assert_allclose(m.predict(Xt), Xt @ B + 0.5, atol=1e-6)
    Y = np.c_[np.sin(2 * X[:, 0]), X[:, 1] ** 2, X[:, 2]]
    Yt = np.c_[np.sin(2 * Xt[:, 0]), Xt[:, 1] ** 2, Xt[:, 2]]
    gp = SOGPRegressor(capacity=200).fit(X, Y)
    plain = SOGPRegressor(capacity=200, linear=False).fit(X, Y)
    lin_err = np.sqrt(np.mean((gp.linear_.predict(Xt) - Yt) ** 2))
    assert np.sqrt(np.mean((gp.predict(Xt) - Yt) ** 2)) < 0.8 * lin_err
    assert np.isfinite(plain.predict(Xt)).all()


def test_hyperparameter_rules_and_overrides():
    X, Y = toy(300)
    m = SOGPRegressor(capacity=30, random_state=4).fit(X, Y)
    assert m.length_scale_ == pytest.approx(median_length_scale(X, seed=4))
    d = np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1))[np.triu_indices(len(X), 1)]
    assert median_length_scale(X, n_subsample=10_000) == pytest.approx(np.median(d))
    assert m.noise_ == pytest.approx(1e-2 * np.mean(((Y - m.linear_.predict(X)) / m.y_scale_) ** 2))
    fixed = SOGPRegressor(capacity=30, length_scale=2.5, noise=0.3, signal_variance=2.0).fit(X, Y)
    assert (fixed.length_scale_, fixed.noise_, fixed.signal_variance_) == (2.5, 0.3, 2.0)
    ml = SOGPRegressor(capacity=30, length_scale="ml").fit(X[:120], Y[:120])
    assert ml.length_scale_ > 0 and 0 < ml.noise_ < 10
    twice = SOGPRegressor(capacity=30, n_passes=2).fit(X, Y)
    assert twice.n_seen_ == 2 * len(X) and twice.n_full_updates_ >= m.n_full_updates_


@pytest.mark.parametrize("params, word", [({"capacity": 0}, "capacity"), ({"novelty": -1.0}, "novelty"),
                                          ({"kernel": "cubic"}, "kernel"), ({"length_scale": "big"}, "length_scale")])
def test_bad_parameters_name_themselves(params, word):
    X, Y = toy(20)
    with pytest.raises(SolverParameterError, match=f"'{word}' parameter of SOGPRegressor"):
        SOGPRegressor(**params).fit(X, Y)


def test_state_round_trip_predicts_the_same():
    X, Y = toy(150)
    m = SOGPRegressor(capacity=30).fit(X, Y)
    meta, arrays = m.to_state()
    back = SOGPRegressor.from_state(meta, arrays)
    np.testing.assert_allclose(back.predict(X), m.predict(X), atol=1e-12)
    back.partial_fit(X[:10], Y[:10])  # a restored model keeps learning, exactly as the original would
    m.partial_fit(X[:10], Y[:10])
    assert back.n_seen_ == m.n_seen_ == 160
    np.testing.assert_allclose(back.alpha_, m.alpha_, atol=1e-10)
    np.testing.assert_allclose(back.predict(X), m.predict(X), atol=1e-10)


with warnings.catch_warnings():  # scikit-learn's API from mocaptools.sklearn_api, not scikit-learn's base class
    warnings.filterwarnings("ignore", "Estimator .* does not inherit from `sklearn.base.BaseEstimator`", UserWarning)
    _CONTRACT = parametrize_with_checks([SOGPRegressor(capacity=30)])


@_CONTRACT
def test_sklearn_estimator_contract(estimator, check):
    check(estimator)
