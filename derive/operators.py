"""Sampled fractional operators D^α as linear state machines with CasADi step functions.

Every method is one shape, the shape the generated C has: a memory (per channel), the
current input sample and a flat coefficient vector go in; the next memory and D^α at the
current instant come out. Coefficients are data, not constants baked into the expression,
so one generated step serves every order α and step h.

- ``gl``: Grünwald–Letnikov, full memory (the reference): a window as long as the run.
- ``gl-short``: Grünwald–Letnikov with the last ``memory`` seconds (memory principle).
- ``oustaloup``, ``oustaloup-refined``, ``matsuda``: a rational approximation over
  ``band`` (see :mod:`.rational`), discretised by Tustin (prewarped) or ZOH.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .gl import GLStream, gl_apply, gl_weights
from .rational import DISCRETIZATIONS, METHODS, RationalApprox, StateSpace, rational_approx

OPERATOR_METHODS = ("gl", "gl-short", *METHODS)


@dataclass(frozen=True)
class OperatorSpec:
    """How to approximate D^α (the ``[operator]`` table of a scenario)."""

    method: str = "gl"
    memory: float = 1.0  # seconds of memory, gl-short
    band: tuple[float, float] = (1e-3, 1e3)  # rad/s, rational methods
    order: int = 5  # N: 2N+1 pole/zero pairs (rational methods)
    discretization: str = "tustin"  # rational methods: tustin (prewarped) or zoh


class SampledOperator:
    """D^α at sample step ``h`` as a linear state machine on ``channels`` signals.

    Its output splits into what the current sample adds and what the memory holds,
    ``y = gain(c) u + history(mem, c)``, and the memory moves on by ``update(mem, u, c)``.
    The split is what lets the controller solve for its own input sample (the relaxation
    below) and lets the C harness keep the memory itself (a ring buffer for GL).
    """

    alpha: float
    h: float
    name: str
    memory_rows: int  # rows of the memory matrix (one column per channel)
    coefficients: np.ndarray

    def gain_expression(self, c):
        """dy/du at the current instant, from the coefficients."""
        raise NotImplementedError

    def history_expression(self, mem, c):
        """What the memory contributes to y (a column, one entry per channel)."""
        raise NotImplementedError

    def update_expression(self, mem, u, c):
        """The next memory matrix after input column ``u``."""
        raise NotImplementedError

    def step_expression(self, mem, u, c):
        """(mem_next, y) as CasADi expressions of memory matrix, input column and coefficients."""
        y = self.gain_expression(c) * u + self.history_expression(mem, c)
        return self.update_expression(mem, u, c), y

    @property
    def feedthrough(self) -> float:
        return float(ca.evalf(self.gain_expression(ca.DM(self.coefficients))))

    def step_function(self, channels: int = 1) -> ca.Function:
        """The CasADi step Function (memory matrix in and out; MX, code-generatable)."""
        mem = ca.MX.sym("mem", self.memory_rows, channels)
        u = ca.MX.sym("u", channels)
        c = ca.MX.sym("c", self.coefficients.size)
        mem_next, y = self.step_expression(mem, u, c)
        return ca.Function(f"{self.name}_step", [mem, u, c], [mem_next, y],
                           ["mem", "u", "c"], ["mem_next", "y"])

    def initial_memory(self, channels: int = 1) -> np.ndarray:
        """Zero history (Riemann–Liouville sense)."""
        return np.zeros((self.memory_rows, channels))

    def apply(self, u: np.ndarray) -> np.ndarray:
        """D^α of the samples ``u`` (axis 0 time, optional axis 1 channels), stepping."""
        u = np.asarray(u, dtype=float)
        flat = u.reshape(u.shape[0], -1)
        step = self.step_function(flat.shape[1])
        mem, out = self.initial_memory(flat.shape[1]), np.empty_like(flat)
        for k, uk in enumerate(flat):
            mem, y = step(mem, uk, self.coefficients)
            out[k] = np.asarray(y).ravel()
        return out.reshape(u.shape)

    def relaxation(self, K: float, steps: int) -> np.ndarray:
        """y + K D^α y = 1 from zero history, solved exactly at each step (y enters linearly)."""
        step = self.step_function(1)
        mem, out = self.initial_memory(), np.empty(steps)
        for k in range(steps):
            _, rest = step(mem, 0.0, self.coefficients)  # D^α y without the current sample
            out[k] = (1.0 - K * float(rest)) / (1.0 + K * self.feedthrough)
            mem, _ = step(mem, out[k], self.coefficients)
        return out


class GLOperator(SampledOperator):
    """Grünwald–Letnikov with a ``window``-sample memory (a shift register of past inputs).

    Coefficients: c_j = h^(-α) w_j, j = 0..window-1; memory: the last window-1 inputs,
    newest first.
    """

    def __init__(self, alpha: float, h: float, window: int, full: bool = True):
        if window < 2:
            raise ValueError("the Grünwald–Letnikov window needs at least two samples")
        self.alpha, self.h, self.full = float(alpha), float(h), full
        self.name = "gl" if full else "gl_short"
        self.coefficients = gl_weights(alpha, window) * h ** (-alpha)
        self.memory_rows = window - 1

    def gain_expression(self, c):
        return c[0]

    def history_expression(self, mem, c):
        return ca.mtimes(mem.T, c[1:])

    def update_expression(self, mem, u, c):
        return ca.vertcat(u.T, mem[:-1, :])

    def apply(self, u: np.ndarray) -> np.ndarray:
        """D^α of the samples ``u`` by FFT convolution (same sum as the step, faster)."""
        return gl_apply(self.alpha, u, self.h, self.memory_rows + 1)

    def relaxation(self, K: float, steps: int) -> np.ndarray:
        """y + K D^α y = 1 on the numpy ring buffer (same sum as the step, faster)."""
        stream = GLStream(self.alpha, self.h, self.memory_rows + 1)
        out = np.empty(steps)
        for k in range(steps):
            out[k] = (1.0 - K * stream.memory_term()[0]) / (1.0 + K * self.coefficients[0])
            stream.step(out[k])
        return out

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Response of the sampled operator at z = e^{jωh}.

        Full memory grows without bound, so its response is that of the whole GL series,
        h^(-α) (1 - 1/z)^α; a short memory is the FIR sum Σ c_j z^-j.
        """
        wh = np.asarray(w, float) * self.h
        if self.full:
            return self.h ** (-self.alpha) * (1 - np.exp(-1j * wh)) ** self.alpha
        return np.exp(-1j * np.outer(wh, np.arange(self.coefficients.size))) @ self.coefficients


class FilterOperator(SampledOperator):
    """A sampled linear filter x+ = A x + B u, y = C x + D u (one state vector per channel).

    Coefficients: A (row-major), B, C, D.
    """

    def __init__(self, ss: StateSpace, alpha: float, h: float, name: str,
                 approx: RationalApprox | None = None):
        self.ss, self.alpha, self.h, self.name, self.approx = ss, float(alpha), float(h), name, \
            approx
        self.memory_rows = ss.order
        self.coefficients = np.concatenate([m.ravel() for m in (ss.A, ss.B, ss.C, ss.D)])

    @classmethod
    def rational(cls, approx: RationalApprox, h: float, discretization: str = "tustin"
                 ) -> FilterOperator:
        """A rational approximation of s^α discretised for step ``h``."""
        return cls(approx.discretize(h, discretization), approx.alpha, h,
                   approx.method.replace("-", "_"), approx)

    @classmethod
    def integrator(cls, h: float) -> FilterOperator:
        """The exact-order integral D^-1 as a running sum h Σ_{j<=k} u_j (the integer case).

        It equals Grünwald–Letnikov at α = -1 (all weights 1) in a single state.
        """
        one = np.ones((1, 1))
        return cls(StateSpace(one, h * one, one, h * one), -1.0, h, "integrator")

    def _matrices(self, c):
        n = self.memory_rows
        A = ca.reshape(c[: n * n], n, n).T  # coefficients are row-major (numpy ravel)
        return A, c[n * n: n * n + n], c[n * n + n: n * n + 2 * n].T, c[-1]

    def gain_expression(self, c):
        return c[-1]

    def history_expression(self, mem, c):
        _, _, C, _ = self._matrices(c)
        return ca.mtimes(C, mem).T

    def update_expression(self, mem, u, c):
        A, B, _, _ = self._matrices(c)
        return ca.mtimes(A, mem) + ca.mtimes(B, u.T)

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Response of the sampled filter at z = e^{jωh}."""
        ss, out = self.ss, []
        for z in np.exp(1j * np.asarray(w, float) * self.h):
            out.append((ss.C @ np.linalg.solve(z * np.eye(ss.order) - ss.A, ss.B) + ss.D)[0, 0])
        return np.array(out)


def make_operator(alpha: float, h: float, spec: OperatorSpec, horizon: int) -> SampledOperator:
    """The sampled D^α of ``spec`` for step ``h`` over a run of ``horizon`` samples."""
    if spec.method == "gl":
        return GLOperator(alpha, h, max(horizon, 2), full=True)
    if spec.method == "gl-short":
        return GLOperator(alpha, h, max(2, min(horizon, round(spec.memory / h) + 1)), full=False)
    if spec.method in METHODS:
        if spec.discretization not in DISCRETIZATIONS:
            raise ValueError(f"discretization must be one of {DISCRETIZATIONS}")
        return FilterOperator.rational(rational_approx(spec.method, alpha, spec.band,
                                                       spec.order), h, spec.discretization)
    raise ValueError(f"method must be one of {OPERATOR_METHODS}")
