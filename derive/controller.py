"""The cascaded fractional PI^λ voltage controller of the paper, as CasADi Functions.

Per joint, with estimates ĥ of the actuator parameters (equations of the paper):

    e   = q_d - q,                 z1 = D^(-λ1) e
    i_d = k̂m⁻¹ (Ĵm θ'' + B̂m θ' + K̂ θ - K̂ (q_d + K1 z1))       (13)
    i_e = i - i_d                                               (9)
    v   = Kp i_e + Ki D^(-λ2) i_e,   u = sat(v, ±v_max)          (17)-(20)

The motor acceleration θ'' is either measured (exact, from the plant state) or estimated
by a first-order filtered derivative of θ' (time constant ``accel_tau``, discretised
exactly). Gains, limits and estimates are inputs (``k``), as are the operators'
coefficients, so one Function serves every tuning; only the operator method, the number
of joints and the acceleration source change its structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .layout import controller_params, state
from .operators import SampledOperator

ACCEL_SOURCES = ("exact", "filtered")


def controller_core(n: int, accel: str = "exact") -> ca.Function:
    """The controller's algebra for one sample, with the operators' memory outside.

    ``controller_core(y, thdd, q_d, hist1, hist2, gain1, gain2, filt, k, h)
    -> (u, e, i_d, i_e, v, filt_next)``: ``hist`` is what each operator's memory contributes
    and ``gain`` its weight on the current sample, so D^-λ1 e = gain1 e + hist1 and
    D^-λ2 i_e = gain2 i_e + hist2; ``filt`` is the derivative filter's state. Memoryless
    otherwise, so the same Function serves every operator method (SX, flat C code).
    """
    if accel not in ACCEL_SOURCES:
        raise ValueError(f"accel must be one of {ACCEL_SOURCES}")
    y, thdd_meas, q_d = ca.SX.sym("y", state(n).size), ca.SX.sym("thdd", n), ca.SX.sym("q_d", n)
    hist1, hist2 = ca.SX.sym("hist1", n), ca.SX.sym("hist2", n)
    gain1, gain2 = ca.SX.sym("gain1"), ca.SX.sym("gain2")
    filt, k, h = ca.SX.sym("filt", n), ca.SX.sym("k", controller_params(n).size), ca.SX.sym("h")

    x = state(n).split(y)
    q, th, thd, cur = x["q"], x["theta"], x["thetadot"], x["i"]
    g = controller_params(n).split(k)
    tau = g["accel_tau"]
    if accel == "exact":
        thdd, filt_next = thdd_meas, filt
    else:  # d/dt of θ' through 1/(τ s + 1), exact discretisation of the filter state
        thdd = (thd - filt) / tau
        filt_next = filt + (1 - ca.exp(-h / tau)) * (thd - filt)

    e = q_d - q
    z1 = gain1 * e + hist1
    i_d = (g["Jm_hat"] * thdd + g["Bm_hat"] * thd + g["K_hat"] * th
           - g["K_hat"] * (q_d + g["K1"] * z1)) / g["km_hat"]
    i_e = cur - i_d
    v = g["Kp"] * i_e + g["Ki"] * (gain2 * i_e + hist2)
    u = ca.fmin(ca.fmax(v, -g["v_max"]), g["v_max"])
    names_in = ["y", "thdd", "q_d", "hist1", "hist2", "gain1", "gain2", "filt", "k", "h"]
    return ca.Function(f"controller_core_{accel}",
                       [y, thdd_meas, q_d, hist1, hist2, gain1, gain2, filt, k, h],
                       [u, e, i_d, i_e, v, filt_next], names_in,
                       ["u", "e", "i_d", "i_e", "v", "filt_next"], {"cse": True})


@dataclass(frozen=True)
class Controller:
    """The controller step and the layout of its memory.

    ``step(y, thdd, q_d, mem, k, c1, c2) -> (u, mem_next, e, i_d, i_e, v)`` where y is the
    plant state [q, q', θ, θ', i] (the controller reads q, θ, θ', i), ``thdd`` the measured
    motor acceleration (ignored when filtered), ``mem`` the flat controller memory
    (outer operator, inner operator, derivative filter), ``c1``/``c2`` the coefficients of
    the outer and inner operators.
    """

    n: int
    step: ca.Function
    outer: SampledOperator
    inner: SampledOperator
    accel: str

    @property
    def memory_size(self) -> int:
        return (self.outer.memory_rows + self.inner.memory_rows + 1) * self.n

    def initial_memory(self, thetad0: np.ndarray | None = None) -> np.ndarray:
        """Zero operator history; the derivative filter starts at the initial motor rate."""
        mem = np.zeros(self.memory_size)
        if thetad0 is not None:
            mem[-self.n:] = thetad0
        return mem


def build_controller(n: int, outer: SampledOperator, inner: SampledOperator,
                     accel: str = "exact") -> Controller:
    """The controller for ``n`` joints: :func:`controller_core` with the operators' memory."""
    if outer.h != inner.h:
        raise ValueError("both operators must be sampled with the same step")
    core = controller_core(n, accel)
    y, thdd, q_d = ca.MX.sym("y", state(n).size), ca.MX.sym("thdd", n), ca.MX.sym("q_d", n)
    r1, r2 = outer.memory_rows, inner.memory_rows
    mem = ca.MX.sym("mem", (r1 + r2 + 1) * n)
    k = ca.MX.sym("k", core.size1_in(8))
    c1 = ca.MX.sym("c1", outer.coefficients.size)
    c2 = ca.MX.sym("c2", inner.coefficients.size)
    m1 = ca.reshape(mem[: r1 * n], r1, n)
    m2 = ca.reshape(mem[r1 * n:(r1 + r2) * n], r2, n)
    filt = mem[(r1 + r2) * n:]
    u, e, i_d, i_e, v, filt_next = core(
        y, thdd, q_d, outer.history_expression(m1, c1), inner.history_expression(m2, c2),
        outer.gain_expression(c1), inner.gain_expression(c2), filt, k, outer.h)
    mem_next = ca.vertcat(ca.vec(outer.update_expression(m1, e, c1)),
                          ca.vec(inner.update_expression(m2, i_e, c2)), filt_next)
    step = ca.Function("controller_step", [y, thdd, q_d, mem, k, c1, c2],
                       [u, mem_next, e, i_d, i_e, v],
                       ["y", "thdd", "q_d", "mem", "k", "c1", "c2"],
                       ["u", "mem_next", "e", "i_d", "i_e", "v"])
    return Controller(n=n, step=step, outer=outer, inner=inner, accel=accel)
