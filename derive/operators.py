"""Sampled fractional operators D^α as linear state machines with CasADi step functions.

Every method is one shape, the shape the generated C has: a memory (per channel), the
current input sample and a flat coefficient vector go in; the next memory and D^α at the
current instant come out. Coefficients are data, not constants baked into the expression,
so one generated step serves every order α and step h.

- ``gl``: Grünwald–Letnikov, full memory (the reference): a window as long as the run. Its
  CasADi step is the plain shift register; a closed loop keeps the history outside the step
  instead (:meth:`SampledOperator.closed_loop_form`) and sums it by block convolution.
- ``gl-short``: Grünwald–Letnikov with the last ``memory`` seconds (memory principle).
- ``gl-soe``: Grünwald–Letnikov, full memory in fixed memory: the first weights exact, the
  tail a sum of exponentials within ``tolerance`` over ``horizon`` (see :mod:`.soe`).
- ``oustaloup``, ``oustaloup-refined``, ``matsuda``: a rational approximation over
  ``band`` (see :mod:`.rational`), discretised by Tustin (prewarped) or ZOH.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from .gl import GL_BLOCK, BlockConvolution, GLStream, gl_apply, gl_weights
from .rational import Modal, RationalApprox, StateSpace
from .soe import ExpSum


@dataclass(frozen=True)
class OperatorSpec:
    """How to approximate D^α (the ``[operator]`` table of a scenario)."""

    method: str = "gl"  # the registry's DEFAULT_METHOD
    memory: float = 1.0  # seconds of memory, gl-short
    band: tuple[float, float] = (1e-3, 1e3)  # rad/s, rational methods
    order: int = 5  # N: 2N+1 pole/zero pairs (rational methods)
    discretization: str = "tustin"  # rational methods: tustin (prewarped) or zoh
    tolerance: float = 1e-6  # gl-soe: error relative to Σ|w_j| max|u|
    horizon: float | None = None  # gl-soe: seconds the bound holds for (None: the run)


class CRecord(NamedTuple):
    """An operator as the C harness's ``fj_operator`` holds it (kind: a name of
    :data:`fracjoint.derive.methods.C_KINDS`)."""

    kind: str
    rows: int
    terms: int
    coefficients: np.ndarray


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

    def c_record(self) -> CRecord:
        """The operator as the C harness reads it."""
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

    def closed_loop_form(self) -> SampledOperator:
        """The operator as a closed loop's step Function holds it (itself, unless the history
        is kept outside the step: see :class:`StreamedHistory`)."""
        return self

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

    def c_record(self) -> CRecord:
        """``FJ_GL_FULL`` (block convolution) for full memory, else ``FJ_GL`` (a ring)."""
        c = np.ascontiguousarray(self.coefficients, dtype=float)
        return CRecord("gl_full", self.memory_rows, GL_BLOCK, c) if self.full else \
            CRecord("gl", self.memory_rows, 0, c)

    def apply(self, u: np.ndarray) -> np.ndarray:
        """D^α of the samples ``u`` by FFT convolution (same sum as the step, faster)."""
        return gl_apply(self.alpha, u, self.h, self.memory_rows + 1)

    def history_stream(self, channels: int = 1) -> BlockConvolution:
        """The full-memory history by block convolution (same sum as the step, O(log² N))."""
        return BlockConvolution(self.coefficients, self.memory_rows + 1, channels)

    def closed_loop_form(self) -> SampledOperator:
        return StreamedHistory(self) if self.full else self

    def relaxation(self, K: float, steps: int) -> np.ndarray:
        """y + K D^α y = 1 streamed (same sum as the step, faster)."""
        out = np.empty(steps)
        if self.full:
            conv = BlockConvolution(self.coefficients, steps)
            for k in range(steps):
                out[k] = (1.0 - K * conv.history()[0]) / (1.0 + K * self.coefficients[0])
                conv.push(out[k])
            return out
        stream = GLStream(self.alpha, self.h, self.memory_rows + 1)
        for k in range(steps):
            out[k] = (1.0 - K * stream.memory_term()[0]) / (1.0 + K * self.coefficients[0])
            stream.step(out[k])
        return out

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Response of the sampled operator at z = e^{jωh}.

        Full memory grows without bound, so its response is that of the whole GL series,
        h^(-α) (1 - 1/z)^α; a short memory is the FIR sum Σ c_j z^-j.
        """
        wh = np.asarray(w) * self.h  # complex ω too: z = e^{jωh} off the unit circle
        if self.full:
            return self.h ** (-self.alpha) * (-np.expm1(-1j * wh)) ** self.alpha
        return np.exp(-1j * np.outer(wh, np.arange(self.coefficients.size))) @ self.coefficients


class StreamedHistory(SampledOperator):
    """Full-memory GL as a closed loop's step Function sees it: the memory is the history term.

    The step adds ``mem`` (one row, one column per channel) as the history and leaves it
    alone; the backend writes the history of each sample into it beforehand, from
    :meth:`GLOperator.history_stream` (CasADi backend) or the C harness's block convolution
    (``FJ_GL_FULL``). Coefficients: c_0 only. ``source`` is the operator it stands for.
    """

    def __init__(self, source: GLOperator):
        self.source, self.alpha, self.h = source, source.alpha, source.h
        self.name, self.full, self.memory_rows = source.name, True, 1
        self.coefficients = source.coefficients[:1].copy()

    def gain_expression(self, c):
        return c[0]

    def history_expression(self, mem, c):
        return mem.T

    def update_expression(self, mem, u, c):
        return mem

    def apply(self, u: np.ndarray) -> np.ndarray:
        return self.source.apply(u)

    def relaxation(self, K: float, steps: int) -> np.ndarray:
        return self.source.relaxation(K, steps)


class SOEOperator(SampledOperator):
    """``gl-soe``: the first W weights exactly, the tail a sum of M exponentials (:mod:`.soe`).

        y_k = Σ_{j<W} c_j u_{k-j} + Σ_m b_m z_m,   z_m <- r_m z_m + u_{k+1-W} (at the update)

    so z_m = Σ_{j>=W} r_m^(j-W) u_{k-j}, with r_m = e^(-s_m) and b_m = h^(-α) a_m r_m^W.
    Coefficients: c_0 .. c_{W-1}, r_1 .. r_M, b_1 .. b_M; memory: the last W-1 inputs (newest
    first), then the M exponential states. Fixed size, whatever the length of the run; within
    ``fit.horizon`` samples the output is within ``fit.tolerance`` Σ|c_j| max|u| of full GL.
    """

    def __init__(self, alpha: float, h: float, fit: ExpSum):
        self.alpha, self.h, self.fit, self.full = float(alpha), float(h), fit, True
        self.name = "gl_soe"
        W, scale = fit.window, h ** (-alpha)
        r = np.exp(-fit.rates)
        self.rates, self.gains = r, scale * fit.amplitudes * r**W
        self.coefficients = np.concatenate([gl_weights(alpha, W) * scale, r, self.gains])
        self.window, self.terms = W, fit.terms
        self.memory_rows = W - 1 + fit.terms

    def _parts(self, c):
        W, M = self.window, self.terms
        return c[:W], c[W:W + M], c[W + M:]

    def gain_expression(self, c):
        return c[0]

    def history_expression(self, mem, c):
        taps, _, b = self._parts(c)
        W = self.window
        out = ca.mtimes(mem[:W - 1, :].T, taps[1:])
        return out + ca.mtimes(mem[W - 1:, :].T, b) if self.terms else out

    def update_expression(self, mem, u, c):
        _, r, _ = self._parts(c)
        W, M = self.window, self.terms
        shifted = ca.vertcat(u.T, mem[:W - 2, :])
        if not M:
            return shifted
        channels = mem.shape[1]
        states = ca.repmat(r, 1, channels) * mem[W - 1:, :] + ca.repmat(mem[W - 2, :], M, 1)
        return ca.vertcat(shifted, states)

    def c_record(self) -> CRecord:
        """``FJ_GL_SOE``: the W - 1 inputs' ring and M exponential states."""
        return CRecord("gl_soe", self.window - 1, self.terms,
                       np.ascontiguousarray(self.coefficients, dtype=float))

    def apply(self, u: np.ndarray) -> np.ndarray:
        """The same output, vectorised: an FIR window plus M first-order recursions."""
        from scipy import signal  # here, not at import: scipy.signal costs a second

        u = np.asarray(u, dtype=float)
        flat = u.reshape(u.shape[0], -1)
        W = self.window
        y = signal.lfilter(self.coefficients[:W], [1.0], flat, axis=0)
        delayed = np.zeros_like(flat)
        delayed[W:] = flat[:max(flat.shape[0] - W, 0)]
        for r, b in zip(self.rates, self.gains, strict=True):
            y += b * signal.lfilter([1.0], [1.0, -r], delayed, axis=0)
        return y.reshape(u.shape)

    def relaxation(self, K: float, steps: int) -> np.ndarray:
        """y + K D^α y = 1 on the fixed memory (numpy; same algebra as the step)."""
        W, c = self.window, self.coefficients
        ring, z, out = np.zeros(W - 1), np.zeros(self.terms), np.empty(steps)
        for k in range(steps):
            rest = c[1:W] @ ring + self.gains @ z
            out[k] = (1.0 - K * rest) / (1.0 + K * c[0])
            z = self.rates * z + ring[-1]
            ring = np.concatenate([[out[k]], ring[:-1]])
        return out

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Response at z = e^{jωh}: Σ_{j<W} c_j z^-j + Σ_m b_m z^-W / (1 - r_m z^-1)."""
        zi = np.exp(-1j * np.asarray(w) * self.h)
        fir = np.polyval(self.coefficients[:self.window][::-1], zi)
        tail = sum(b * zi**self.window / (1 - r * zi) for r, b in zip(self.rates, self.gains,
                                                                       strict=True))
        return fir + tail


class FilterOperator(SampledOperator):
    """A sampled linear filter in modal (diagonal) form, one state per pole and channel:

        y = c . x + d u,   x_i <- x_i + (delta_i x_i + b_i u)

    with delta_i = lambda_i - 1 (lambda_i the discrete pole), O(r) per sample
    (:class:`~fracjoint.derive.rational.Modal`). Coefficients: delta (r), b (r), c (r), d.
    ``ss`` is the same filter as dense matrices.
    """

    def __init__(self, modal: Modal, alpha: float, h: float, name: str,
                 approx: RationalApprox | None = None):
        self.modal, self.alpha, self.h, self.name, self.approx = modal, float(alpha), \
            float(h), name, approx
        self.memory_rows = modal.order
        self.coefficients = np.concatenate([modal.delta, modal.b, modal.c, [modal.d]])

    @property
    def ss(self) -> StateSpace:
        return self.modal.state_space()

    @classmethod
    def rational(cls, approx: RationalApprox, h: float, discretization: str = "tustin"
                 ) -> FilterOperator:
        """A rational approximation of s^α discretised for step ``h``."""
        return cls(approx.modal(h, discretization), approx.alpha, h,
                   approx.method.replace("-", "_"), approx)

    @classmethod
    def integrator(cls, h: float) -> FilterOperator:
        """The exact-order integral D^-1 as a running sum h Σ_{j<=k} u_j (the integer case).

        It equals Grünwald–Letnikov at α = -1 (all weights 1) in a single state.
        """
        return cls(Modal(np.zeros(1), np.array([h]), np.ones(1), h), -1.0, h, "integrator")

    def c_record(self) -> CRecord:
        """``FJ_FILTER``: one state per pole."""
        return CRecord("filter", self.memory_rows, 0,
                       np.ascontiguousarray(self.coefficients, dtype=float))

    def _parts(self, c):
        r = self.memory_rows
        return c[:r], c[r:2 * r], c[2 * r:3 * r].T, c[3 * r]

    def gain_expression(self, c):
        return c[3 * self.memory_rows]

    def history_expression(self, mem, c):
        _, _, C, _ = self._parts(c)
        return ca.mtimes(C, mem).T

    def update_expression(self, mem, u, c):
        delta, b, _, _ = self._parts(c)
        return mem + (ca.repmat(delta, 1, mem.shape[1]) * mem + ca.mtimes(b, u.T))

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """Response of the sampled filter at z = e^{jωh}: d + Σ c_i b_i / (z - 1 - delta_i)
        (z - 1 as expm1, exact at low frequencies)."""
        zm1 = np.expm1(1j * np.asarray(w) * self.h)[:, None]
        m = self.modal
        return m.d + np.sum(m.c * m.b / (zm1 - m.delta), axis=1)
