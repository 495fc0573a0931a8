"""The proof of :mod:`.rigorous` for the digital loop: the controller as it runs.

The loop of :func:`fracjoint.sim.analysis.margins.coupled_loop` with ``digital=True``: the
state sampled every h, the voltage held (A_d = e^{Ah}, B_d = ∫_0^h e^{At} dt B), applied d
samples late, and the operators G_i(z) = h^λi (1 - 1/z)^-λi of full-memory Grünwald–Letnikov
(the integer controller's running sum: λ = 1). In q = (1 - 1/z)/h, so that G_i = q^-λi, the
characteristic function Φ = det(I - A_d/z - z^-(d+1) B_d K(z)) times (q^λ1 q^λ2)^n h^-5n is

    Φ̂(q) = det [[A_d q - Â, (1 - hq)^(d+1) B̂], [K̃(q), q^λ1 q^λ2 I]],
    Â = (A_d - I)/h,  B̂ = B_d/h,  K̃_j = (Kp_j q^λ2 + Ki_j)(M0_j q^λ1 + M1_j)

(the rows of :func:`~fracjoint.sim.analysis.margins.loop_matrices`). Φ̂ is a polynomial in
q, a = q^λ1 and b = q^λ2 of degrees n(d + 5), n and n, so its coefficients c_ijk are
interpolated exactly from determinants at the roots of unity scaled to |q| = 2/h, the end of
the contour, in ball arithmetic (A_d by python-flint's ball matrix exponential). As z runs
over the unit circle from 1 to -1 (ω from 0 to π/h), q runs from 0 to 2/h with
q^e = ((2/h) sin(ωh/2))^e e^{je(π/2 - ωh/2)}; Φ̂ is continuous there, real at both ends and
has the zeros of Φ for |z| > 1 (where q^λ has none), so the count of unstable closed-loop
modes is Z = -Δarg Φ̂ / π with the cells of :mod:`.rigorous`: the low tail [0, ω_lo]
(|q| <= ω), then frequency cells up to π/h, each with the enclosure Φ̂_m(√(ab)) +
Φ̂_m'(W)(W - √(ab)) + Σ_k (c_k(cell) - c_k(m)) q^e_k(W) (m: the parameter cell's midpoint).
"""

from __future__ import annotations

import itertools
import math

import casadi as ca

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError, require
from fracjoint.derive.operators import FilterOperator, GLOperator

from ..core.closed_loop import operators
from ..core.scenario import Scenario
from .balls import evaluate
from .margins import loop_matrices
from .rigorous import Prover, Terms, up

FORMAT = "fracjoint-rigorous-digital-1"
PREC = 200  # bits: the interpolation spans |q| from 0 to 2/h


def _check_loop(scenario: Scenario) -> None:
    """The digital proof covers full-memory GL operators (or the integer controller) and θ''
    read from the plant state."""
    for op in operators(scenario):
        exact = (isinstance(op, GLOperator) and op.full) or \
            (isinstance(op, FilterOperator) and op.name == "integrator")
        if not exact:
            raise InputError(scenario.source, "operator.method", "full-memory Grünwald–Letnikov "
                             "(\"gl\", memory covering the run): the digital proof's operator")
    if scenario.controller.accel != "exact":
        raise InputError(scenario.source, "controller.accel", "\"exact\" (the digital proof "
                         "reads θ'' from the plant state)", scenario.controller.accel)


class DigitalProver(Prover):
    """The cells of :mod:`.rigorous` for Φ̂ of the digital loop (module docstring)."""

    unstable = "closed-loop modes with |z| >= 1"

    def __init__(self, scenario: Scenario, box, path: bool = True, pose=None,
                 disk: float | None = None):
        _check_loop(scenario)
        if box or path:
            raise InputError("--box" if box else "--pose", "--box" if box else "--pose",
                             "one pose and no box: the digital proof is at the scenario's "
                             "parameter values and one frozen pose (cells over a box or the "
                             "path are not supported yet)")
        flint = require("flint", "prove")
        flint.ctx.prec = PREC
        n = scenario.model.n
        self.h, self.delay = float(scenario.dt), int(scenario.delay_steps)
        self.shape = (5 * n, n)
        self.grid = (n * (self.delay + 5) + 1, n + 1)
        self.end = up(flint.arb.pi() / self.h)
        self.orders = tuple(float(v) for v in scenario.controller.orders)
        super().__init__(scenario, box, path=path, pose=pose, disk=disk)
        self.flint.ctx.prec = PREC

    def _outputs(self, theta: ca.SX, structure: layout.Structure) -> tuple[ca.SX, list]:
        """The loop's matrices, row by row: A, B, M0, M1, then Kp and Ki; the exponents
        (i, j, k) of q^i a^j b^k."""
        A, B, M0, M1, _ = loop_matrices(structure, True)(theta)
        k = layout.controller_params(structure.n).split(
            layout.loop_params(structure).split(theta)["k"])
        values = ca.densify(ca.vertcat(*(ca.vec(m.T) for m in (A, B, M0, M1)), k["Kp"], k["Ki"]))
        nq, na = self.grid
        return values, list(itertools.product(range(nq), range(na), range(na)))

    def statement(self) -> str:
        return (f"digital frozen-pose linearisation (dt = {self.h} s, zero-order hold, "
                f"{self.delay} sample(s) of delay) has no closed-loop mode with |z| >= 1")

    def header(self) -> dict:
        return {**super().header(), "format": FORMAT, "precision": PREC, "dt": self.h,
                "delay_steps": self.delay, "shape": list(self.shape),
                "orders": list(self.orders), "end": self.end}

    # -- balls -------------------------------------------------------------------------

    def coefficients(self, parts: list) -> list:
        """c_ijk of Φ̂ (real balls, in the order of the exponents) from the loop's matrices."""
        flint, arb, acb = self.flint, self.arb, self.acb
        nx, n = self.shape
        h, d, (nq, na) = arb(self.h), self.delay, self.grid
        rows = [parts[i * nx:(i + 1) * nx] for i in range(nx)]
        inputs = [parts[nx * nx + i * n:nx * nx + (i + 1) * n] for i in range(nx)]
        at = nx * (nx + n)
        m0 = [parts[at + j * nx:at + (j + 1) * nx] for j in range(n)]
        m1 = [parts[at + (n + j) * nx:at + (n + j + 1) * nx] for j in range(n)]
        kp, ki = parts[at + 2 * n * nx:at + 2 * n * nx + n], parts[at + 2 * n * nx + n:]
        big = flint.arb_mat([[v * h for v in r] + [v * h for v in b] for r, b in
                             zip(rows, inputs, strict=True)] + [[0] * (nx + n)] * n).exp()
        ad = [[big[i, j] for j in range(nx)] for i in range(nx)]
        a_hat = [[(ad[i][j] - (i == j)) / h for j in range(nx)] for i in range(nx)]
        b_hat = [[big[i, nx + j] / h for j in range(n)] for i in range(nx)]
        radius = [2 / h, *((2 / h) ** arb(lam) for lam in self.orders)]  # any radii: exact
        sizes = (nq, na, na)

        def det(q, a, b):
            tail = (1 - h * q) ** (d + 1)
            top = [[ad[i][j] * q - a_hat[i][j] for j in range(nx)]
                   + [tail * b_hat[i][j] for j in range(n)] for i in range(nx)]
            bottom = [[(kp[j] * b + ki[j]) * (m0[j][c] * a + m1[j][c]) for c in range(nx)]
                      + [a * b if c == j else acb(0) for c in range(n)] for j in range(n)]
            return flint.acb_mat(top + bottom).det()

        def root(k: int, size: int):
            return acb(0, 2 * arb.pi() * k / size).exp()

        values = {p: det(*(r * root(i, m) for r, i, m in zip(radius, p, sizes, strict=True)))
                  for p in itertools.product(*(range(m) for m in sizes))}
        for axis, m in enumerate(sizes):  # the inverse transform, one variable at a time
            values = {p: sum((values[(*p[:axis], i, *p[axis + 1:])] * root(-i * p[axis], m)
                              for i in range(m)), acb(0)) / m for p in values}
        return [(values[p] / math.prod(r ** i for r, i in zip(radius, p, strict=True))).real
                for p in itertools.product(*(range(m) for m in sizes))]

    def terms(self, cell: list[list[float]], variant: int = 0) -> Terms:
        """The coefficients at the pose (a point: no parameter cell) and the exponents."""
        arb, data = self.arb, self.data[variant]
        point = evaluate(self.values, [[], *data], arb)[0]
        c, lam = self.coefficients(point[:-2]), point[-2:]
        e = [i + j * lam[0] + k * lam[1] for i, j, k in self.exponents]
        return Terms(c, c, [], e, [], [], [])

    def _power(self, w, e):
        """q^e over the real ball w ⊂ (0, π/h]: ((2/h) sin(wh/2))^e e^{je(π/2 - wh/2)}."""
        arb, h = self.arb, self.h
        return (2 * (w * h / 2).sin() / h) ** e * self.acb(0, e * (arb.pi() / 2 - w * h / 2)).exp()

    def value(self, t: Terms, lo: float, hi: float):
        """Φ̂ at ω = lo = hi (the end: exactly π/h), else over [lo, hi]: Φ̂(m) + Φ̂'(W)(W - m),
        m = √(lo hi)."""
        acb, h = self.acb, self.h
        if lo == hi:
            w = self.arb.pi() / h if lo == self.end else self.arb(lo)
            return sum((c * self._power(w, e) for c, e in zip(t.mid, t.e, strict=True)), acb(0))
        m, w = math.sqrt(lo * hi), self._interval(lo, hi)
        slope = sum((c * e * self._power(w, e - 1) for c, e in zip(t.mid, t.e, strict=True)
                     if not e.is_zero()), acb(0)) * acb(0, 1) * acb(0, -w * h).exp()
        return self.value(t, m, m) + slope * (w - m)

    def widening(self, t: Terms, lo: float, hi: float) -> list[float]:
        return []
