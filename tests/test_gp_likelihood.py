"""The exact GP's log marginal likelihood: the summed-gradient subclass against scikit-learn's own."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

from mocaptools.solve import learned
from mocaptools.solve.kernels import summed_gradient_gpr
from mocaptools.solve.learned import ExactGPSolver


def _kernel(kind: str, fixed: tuple[bool, bool, bool]):
    """``c · shape + white`` as ExactGPSolver builds it; ``fixed`` fixes (c, length scale, noise)."""
    c_b, ls_b, w_b = ("fixed" if f else b for f, b in zip(fixed, ((1e-3, 1e3), (1e-2, 1e2), (1e-8, 1e1))))
    shape = RBF(0.7, ls_b) if kind == "rbf" else Matern(0.7, ls_b, nu=2.5)
    return ConstantKernel(1.3, c_b) * shape + WhiteKernel(0.05, w_b)


def _pair(X, Y, kernel, **kw):
    """The stock regressor and the subclass on the same data, hyper-parameters at the kernel's own."""
    ref = GaussianProcessRegressor(kernel, optimizer=None, **kw).fit(X, Y)
    new = summed_gradient_gpr()(kernel, optimizer=None, **kw).fit(X, Y)
    return ref, new


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 40), d=st.integers(1, 5), targets=st.integers(1, 7),
       kind=st.sampled_from(["rbf", "matern52"]), fixed=st.tuples(st.booleans(), st.booleans(), st.booleans()),
       clone=st.booleans())
def test_the_likelihood_and_its_gradient_are_scikit_learns(seed, n, d, targets, kind, fixed, clone):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, d))
    Y = rng.normal(size=(n, targets)) if targets > 1 else rng.normal(size=n)
    ref, new = _pair(X, Y, _kernel(kind, fixed))
    start = new.kernel_.theta
    bounds = new.kernel_.bounds
    theta = rng.uniform(bounds[:, 0], bounds[:, 1]) if bounds.size else np.empty(0)
    theta = 0.5 * (theta + start)  # half-way to the start: Cholesky-friendly, still varied
    want, want_grad = ref.log_marginal_likelihood(theta, eval_gradient=True, clone_kernel=clone)
    got, got_grad = new.log_marginal_likelihood(theta, eval_gradient=True, clone_kernel=clone)
    assert got_grad.shape == want_grad.shape == theta.shape
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # the gradient's terms cancel near an optimum: its error is relative to their size, not to the sum
    scale = max(np.abs(want_grad).max(initial=0.0), float(n * targets))
    np.testing.assert_allclose(got_grad, want_grad, rtol=1e-10, atol=1e-10 * scale)
    np.testing.assert_array_equal(new.kernel_.theta, ref.kernel_.theta)  # clone_kernel=False sets kernel_'s theta
    if clone:
        np.testing.assert_array_equal(new.kernel_.theta, start)
    assert new.log_marginal_likelihood(theta) == ref.log_marginal_likelihood(theta)


def test_theta_none_and_a_failed_cholesky_behave_as_in_scikit_learn():
    rng = np.random.default_rng(0)
    X = rng.uniform(size=(12, 2))
    Y = rng.normal(size=(12, 3))
    ref, new = _pair(X, Y, _kernel("rbf", (False, False, False)))
    assert new.log_marginal_likelihood() == ref.log_marginal_likelihood() == ref.log_marginal_likelihood_value_
    with pytest.raises(ValueError, match="Gradient can only be evaluated"):
        new.log_marginal_likelihood(eval_gradient=True)
    # no noise, no jitter, two identical rows and a length scale 1000× the data's: K's Cholesky fails
    X[1] = X[0]
    kern = ConstantKernel(1.0) * RBF(1.0, (1e-2, 1e4))
    ref, new = _pair(X, Y, kern, alpha=1.0)
    ref.alpha = new.alpha = 0.0
    theta = np.log([1.0, 1e3])
    want = ref.log_marginal_likelihood(theta, eval_gradient=True)
    got = new.log_marginal_likelihood(theta, eval_gradient=True)
    assert want[0] == got[0] == -np.inf
    np.testing.assert_array_equal(got[1], np.zeros(2))


@pytest.mark.parametrize("kernel", ["rbf", "matern52"])
def test_the_fitted_hyperparameters_are_those_of_the_stock_regressor(kernel, monkeypatch):
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (260, 6))
    Y = np.tanh(X @ rng.normal(size=(6, 9))) + 0.05 * rng.normal(size=(260, 9))
    kw = dict(n_subsample=150, n_hyper=80, kernel=kernel, random_state=2)
    new = ExactGPSolver(**kw).fit(X, Y)
    monkeypatch.setattr(learned, "summed_gradient_gpr", lambda: GaussianProcessRegressor)
    ref = ExactGPSolver(**kw).fit(X, Y)
    for name in ("length_scale_", "signal_variance_", "noise_"):
        np.testing.assert_allclose(getattr(new, name), getattr(ref, name), rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(new.predict(X[:20]), ref.predict(X[:20]), rtol=1e-6, atol=1e-9)


def test_sogp_maximum_likelihood_hyperparameters_are_those_of_the_stock_regressor(monkeypatch):
    from mocaptools.solve import sogp
    from mocaptools.solve.sogp import SOGPRegressor

    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (240, 5))
    Y = np.tanh(X @ rng.normal(size=(5, 7))) + 0.05 * rng.normal(size=(240, 7))
    new = SOGPRegressor(capacity=30, length_scale="ml").fit(X, Y)
    monkeypatch.setattr(sogp, "summed_gradient_gpr", lambda: GaussianProcessRegressor)
    ref = SOGPRegressor(capacity=30, length_scale="ml").fit(X, Y)
    # L-BFGS-B stops within its tolerance, where the likelihood is flat (the noise here): a gradient that differs in
    # its 11th digit ends the search a few 1e-5 away
    np.testing.assert_allclose([new.length_scale_, new.noise_], [ref.length_scale_, ref.noise_], rtol=1e-4)
