"""The proof of :mod:`.rigorous` for the digital loop: the controller as it runs.

The loop of :func:`fracjoint.sim.analysis.margins.coupled_loop` with ``digital=True``: the
state sampled every h, the voltage held (A_d = e^{Ah}, B_d = ∫_0^h e^{At} dt B), applied d
samples late, and the operators G_i(z) = h^λi (1 - 1/z)^-λi of full-memory Grünwald–Letnikov
(the integer controller's running sum: λ = 1). In q = (1 - 1/z)/h, so that G_i = q^-λi, the
characteristic function Φ = det(I - A_d/z - z^-(d+1) B_d K(z)) times (q^λ1 q^λ2)^n h^-5n is

    Φ̂ = det M,   M(x, q, a, b) = [[A_d q - Â, (1 - hq)^(d+1) B̂], [K̃, a b I]],
    Â = (A_d - I)/h,  B̂ = B_d/h,  K̃_j = (Kp_j b + Ki_j)(M0_j a + M1_j),  a = q^λ1, b = q^λ2

(the rows of :func:`~fracjoint.sim.analysis.margins.loop_matrices` at the cell coordinate x).
As ω runs from 0 to π/h (z over the upper unit circle), q = (2/h) sin(ωh/2) e^{j(π/2 - ωh/2)}
runs from 0 to 2/h; Φ̂ is continuous there, real at both ends, and has the zeros of Φ for
|z| > 1 (where q^λ has none), so the number of closed-loop modes with |z| >= 1 is
Z = -Δarg Φ̂ / π.

A cell is a parameter cell X (box x arc, as in :mod:`.rigorous`) times a frequency interval
W. Its enclosure is the checker's own (:func:`fracjoint.prove.digital.enclosure`: N =
det(G M) = Φ̂ det G, G a float inverse of M at the cell's centre, to second order in the
mean-value perturbation with a Hadamard bound on the rest, the 12 x 12 algebra in verified
midpoint-radius floats), so what the prover accepts the checker recomputes to the bit on
the same machine. As in :mod:`.rigorous`, the count is taken at the domain's centre (cells
whose Φ̂ lies in a half-plane through 0, their argument increments summed) and every other
cell need only exclude 0, and every margin floor's test (:func:`fracjoint.prove.model.holds`)
its polynomial, on the variants' first-order forms of Φ̂ combined before their balls.
"""

from __future__ import annotations

import itertools
import math

import casadi as ca

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError, require
from fracjoint.derive.operators import FilterOperator, GLOperator
from fracjoint.prove import digital
from fracjoint.prove.model import Model, holds

from ..core.closed_loop import operators
from ..core.scenario import Scenario
from .margins import loop_matrices
from .rigorous import Prover, arg_in, frequency_edges, rectangle, up

FORMAT = "fracjoint-rigorous-digital-1"
OMEGA_DEPTH = 40  # a frequency cell is halved at most this often
W_FIRST = 1e-3  # rad/s: the first frequency cell is [0, W_FIRST]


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
    """The cells of Φ̂ for the digital loop (module docstring)."""

    unstable = "closed-loop modes with |z| >= 1"
    second_order = True

    def __init__(self, scenario: Scenario, box, path: bool = True, pose=None,
                 disk: float | None = None, delay: float | None = None):
        _check_loop(scenario)
        flint = require("flint", "prove")
        n = scenario.model.n
        self.h, self.delay = float(scenario.dt), int(scenario.delay_steps)
        self.shape = (5 * n, n)
        self.end = up(flint.arb.pi() / self.h)
        self.orders = tuple(float(v) for v in scenario.controller.orders)
        super().__init__(scenario, box, path=path, pose=pose, disk=disk, delay=delay)
        self.model = Model(self.header())  # the checker's view of the certificate

    def _outputs(self, theta: ca.SX, structure: layout.Structure) -> tuple[ca.SX, list]:
        """The loop's matrices, row by row: A, B, M0, M1, then Kp and Ki."""
        A, B, M0, M1, _ = loop_matrices(structure, True)(theta)
        k = layout.controller_params(structure.n).split(
            layout.loop_params(structure).split(theta)["k"])
        return ca.densify(ca.vertcat(*(ca.vec(m.T) for m in (A, B, M0, M1)), k["Kp"],
                                     k["Ki"])), []

    def statement(self) -> str:
        return (f"digital frozen-pose linearisation (dt = {self.h} s, zero-order hold, "
                f"{self.delay} sample(s) of delay) has no closed-loop mode with |z| >= 1")

    def header(self) -> dict:
        return {**super().header(), "format": FORMAT, "dt": self.h, "delay_steps": self.delay,
                "shape": list(self.shape), "orders": list(self.orders), "end": self.end,
                "curvature": self.curvature}

    def terms(self, cell: list[list[float]], variant: int = 0) -> dict:
        """The cell's loop at its midpoint and over it (the checker's)."""
        return digital.terms(self.model, cell, variant)

    def point(self, t: dict, w: float):
        """Φ̂ at the cell's midpoint and ω = w (the end: exactly π/h)."""
        return digital.point(self.model.c, t, self.arb.pi() / self.h if w == self.end
                             else self.arb(w))

    def _prepare(self, box: list[list[float]]) -> list[dict]:
        return [self.terms(box, v) for v in range(len(self.variants))]

    def start(self, box: list[list[float]]) -> tuple[list[dict], list[float]]:
        """No tails: the contour ends at π/h."""
        return [], [0.0, *frequency_edges(W_FIRST, self.end)]

    def spine(self, point: list[list[float]]) -> tuple[list[dict], int | None, dict | None]:
        """Frequency cells at one point from ω = 0 to π/h whose enclosures of Φ̂ lie in
        half-planes through 0, halved until they do, and its count of unstable modes."""
        arb, acb = self.arb, self.acb
        t = self.prepared(point)[0]
        edges = self.start(point)[1]
        stack = [(a, b, 0) for a, b in itertools.pairwise(edges)][::-1]
        values = {0.0: self.point(t, 0.0)}
        winding, out = arb(0), []
        while stack:
            a, b, depth = stack.pop()
            value, _, got, _, _ = digital.judge(self.model, [t], [(a, b)], margins=False)[0]
            enclosure, va = value * digital.scale(got["G"]), values[a]
            r = acb(float(va.real.mid()), -float(va.imag.mid()))
            if (enclosure * r).real > 0:
                vb = values.setdefault(b, self.point(t, b))
                winding += arg_in(arb, vb * r) - arg_in(arb, va * r)
                out.append({"box": point, "kind": "mid", "omega": [a, b],
                            "enclosure": rectangle(enclosure)})
                continue
            mid = math.sqrt(a * b) if a > 0 else b / 10
            if depth >= OMEGA_DEPTH or not a < mid < b:
                return out, None, {"box": point, "omega": [a, b], "why": "Φ may vanish"}
            values[mid] = self.point(t, mid)
            stack += [(mid, b, depth + 1), (a, mid, depth + 1)]
        zeros = (-winding / arb.pi()).unique_fmpz()
        if zeros is None:
            return out, None, {"box": point, "omega": [0.0, self.end],
                               "why": "winding undetermined"}
        return out, int(zeros), None

    def cells(self, box: list[list[float]], omegas: list) -> list[tuple[dict | None, int | None,
                                                                     str]]:
        """Each cell box x [a, b] of ``omegas`` (all at once) if N and every margin test
        exclude 0 there, else None, the coordinate to halve (None: the frequency interval)
        and why."""
        out = []
        for (a, b), (value, weights, got, tests, polys) in zip(
                omegas, digital.judge(self.model, self.prepared(box), omegas), strict=True):
            if value.contains(0):
                why = "Φ may vanish"
            elif not all(holds(x, p, weights, b) for x, p in zip(tests, polys, strict=True)):
                why = "a margin test fails"
            else:
                out.append(({"box": box, "kind": "mid", "omega": [a, b],
                             "enclosure": rectangle(value)}, None, ""))
                continue
            # halve the coordinate that outweighs the frequency interval (or is large alone)
            shares = got["shares"]
            i = self.widest(box, shares[:len(box)]) if box else None
            split = i is not None and not shares[i] <= min(0.5, sum(shares[len(box):]))
            out.append((None, i if split else None, why))
        return out
