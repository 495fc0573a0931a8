"""Fractional operators against independent references (closed forms, oracles, second methods)."""

import itertools
import math

import mpmath
import numpy as np
import pytest
from pymittagleffler import mittag_leffler
from scipy import signal
from scipy.special import binom

from fracjoint.derive.gl import BlockConvolution, GLStream, gl_apply, gl_direct, gl_weights
from fracjoint.derive.methods import OPERATOR_METHODS, make_operator, rational_approx
from fracjoint.derive.methods import RATIONAL_METHODS as METHODS
from fracjoint.derive.operators import OperatorSpec
from fracjoint.derive.soe import fit_tail, tail_weights, weight_l1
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


def _signals(rng, n: int) -> dict[str, np.ndarray]:
    t = np.arange(n)
    return {"step": np.ones((n, 2)), "random": rng.normal(size=(n, 2)),
            "sine": np.column_stack([np.sin(0.01 * t), np.cos(0.37 * t) + 0.5]),
            "ramp": np.column_stack([t / n, -((t % 97) / 97.0)])}


@pytest.mark.parametrize("alpha", [-0.8, -0.5, 0.5])
@pytest.mark.parametrize("n", [1, 2, 63, 65, 1000, 3001])
def test_block_convolution_equals_direct_summation(alpha, n, rng):
    """The streaming full-memory sum, history first (as a closed loop needs it), against
    direct summation: lengths that are not powers of two, every signal, 1e-12 relative."""
    h = 1e-3
    c = gl_weights(alpha, n) * h ** (-alpha)
    for name, u in _signals(rng, n).items():
        direct = gl_direct(alpha, u, h)
        conv, out = BlockConvolution(c, n, 2), np.empty_like(u)
        for k in range(n):
            past = conv.history()  # before u_k is known
            out[k] = c[0] * u[k] + past
            conv.push(u[k])
        assert np.abs(out - direct).max() <= 1e-12 * np.abs(direct).max(), name


def test_direct_summation_matches_the_closed_form_step():
    """The slow reference itself: partial sums of the weights are binomials (step input)."""
    lam, n, h = 0.5, 777, 1e-2
    y = gl_direct(-lam, np.ones(n), h)
    k = np.arange(n)
    assert np.allclose(y, h**lam * (-1.0) ** k * binom(-lam - 1, k), rtol=1e-12)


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


@pytest.mark.parametrize("alpha", [-0.8, -0.5, 0.5])
def test_soe_weights_use_exact_log_gamma_tail(alpha):
    """The large-lag weights against the cumulative product (and an mpmath value)."""
    j = np.array([1000, 2500, 4999])
    assert np.allclose(tail_weights(alpha, j), gl_weights(alpha, 5000)[j], rtol=1e-12)
    big = 10**9 + 7
    with mpmath.workdps(40):  # Γ at 1e9 needs the argument to more than 15 digits
        a = mpmath.mpf(alpha)
        exact = mpmath.gamma(big - a) / (mpmath.gamma(-a) * mpmath.gamma(big + 1))
    assert tail_weights(alpha, big) == pytest.approx(float(exact), rel=1e-13)
    assert weight_l1(alpha, 5000) == pytest.approx(np.abs(gl_weights(alpha, 5000)).sum(),
                                                   rel=1e-12)


@pytest.mark.parametrize("alpha", [-0.8, -0.5, 0.5])
@pytest.mark.parametrize("tol", [1e-6, 1e-3])
def test_gl_soe_error_bound_holds_and_is_tight(alpha, tol, rng):
    """Against direct GL over the horizon: every signal within tol * sum|c_j| * max|u|; the
    worst-case signal (signs of the weight error) comes within 100x of the tolerance."""
    h, n = 1e-3, 20001
    op = make_operator(alpha, h, OperatorSpec("gl-soe", tolerance=tol), n)
    c = gl_weights(alpha, n) * h ** (-alpha)
    scale = np.abs(c).sum()
    approx = np.concatenate([c[:op.window], op.fit.weights(np.arange(op.window, n))
                             * h ** (-alpha)])
    worst = np.sign(c - approx)[::-1][:, None]  # u_{N-1-j} = sign(c_j - ĉ_j)
    checked = np.r_[np.arange(0, 200), np.arange(200, n, 397), n - 1]
    for name, u in {**_signals(rng, n), "worst": np.repeat(worst, 2, axis=1)}.items():
        y = op.apply(u)
        direct = np.array([c[:k + 1] @ u[k::-1] for k in checked])  # direct summation
        err = np.abs(y[checked] - direct).max()
        assert err <= tol * scale * np.abs(u).max(), name
    assert err >= tol / 100 * scale, "the bound is tight to within 100x"
    assert np.abs(c - approx).sum() == pytest.approx(err, rel=1e-6)


def test_gl_soe_memory_is_fixed_and_logarithmic():
    """States do not depend on the run (a fixed horizon) and grow like log N with it."""
    h = 1e-3
    short = make_operator(-0.5, h, OperatorSpec("gl-soe", horizon=10.0), 101)
    long = make_operator(-0.5, h, OperatorSpec("gl-soe", horizon=10.0), 10**6)
    assert short.memory_rows == long.memory_rows
    terms = [fit_tail(-0.5, 8, n, 1e-6).terms for n in (10**3, 10**5, 10**7)]
    assert terms[0] < terms[1] < terms[2] <= terms[0] + 20


@pytest.mark.parametrize("lam", LAMBDAS)
def test_gl_soe_casadi_step_and_relaxation(lam, rng):
    """The CasADi step (what C mirrors) equals the vectorised apply; the relaxation follows
    Mittag-Leffler like full GL does."""
    h, n = 1e-3, 3001
    op = make_operator(-lam, h, OperatorSpec("gl-soe"), n)
    u = rng.normal(size=(200, 2))
    step, mem, out = op.step_function(2), op.initial_memory(2), []
    for uk in u:
        mem, y = step(mem, uk, op.coefficients)
        out.append(np.asarray(y).ravel())
    assert np.allclose(out, op.apply(u), rtol=1e-12, atol=1e-12)
    t = np.arange(n) * h
    exact = np.real(mittag_leffler((-t**lam).astype(complex), lam, 1.0))
    full = make_operator(-lam, h, OperatorSpec("gl"), n).relaxation(1.0, n)
    soe = op.relaxation(1.0, n)
    assert np.abs(soe - full).max() < 1e-5
    assert np.abs(soe - exact)[t >= 0.1].max() < 3 * h**lam


def test_gl_soe_order_one_is_the_exact_running_sum():
    op = make_operator(-1.0, 0.01, OperatorSpec("gl-soe"), 500)
    u = np.linspace(-1, 2, 500)
    assert np.allclose(op.apply(u), 0.01 * np.cumsum(u), rtol=1e-13, atol=1e-15)
