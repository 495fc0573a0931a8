"""Fractional operators against independent references (closed forms, oracles, second methods)."""

import itertools
import math

import mpmath
import numpy as np
import pytest
from pymittagleffler import mittag_leffler
from scipy import signal
from scipy.special import binom

from fracjoint.derive.gl import GLStream, gl_apply, gl_weights
from fracjoint.derive.operators import OPERATOR_METHODS, OperatorSpec, make_operator
from fracjoint.derive.rational import METHODS, rational_approx
from fracjoint.sim.studies.operator_report import exact_relaxation

LAMBDAS = (0.5, 0.8)


def ml_series(a: float, z: float) -> float:
    """E_a(z) = Σ z^k / Γ(a k + 1) in 50-digit arithmetic (fine for |z| <= 5)."""
    with mpmath.workdps(50):
        z = mpmath.mpf(z)
        return float(mpmath.nsum(lambda k: z**k / mpmath.gamma(a * k + 1), [0, mpmath.inf]))


@pytest.mark.parametrize("a", [0.3, 0.5, 0.8, 1.0])
def test_mittag_leffler_oracle_agrees_with_mpmath_series(a):
    z = np.linspace(-4.0, 0.0, 9)
    oracle = np.real(mittag_leffler(z.astype(complex), a, 1.0))
    series = np.array([ml_series(a, x) for x in z])
    assert np.allclose(oracle, series, rtol=1e-12, atol=1e-14)
    if a == 1.0:
        assert np.allclose(oracle, np.exp(z), rtol=1e-13)


@pytest.mark.parametrize("lam", LAMBDAS)
def test_gl_step_response_converges_first_order(lam):
    """D^-λ 1 = t^λ / Γ(1+λ); the error at fixed t halves with h (first order)."""
    errors = []
    for h in (4e-3, 2e-3, 1e-3, 5e-4):
        n = round(1.0 / h) + 1
        y = gl_apply(-lam, np.ones(n), h)
        errors.append(abs(y[-1] - 1.0 / math.gamma(1 + lam)))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.allclose(ratios, 2.0, rtol=0.03)
    assert errors[-1] < 1e-3


@pytest.mark.parametrize("lam", LAMBDAS)
@pytest.mark.parametrize("K", [0.5, 2.0])
def test_gl_relaxation_against_mittag_leffler(lam, K):
    h, T = 1e-3, 3.0
    steps = round(T / h) + 1
    t = np.arange(steps) * h
    y = make_operator(-lam, h, OperatorSpec("gl"), steps).relaxation(K, steps)
    exact = np.real(mittag_leffler((-K * t**lam).astype(complex), lam, 1.0))
    later = t >= 0.1
    assert np.max(np.abs(y - exact)[later]) < 3 * h ** min(lam, 1.0) * K
    assert abs(y[-1] - exact[-1]) < 2e-3
    # the refinement test: halving h roughly halves the error at t = T
    y2 = make_operator(-lam, h / 2, OperatorSpec("gl"), 2 * steps - 1).relaxation(K, 2 * steps - 1)
    assert abs(y2[-1] - exact[-1]) < 0.6 * abs(y[-1] - exact[-1])


def test_relaxation_closed_form_for_derivatives():
    """y + K D^α y = 1, α > 0: y = 1 - E_α(-t^α/K); check via the GL solution at α = 0.5."""
    h, steps, K = 1e-3, 2001, 1.0
    t = np.arange(steps) * h
    y = make_operator(0.5, h, OperatorSpec("gl"), steps).relaxation(K, steps)
    assert np.max(np.abs(y - exact_relaxation(0.5, K, t))[t > 0.1]) < 5e-3


@pytest.mark.parametrize("lam", LAMBDAS)
def test_gl_short_memory_error_closed_form(lam):
    """Step input: full - short = h^λ Σ_{j=L..k} w_j, and the partial sums of the weights are
    Σ_{j<=m} w_j = (-1)^m C(-λ-1, m), so the difference has a closed form."""
    h, n = 1e-3, 4001
    full = gl_apply(-lam, np.ones(n), h)
    errors = []
    for L in (250, 500, 1000, 2000):
        short = gl_apply(-lam, np.ones(n), h, window=L)
        k = n - 1
        want = h**lam * ((-1) ** k * binom(-lam - 1, k) - (-1) ** (L - 1) * binom(-lam - 1, L - 1))
        assert full[-1] - short[-1] == pytest.approx(want, rel=1e-9)
        errors.append(full[-1] - short[-1])
    assert all(a > b > 0 for a, b in itertools.pairwise(errors))


def test_gl_weights_are_binomial():
    alpha = -0.7
    j = np.arange(30)
    assert np.allclose(gl_weights(alpha, 30), (-1.0) ** j * binom(alpha, j), rtol=1e-13)


@pytest.mark.parametrize("method", ["gl", "gl-short"])
def test_gl_casadi_step_equals_stream_and_fft(method, rng):
    h, n, ch = 1e-2, 300, 2
    u = rng.normal(size=(n, ch))
    op = make_operator(-0.6, h, OperatorSpec(method, memory=1.0), n)
    step = op.step_function(ch)
    mem, via_casadi = op.initial_memory(ch), []
    for uk in u:
        mem, y = step(mem, uk, op.coefficients)
        via_casadi.append(np.asarray(y).ravel())
    stream = GLStream(-0.6, h, op.memory_rows + 1, ch)
    via_stream = np.array([stream.step(uk) for uk in u])
    c = op.coefficients
    direct = np.array([c[: k + 1] @ u[k::-1][: c.size] for k in range(n)])
    assert np.allclose(via_casadi, direct, rtol=1e-12, atol=1e-12)
    assert np.allclose(via_stream, direct, rtol=1e-12, atol=1e-12)
    assert np.allclose(op.apply(u), direct, rtol=1e-10, atol=1e-10)
    assert stream.buffer.shape == (op.memory_rows + 1, ch)  # fixed size, no growth


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("alpha", [-0.5, -0.8, 0.5, 0.3])
def test_rational_in_band_response(method, alpha):
    approx = rational_approx(method, alpha, (1e-3, 1e3), 5)
    assert np.all(approx.poles < 0)  # stable, real poles
    w = np.logspace(-2, 2, 200)  # inner band, a decade inside each edge
    ratio = approx.freqresp(w) / (1j * w) ** alpha
    tol_db, tol_deg = {"oustaloup": (0.05, 5.0), "oustaloup-refined": (0.05, 0.5),
                       "matsuda": (0.05, 0.5)}[method]
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < tol_db
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < tol_deg
    # the state-space realisation has the same response as the product form
    ss = approx.state_space()
    wv = np.logspace(-3, 3, 13)
    H = [(ss.C @ np.linalg.solve(1j * x * np.eye(ss.order) - ss.A, ss.B) + ss.D)[0, 0] for x in wv]
    assert np.allclose(H, approx.freqresp(wv), rtol=1e-9)


@pytest.mark.parametrize("alpha", [-0.5, -0.8, 0.5])
def test_classic_oustaloup_centre_of_band(alpha):
    approx = rational_approx("oustaloup", alpha, (1e-3, 1e3), 5)
    H = approx.freqresp(np.array([1.0]))[0]  # sqrt(wb wh) = 1 rad/s
    assert abs(H) == pytest.approx(1.0, rel=1e-12)
    assert np.angle(H) == pytest.approx(alpha * np.pi / 2, abs=2e-3)
    other = rational_approx("oustaloup", alpha, (1e-2, 1e4), 4).freqresp(np.array([10.0]))[0]
    assert abs(other) == pytest.approx(10.0**alpha, rel=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_zoh_discretisation_matches_continuous_step(method):
    """Exact ZOH: the sampled step response equals the continuous filter's at the samples."""
    approx = rational_approx(method, -0.5, (1e-2, 1e2), 3)
    ss, h, n = approx.state_space(), 1e-2, 500
    t = np.arange(n) * h
    _, y_cont = signal.step((ss.A, ss.B, ss.C, ss.D), T=t)
    op = make_operator(-0.5, h, OperatorSpec(method, band=(1e-2, 1e2), order=3,
                                             discretization="zoh"), n)
    y = op.apply(np.ones(n))
    assert np.allclose(y[1:], y_cont[1:], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("method", METHODS)
def test_tustin_discretisation_is_prewarped_at_band_centre(method):
    approx = rational_approx(method, 0.5, (1e-1, 1e1), 4)
    op = make_operator(0.5, 0.2, OperatorSpec(method, band=(1e-1, 1e1), order=4), 10)
    wc = np.array([1.0])
    assert op.freqresp(wc)[0] == pytest.approx(approx.freqresp(wc)[0], rel=1e-10)
    ss = op.ss
    _, y, _ = signal.dlsim((ss.A, ss.B, ss.C, ss.D, 0.2), np.ones(10))
    assert np.allclose(op.apply(np.ones(10)), y.ravel(), rtol=1e-12)


@pytest.mark.parametrize("method", OPERATOR_METHODS)
@pytest.mark.parametrize("lam", LAMBDAS)
def test_every_method_approximates_the_step_response(method, lam):
    """Within the band every method follows t^λ/Γ(1+λ); gl-short only within its memory."""
    h, n = 1e-3, 2001
    t = np.arange(n) * h
    op = make_operator(-lam, h, OperatorSpec(method, memory=2.5), n)
    err = np.abs(op.apply(np.ones(n)) - t**lam / math.gamma(1 + lam))
    assert np.max(err[t >= 0.05]) < 0.03


def test_rational_rejects_bad_arguments():
    for args in [("oustaloup", 0.0, (1e-3, 1e3), 5), ("oustaloup", 0.5, (1e3, 1e-3), 5),
                 ("matsuda", 1.2, (1e-3, 1e3), 5), ("oustaloup", 0.5, (1e-3, 1e3), 0)]:
        with pytest.raises(ValueError):
            rational_approx(*args)
