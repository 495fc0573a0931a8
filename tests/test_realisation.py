"""The sampled rational filters in modal form: the same filter as the dense cascade, O(N)."""

import casadi as ca
import numpy as np
import pytest
from scipy import signal

from fracjoint.derive.methods import RATIONAL_METHODS as METHODS
from fracjoint.derive.methods import make_operator, rational_approx
from fracjoint.derive.operators import FilterOperator, OperatorSpec
from fracjoint.derive.rational import oustaloup_coefficients, tustin_step

BAND = (1e-3, 1e3)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("alpha", [-0.9, -0.5, -0.2, 0.5])
def test_modal_filter_is_the_bilinear_transform_of_the_approximation(method, alpha):
    """Tustin maps H(s) to H((2/hw)(z-1)/(z+1)) whatever the realisation: the product form
    of the continuous filter at the mapped points is the reference."""
    h = 1e-3
    op = make_operator(alpha, h, OperatorSpec(method), 10)
    approx = op.approx
    w = np.logspace(-3, np.log10(0.9 * np.pi / h), 300)
    s = 2j / tustin_step(BAND, h) * np.tan(w * h / 2)  # (2/hw)(z-1)/(z+1) at z = e^{jωh}
    exact = approx.gain * np.prod(s[:, None] - approx.zeros, 1) / np.prod(
        s[:, None] - approx.poles, 1)
    # a derivative's low-frequency response is d minus nearly d: relative precision
    # |d| / |H| eps there (about 1e3 eps at the band's low edge)
    assert np.max(np.abs(op.freqresp(w) / exact - 1)) < (1e-12 if alpha < 0 else 1e-11)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("discretization", ["tustin", "zoh"])
def test_modal_filter_steps_like_the_dense_cascade(method, discretization, rng):
    h, n = 1e-3, 3000
    op = make_operator(-0.5, h, OperatorSpec(method, discretization=discretization), n)
    dense = op.approx.discretize(h, discretization)
    u = rng.normal(size=n)
    _, y, _ = signal.dlsim((dense.A, dense.B, dense.C, dense.D, h), u)
    assert np.allclose(op.apply(u), y.ravel(), rtol=1e-9, atol=1e-9 * np.abs(y).max())


@pytest.mark.parametrize("method", METHODS)
def test_a_sample_costs_order_n(method):
    op = make_operator(-0.5, 1e-3, OperatorSpec(method, order=7), 10)
    r = op.memory_rows
    assert op.coefficients.size == 3 * r + 1  # delta, b, c, d: no r x r matrix
    assert np.all(op.modal.delta < 0) and np.all(op.modal.delta > -2)  # stable poles
    assert np.all(np.sign(op.modal.c * op.modal.b) == np.sign(op.modal.c[0] * op.modal.b[0]))


@pytest.mark.parametrize("alpha", [-0.8, -0.5, -0.3])
def test_oustaloup_coefficients_are_the_filter_operators(alpha):
    """The tuner's expressions of the order give FilterOperator's coefficients (new layout)."""
    a = ca.SX.sym("a")
    f = ca.Function("c", [a], [oustaloup_coefficients(a, BAND, 5, 1e-3)])
    want = FilterOperator.rational(rational_approx("oustaloup", alpha, BAND, 5), 1e-3)
    got = np.asarray(f(alpha)).ravel()
    assert got.shape == want.coefficients.shape
    assert np.allclose(got, want.coefficients, rtol=1e-14, atol=1e-15)
    numeric = np.asarray(ca.evalf(oustaloup_coefficients(ca.DM(alpha), BAND, 5, 1e-3))).ravel()
    assert np.allclose(numeric, got, rtol=1e-15, atol=0)


def test_oustaloup_coefficients_reach_the_integrator_continuously():
    """At α = -1 every zero but the last cancels a pole: one mode is left (the band-limited
    integrator), and the coefficients move smoothly into it."""
    a = ca.SX.sym("a")
    f = ca.Function("c", [a], [oustaloup_coefficients(a, BAND, 5, 1e-3)])
    r = 11
    at = np.asarray(f(-1.0)).ravel()
    near = np.asarray(f(-1.0 + 1e-7)).ravel()
    assert np.all(np.isfinite(at)) and np.allclose(near, at, atol=1e-5)
    c = at[2 * r:3 * r]
    assert np.count_nonzero(np.abs(c) > 1e-12) == 1
