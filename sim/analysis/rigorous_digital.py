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
W. At its centre M_m = M(x_m, q_m, a_m, b_m) and G = M_m⁻¹; over the cell
M - M_m = Σ_v δ_v D_v (mean value: v runs over the cell coordinates with D_v = ∂M/∂x_v, the
derivatives of A_d and B_d those of e^{[[A, B], [0, 0]] h} by the block-triangular
exponential, and over q, a, b with δ their range over W less the centre), and

    Φ̂ ∈ det M_m (1 + e_1 + e_2 + R),  F = Σ_v δ_v G D_v,  e_1 = tr F,
    e_2 = ((tr F)² - tr F²)/2,  |R| <= Π_i (1 + r_i) - 1 - e_1(r) - e_2(r),

r_i the 2-norm of row i of Σ_v |δ_v| |G D_v| after an Osborne diagonal balancing (a
similarity: det(I + F) is 1 + e_1 + e_2 plus the principal minors of order >= 3, each at
most the product of its rows' 2-norms by Hadamard's inequality). Every quantity is a ball
(python-flint), so the enclosure holds for every point of the cell. As in :mod:`.rigorous`,
the count is taken at the domain's centre (cells in half-planes through 0, their argument
increments summed) and every other cell need only exclude 0. The margin floors' tests
(:func:`~.rigorous.margin_checks`) read the enclosures of several variants of Φ̂ as
first-order forms, det M_m + Σ_v det M_m tr(G D_v) δ_v + det M_m (e_2 + R), and combine
them before taking their balls.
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
from .rigorous import (
    Prover,
    arg_in,
    bound,
    centred,
    fixed_orders,
    frequency_edges,
    holds,
    rectangle,
    up,
)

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

    # -- balls -------------------------------------------------------------------------

    def _loop(self, parts: list, slopes: list | None = None) -> dict:
        """The matrices of a point or a cell (lists of balls); with ``slopes`` (∂parts/∂x_v
        over the cell) also their derivatives, those of A_d and B_d by the exponential of
        [[Z, Z_v], [0, Z]], Z = [[A, B], [0, 0]] h."""
        flint, arb, h = self.flint, self.arb, self.arb(self.h)
        nx, n = self.shape

        def split(v):
            it = iter(v)
            out = {"A": [[next(it) for _ in range(nx)] for _ in range(nx)],
                   "B": [[next(it) for _ in range(n)] for _ in range(nx)]}
            out["M0"], out["M1"] = ([[next(it) for _ in range(nx)] for _ in range(n)]
                                    for _ in range(2))
            out["Kp"], out["Ki"] = [next(it) for _ in range(n)], [next(it) for _ in range(n)]
            return out

        def z(m):
            return [[v * h for v in m["A"][i]] + [v * h for v in m["B"][i]] for i in range(nx)] \
                + [[arb(0)] * (nx + n) for _ in range(n)]

        loop = split(parts)
        Z = z(loop)
        E = flint.arb_mat(Z).exp()
        loop["Ad"] = [[E[i, j] for j in range(nx)] for i in range(nx)]
        loop["Bd"] = [[E[i, nx + j] for j in range(n)] for i in range(nx)]
        loop["d"] = []
        for row in slopes or []:
            d, size = split(row), nx + n
            Zv = z(d)
            F = flint.arb_mat([Z[i] + Zv[i] for i in range(size)]
                              + [[arb(0)] * size + Z[i] for i in range(size)]).exp()
            d["Ad"] = [[F[i, size + j] for j in range(nx)] for i in range(nx)]
            d["Bd"] = [[F[i, size + nx + j] for j in range(n)] for i in range(nx)]
            loop["d"].append(d)
        return loop

    def _matrix(self, m: dict, q, a, b, part: str = "M", d: dict | None = None):
        """M (``part`` "M"), ∂M/∂q, ∂M/∂a, ∂M/∂b ("q", "a", "b") or, with ``d`` (a
        coordinate's derivatives), ∂M/∂x_v ("x"), at (q, a, b), as an acb_mat."""
        acb, h, dl = self.acb, self.arb(self.h), self.delay
        nx, n = self.shape
        zero = acb(0)
        rows = []
        for i in range(nx):
            if part == "M":
                row = [m["Ad"][i][j] * q - (m["Ad"][i][j] - (i == j)) / h for j in range(nx)]
                row += [(1 - h * q) ** (dl + 1) * m["Bd"][i][j] / h for j in range(n)]
            elif part == "q":
                row = [acb(m["Ad"][i][j]) for j in range(nx)]
                row += [-(dl + 1) * (1 - h * q) ** dl * m["Bd"][i][j] for j in range(n)]
            elif part == "x":
                row = [d["Ad"][i][j] * (q - 1 / h) for j in range(nx)]
                row += [(1 - h * q) ** (dl + 1) * d["Bd"][i][j] / h for j in range(n)]
            else:
                row = [zero] * (nx + n)
            rows.append(row)
        for j in range(n):
            gain, inner = m["Kp"][j] * b + m["Ki"][j], [m["M0"][j][k] * a + m["M1"][j][k]
                                                       for k in range(nx)]
            if part == "M":
                row = [gain * v for v in inner] + [a * b * (k == j) for k in range(n)]
            elif part == "a":
                row = [gain * m["M0"][j][k] for k in range(nx)] + [b * (k == j) for k in range(n)]
            elif part == "b":
                row = [m["Kp"][j] * v for v in inner] + [a * (k == j) for k in range(n)]
            elif part == "x":
                dgain = d["Kp"][j] * b + d["Ki"][j]
                row = [dgain * v + gain * (d["M0"][j][k] * a + d["M1"][j][k])
                       for k, v in enumerate(inner)] + [zero] * n
            else:
                row = [zero] * (nx + n)
            rows.append(row)
        return self.flint.acb_mat(rows)

    def _qab(self, w):
        """(q, q^λ1, q^λ2) over the real ball w ⊂ [0, π/h]."""
        arb, acb, h = self.arb, self.acb, self.arb(self.h)
        r = 2 * (w * h / 2).sin() / h
        phase = arb.pi() / 2 - w * h / 2
        out = []
        for e in (arb(1), *(arb(v) for v in self.orders)):
            size = r ** e if r > 0 else arb(0).union(r.upper() ** e)
            out.append(size * acb(0, e * phase).exp())
        return out

    def point(self, t: dict, w: float):
        """Φ̂ at the cell's midpoint and ω = w (the end: exactly π/h)."""
        if w == 0.0:
            q = a = b = self.acb(0)
        else:
            q, a, b = self._qab(self.arb.pi() / self.h if w == self.end else self.arb(w))
        return self._matrix(t["mid"], q, a, b).det()

    def enclosure(self, t: dict, lo: float, hi: float,
                  shares: bool = False) -> tuple[list, list, list]:
        """Φ̂ over [lo, hi] x the cell (module docstring) as a first-order form: the terms
        [det M_m, det M_m tr F_1, ..., det M_m (e_2 + R)] of the weights [1, δ_1, ..., 1]
        (:func:`~.rigorous.bound`); with ``shares``, each coordinate's share of the
        perturbation, the parameter cell's coordinates, then q, a and b (the frequency
        interval's), else an empty list."""
        arb, acb = self.arb, self.acb
        w_m = math.sqrt(lo * hi) if lo > 0 else hi / 2
        centre = self._qab(arb(w_m))
        cell = self._qab(self._interval(lo, hi))
        M_m = self._matrix(t["mid"], *centre)
        G = M_m.inv()
        terms = [(acb(x - xm), self._matrix(t["over"], *cell, "x", d))
                 for x, xm, d in zip(t["box"], t["x_mid"], t["over"]["d"], strict=True)]
        terms += [(c - m, self._matrix(t["over"], *cell, part))
                  for c, m, part in zip(cell, centre, "qab", strict=True)]
        size = M_m.nrows()
        Fs = [(delta, G * D) for delta, D in terms]
        plain = [F.trace() for _, F in Fs]
        traces = [delta * trace for (delta, _), trace in zip(Fs, plain, strict=True)]
        # e_2(F) = ((tr F)² - tr F²)/2 exactly, F = Σ_v δ_v F_v; the orders >= 3 by row norms
        square = {(v, w): Fs[v][0] * Fs[w][0] * (Fs[v][1] * Fs[w][1]).trace()
                  for v, w in itertools.combinations_with_replacement(range(len(Fs)), 2)}
        linear = sum(traces, acb(0))
        second = (linear * linear - sum(((1 if v == w else 2) * x for (v, w), x in
                                         square.items()), acb(0))) / 2
        reach = [abs(delta).upper() for delta, _ in Fs]
        bound = [[sum((d * abs(F[i, j]) for d, (_, F) in zip(reach, Fs, strict=True)), arb(0))
                  for j in range(size)] for i in range(size)]

        # Π(1 + r_i) - 1 - e_1(r) - e_2(r), r the balanced rows' 2-norms
        scale = _balance([[float(v.upper()) for v in row] for row in bound])
        r = [sum(((v.upper() * (scale[i] / scale[j])) ** 2 for j, v in enumerate(row)),
                 arb(0)).sqrt() for i, row in enumerate(bound)]
        one = sum(r, arb(0))
        radius = arb(0, up(math.prod((1 + v for v in r), start=arb(1)) - 1 - one
                           - (one * one - sum((v * v for v in r), arb(0))) / 2))
        # a coordinate's share: its first- and second-order terms alone
        split = [float((abs(traces[v]) + abs(square[v, v] - traces[v] * traces[v]) / 2
                        ).upper()) for v in range(len(Fs))] if shares else []
        det = M_m.det()
        return ([det, *(det * trace for trace in plain), det * (second + acb(radius, radius))],
                [acb(1), *(delta for delta, _ in Fs), acb(1)], split)

    def terms(self, cell: list[list[float]], variant: int = 0) -> dict:
        """The cell's loop at its midpoint and over it (with the slopes), as balls."""
        arb, data = self.arb, self.data[variant]
        box = [self._interval(lo, hi) for lo, hi in cell]
        mid = [(lo + hi) / 2 for lo, hi in cell]
        at = [[arb(v) for v in mid], *data]
        point = evaluate(self.values, at, arb)[0]
        size, m = len(point), len(cell)
        rows_mid = evaluate(self.slopes, at, arb)[0]
        whole, slope, curv = (evaluate(prog, [box, *data], arb)[0]
                              for prog in (self.values, self.slopes, self.curvature))
        parts = [centred(point[k], whole[k], slope[k::size], box, mid) for k in range(size)]
        rows = [[centred(rows_mid[k + size * c], slope[k + size * c],
                         curv[k + size * c::size * m], box, mid)
                 for k in range(size)] for c in range(m)]
        fixed_orders(rows)
        return {"mid": self._loop(point[:-2]),
                "over": self._loop(parts[:-2], [row[:-2] for row in rows]),
                "box": box, "x_mid": mid}

    def _prepare(self, box: list[list[float]]) -> list[dict]:
        return [self.terms(box, v) for v in range(len(self.variants))]

    def start(self, box: list[list[float]]) -> tuple[list[dict], list[float]]:
        """No tails: the contour ends at π/h."""
        return [], [0.0, *frequency_edges(W_FIRST, self.end)]

    def spine(self, point: list[list[float]]) -> tuple[list[dict], int | None, dict | None]:
        """Frequency cells at one point from ω = 0 to π/h whose enclosures lie in
        half-planes through 0, halved until they do, and its count of unstable modes."""
        arb, acb = self.arb, self.acb
        t = self.prepared(point)[0]
        edges = self.start(point)[1]
        stack = [(a, b, 0) for a, b in itertools.pairwise(edges)][::-1]
        values = {0.0: self.point(t, 0.0)}
        winding, out = arb(0), []
        while stack:
            a, b, depth = stack.pop()
            enclosure, va = bound(*self.enclosure(t, a, b)[:2]), values[a]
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

    def cell(self, box: list[list[float]], a: float, b: float) -> tuple[dict | None,
                                                                       int | None, str]:
        """The cell box x [a, b] if Φ̂ and every margin test exclude 0 there, else None, the
        coordinate to halve (None: the frequency interval) and why."""
        variants = self.prepared(box)
        form, weights, shares = self.enclosure(variants[0], a, b, shares=bool(box))
        enclosure = bound(form, weights)
        known = {0: form}  # the variants' forms, shared by the tests
        if enclosure.contains(0):
            why = "Φ may vanish"
        elif not all(self._holds(variants, check, a, b, known, weights)
                     for check in self.checks):
            why = "a margin test fails"
        else:
            return {"box": box, "kind": "mid", "omega": [a, b],
                    "enclosure": rectangle(enclosure)}, None, ""
        # halve the coordinate that outweighs the frequency interval (or is large alone)
        i = self.widest(box, shares[:len(box)]) if box else None
        if i is not None and not shares[i] <= min(0.5, sum(shares[len(box):])):
            return None, i, why
        return None, None, why

    def _holds(self, variants: list, check: dict, a: float, b: float, forms: dict,
               weights: list) -> bool:
        """A margin test over [a, b] x the cell (``forms``: the variants' first-order forms
        there, filled as needed), the combinations formed before their balls."""
        mixes = check["polynomial"]
        for v in {v for mix in mixes for _, v in mix} - forms.keys():
            forms[v] = self.enclosure(variants[v], a, b)[0]
        mixed = [[sum((w * forms[v][i] for w, v in mix), self.acb(0))
                  for i in range(len(weights))] for mix in mixes]
        return holds(self.flint, check, mixed, weights, b)


def _balance(P: list[list[float]], sweeps: int = 8) -> list[float]:
    """Powers of two s_i that balance the row and column sums of s_i P_ij / s_j (Osborne):
    the similarity leaves det(I + F) and tr F alone and shrinks the row norms."""
    n = len(P)
    s = [1.0] * n
    for _, i in itertools.product(range(sweeps), range(n)):
        row = sum(P[i][j] * s[i] / s[j] for j in range(n) if j != i)
        col = sum(P[j][i] * s[j] / s[i] for j in range(n) if j != i)
        if row > 0 and col > 0:
            s[i] *= 2.0 ** round(0.5 * math.log2(col / row))
    return s
