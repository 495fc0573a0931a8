"""A proof of stability of the frozen-pose linearisation, in complex ball arithmetic.

The continuous loop's characteristic function, cleared of divisions, is the generalised
polynomial Δ(s) Π P_j(s) = Σ_k c_k(θ) s^(e_k), e_k = a_k + b_k λ1 + c_k λ2
(:func:`fracjoint.derive.stability.delta_coefficients`; the motor polynomials P_j have their
zeros in the open left half-plane). Its coefficients are evaluated with python-flint's
``arb`` balls by walking the CasADi algorithm (:mod:`.balls`) over a *parameter cell*: a
sub-box of the uncertainty box (θ affine in its keys) times an arc of the trajectory (the
pose q(t) from the two-link inverse kinematics' own CasADi expression).

The proof has two parts (:func:`prove`):

- **the count at one point**, the domain's centre x_c (the *spine*): ω ∈ [0, ∞] is covered
  by a low tail [0, ω_lo] (|Δ - c_0| <= Σ_(k>0) |c_k| ω_lo^(e_k) < |c_0|, c_0 real), a high
  tail [ω_hi, ∞) (|Δ / (c_L (jω)^(e_L)) - 1| <= Σ_(k≠L) |c_k/c_L| ω_hi^(e_k - e_L) < 1) and
  frequency cells in between whose enclosures lie in open half-planes through 0; the
  argument's increments sum to the winding, and the number of zeros in Re s >= 0 on the
  principal sheet is Z = e_L/2 - Δarg/π, a ball that must hold the integer 0;
- **zero exclusion everywhere**: the domain x [0, ∞] is cut into cells (parameter cell x
  frequency interval, halved in whichever coordinate matters most, so the cut is local) on
  each of which the ball enclosure of Δ (second-order Taylor in ω, mean-value term in the
  parameters; the tails' bounds at the ends) excludes 0, and so does every margin floor's
  polynomial (:func:`margin_checks`).

Δ is continuous and nowhere zero on the connected domain x the axis, so the winding, an
integer multiple of π fixed by the ends, cannot change: Z is the centre's everywhere (the
zero-exclusion principle). Every cell goes to ``certificate.json``, which
:mod:`fracjoint.prove.check` re-verifies from the file alone.

Proved: the continuous frozen-pose linearisation, for every parameter of the box and every
pose on the path (or at one pose), every ω; with disk- and delay-margin floors, the
perturbed determinants too. Not proved: the time-varying nonlinear loop (see the
robust-design guide, docs/robust.md); the digital loop is :mod:`.rigorous_digital`'s.
"""

from __future__ import annotations

import itertools
import json
import math
import multiprocessing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError, require
from fracjoint.derive.kinematics import Circle, _circle_functions
from fracjoint.derive.stability import delta_coefficients

from ..core.batch import map_chunks
from ..core.scenario import Scenario
from .balls import evaluate, program
from .stability import linear_loop
from .uncertainty import Box

FORMAT = "fracjoint-rigorous-1"
PREC = 80  # bits of the balls
PAD = 2.0**-24  # relative padding of the stored enclosures (the checker recomputes its own)
PER_DECADE = 4  # first frequency cells per decade
OMEGA_DEPTH = 40  # a frequency cell is halved at most this often
CELL_DEPTH = 16  # a parameter cell is halved at most this often
ARC_DEPTH = 10  # a delay test's arc of the unit circle is halved at most this often
MEMO = 256  # parameter cells whose data is kept
PARTS = 16  # parts of the domain per worker process (enough to balance them)
BATCH = 64  # frequency intervals of one parameter cell tested together, at most


@dataclass
class Outcome:
    """The prover's verdict and the cells of its certificate."""

    proved: bool
    cells: list[dict]  # the cover of the domain x ω
    groups: int  # parameter cells among them
    failure: dict | None = None
    spine: list[dict] = field(default_factory=list)  # the frequency cells at the centre


class Prover:
    """The data of a certificate (programs, θ, ranges, path) and its cell tests.

    The cell coordinates x are the box's ranges (scenario units), then the time on the path.
    One program maps (x, θ_0, directions, lo, hi) to the coefficients c_k and λ1, λ2, with
    θ = θ_0 + Σ_r (x_r - lo_r)/(hi_r - lo_r) d_r and the pose q(t) of the inverse
    kinematics; a second gives its Jacobian in x. Over a cell the coefficients are the
    centred form F(mid) + J(cell) (x - mid), intersected with F(cell).
    """

    def __init__(self, scenario: Scenario, box: Box | None, path: bool = True,
                 pose: np.ndarray | None = None, disk: float | None = None,
                 delay: float | None = None):
        self.flint = require("flint", "prove")
        self.flint.ctx.prec = PREC
        self.arb, self.acb = self.flint.arb, self.flint.acb
        structure = scenario.model.structure
        lay = layout.loop_params(structure)
        offsets = dict(zip((blk.name for blk in lay.blocks),
                           np.cumsum([0, *(blk.size for blk in lay.blocks)]).tolist(),
                           strict=False))
        ranges = box.ranges if box else ()
        base = scenario.updated(box.assignments([r.lo for r in ranges])) if box else scenario
        start = scenario.reference([0.0]).q[0] if pose is None else np.asarray(pose, float)
        self.theta = linear_loop(base, start).theta
        self.ranges = []
        for i, r in enumerate(ranges):
            corner = [rr.lo for rr in ranges]
            corner[i] = r.hi
            theta_hi = linear_loop(scenario.updated(box.assignments(corner)), start).theta
            self.ranges.append({"label": r.label, "lo": r.lo, "hi": r.hi,
                                "direction": (theta_hi - self.theta).tolist()})
        if box:
            self._check_affine(scenario, box, start)
        self.span = [[r["lo"], r["hi"]] for r in self.ranges]
        if path:
            self.span.append([0.0, float(scenario.trajectory.period)])
        size, m, nr = lay.size, len(self.span), len(self.ranges)
        x, theta0 = ca.SX.sym("x", m), ca.SX.sym("theta0", size)
        dirs, lo, hi = ca.SX.sym("directions", size * nr), ca.SX.sym("lo", nr), \
            ca.SX.sym("hi", nr)
        theta = theta0
        for r in range(nr):
            theta = theta + (x[r] - lo[r]) / (hi[r] - lo[r]) * dirs[r * size:(r + 1) * size]
        if path:
            q = _reference(scenario)(x[m - 1])
            theta = ca.vertcat(theta[:offsets["q"]], q, theta[offsets["q"] + structure.n:])
        values, exponents = self._outputs(theta, structure)
        self.exponents = [list(e) for e in exponents]
        out = ca.vertcat(values, theta[offsets["lambda1"]], theta[offsets["lambda2"]])
        inputs = [x, theta0, dirs, lo, hi]
        self.values = program(ca.Function("values", inputs, [out], {"cse": True}))
        slopes = ca.densify(ca.jacobian(out, x))
        self.slopes = program(ca.Function("slopes", inputs, [slopes], {"cse": True}))
        self.curvature = program(ca.Function("curvature", inputs, [ca.densify(ca.jacobian(
            slopes, x))], {"cse": True})) if self.second_order else None
        n, k = structure.n, offsets["k"]
        self.disk, self.delay_floor, self.gains = disk, delay, {"Kp": list(range(k, k + n)),
                                       "Ki": list(range(k + n, k + 2 * n))}
        self.variants, self.checks = margin_checks(self.gains, disk, delay)
        self.data = [self._data(v) for v in self.variants]
        self._memo: dict[str, Any] = {}

    unstable = "zeros in Re s >= 0"  # what a nonzero winding counts
    second_order = False  # also the program of the slopes' slopes (``curvature``)

    def _outputs(self, theta: ca.SX, structure: layout.Structure) -> tuple[ca.SX, list]:
        """What the cell program computes from θ, and the exponents: Δ Π P_j's coefficients."""
        coefficients, exponents = delta_coefficients(structure)
        return coefficients(theta), exponents

    def prepared(self, box: list[list[float]]) -> Any:
        """The parameter cell's data for its frequency cells, kept for the cells used last
        (the cover revisits a cell for each of its frequency intervals, and a halved cell
        after its halves)."""
        key = json.dumps(box)
        found = self._memo.pop(key, None)
        if found is None:
            if len(self._memo) >= MEMO:
                self._memo.pop(next(iter(self._memo)))
            found = self._prepare(box)
        self._memo[key] = found
        return found

    def _prepare(self, box: list[list[float]]) -> tuple[list[Terms], list]:
        """The variants' terms and each margin test's combinations of them."""
        variants = [self.terms(box, v) for v in range(len(self.variants))]
        return variants, [(check, [combine(variants, mix) for mix in check["polynomial"]])
                          for check in self.checks]

    def spine(self, point: list[list[float]]) -> tuple[list[dict], int | None, dict | None]:
        """The frequency cells at one point, its zero count, or the cell that fails."""
        return spine(self, point)

    def start(self, box: list[list[float]]) -> tuple[list[dict], list[float]] | None:
        """A parameter cell's tail cells and the first frequency cells' edges between
        them, or None where a tail bound fails (of Δ or of a margin test)."""
        found = _tails(self, box)
        return None if found is None else found[:2]

    def cell(self, box: list[list[float]], a: float, b: float) -> tuple[dict | None,
                                                                       int | None, str]:
        """The cell box x [a, b] if Δ and every margin test exclude 0 there, else None, the
        coordinate to halve (None: the frequency interval) and why."""
        variants, tests = self.prepared(box)
        t = variants[0]
        enclosure = self.value(t, a, b)
        if enclosure.contains(0):
            why = "Δ may vanish"
        elif not all(holds(self.flint, check, [[self.value(f, a, b)] for f in fs],
                           [self.acb(1)], b) for check, fs in tests):
            why = "a margin test fails"
        else:
            return {"box": box, "kind": "mid", "omega": [a, b],
                    "enclosure": rectangle(enclosure)}, None, ""
        # halve the coordinate whose term alone exceeds |Δ|, or once the frequency interval
        # is too short to matter, the largest term's
        share = self.widening(t, a, b)
        size = float(abs(self.value(t, math.sqrt(a * b), math.sqrt(a * b))).mid())
        i = self.widest(box, share) if share else None
        if i is not None and (not share[i] <= size or (b / a < 1 + 1e-3 and share[i] > 0)):
            return None, i, why
        return None, None, why

    def cells(self, box: list[list[float]], omegas: list) -> list[tuple[dict | None, int | None,
                                                                     str]]:
        """:meth:`cell` for each frequency interval of ``omegas``."""
        return [self.cell(box, a, b) for a, b in omegas]

    def widest(self, box: list[list[float]], shares: list[float]) -> int:
        """The coordinate to halve: the largest share, one that is not a number (no ball,
        as where the inverse kinematics fails over a long arc) the largest of all, ties to
        the relatively widest."""
        def key(k: int) -> tuple[float, float]:
            return (math.inf if math.isnan(shares[k]) else shares[k],
                    (box[k][1] - box[k][0]) / (self.span[k][1] - self.span[k][0]))
        return max(range(len(box)), key=key)

    def statement(self) -> str:
        """What a proof establishes about the loop."""
        return ("continuous frozen-pose linearisation has no zero of Δ in Re s >= 0 "
                "(principal sheet)")

    def _data(self, variant: list) -> list:
        """The programs' parameter inputs with a variant's θ entries scaled (the voltage
        gains of channels opened, f = 0, or negated, f = -1)."""
        theta, dirs = self.theta.copy(), [np.asarray(r["direction"]) for r in self.ranges]
        for index, factor in variant:
            theta[index] *= factor
            for d in dirs:
                d[index] *= factor
        return [[self.arb(v) for v in theta], [self.arb(v) for d in dirs for v in d],
                [self.arb(r["lo"]) for r in self.ranges],
                [self.arb(r["hi"]) for r in self.ranges]]

    def _check_affine(self, scenario: Scenario, box: Box, pose: np.ndarray) -> None:
        """θ must be affine in the box's keys: the centre equals the affine map's value."""
        mid = [(r.lo + r.hi) / 2 for r in box.ranges]
        theta = linear_loop(scenario.updated(box.assignments(mid)), pose).theta
        guess = self.theta + sum(0.5 * np.asarray(r["direction"]) for r in self.ranges)
        if np.max(np.abs(theta - guess) / (1e-300 + np.abs(theta) + np.abs(guess))) > 1e-12:
            raise InputError("the box", box.ranges[0].label, "ranges in which the linearised "
                             "loop's parameters are affine (a proof needs that map)")

    def header(self) -> dict:
        """Everything but the cells: what the checker needs to re-evaluate them."""
        return {"format": FORMAT, "precision": PREC, "values": self.values,
                "slopes": self.slopes, "exponents": self.exponents,
                "theta": self.theta.tolist(), "ranges": self.ranges, "domain": self.span,
                "disk": self.disk, "delay": self.delay_floor, "gains": self.gains}

    # -- balls -------------------------------------------------------------------------

    def _interval(self, lo: float, hi: float):
        return self.arb(lo).union(self.arb(hi))

    def terms(self, cell: list[list[float]], variant: int = 0) -> Terms:
        """The cell's coefficients at its midpoint and over it, their slopes in x over it,
        and the exponents (the orders must not vary over the cell), of Δ or a variant."""
        arb, data = self.arb, self.data[variant]
        box = [self._interval(lo, hi) for lo, hi in cell]
        mid = [(lo + hi) / 2 for lo, hi in cell]
        point = evaluate(self.values, [[arb(v) for v in mid], *data], arb)[0]
        naive = evaluate(self.values, [box, *data], arb)[0]
        slope = evaluate(self.slopes, [box, *data], arb)[0]
        n = len(point)
        rows = [slope[i * n:(i + 1) * n] for i in range(len(cell))]
        over = [centred(p, whole, [row[k] for row in rows], box, mid)
                for k, (p, whole) in enumerate(zip(point, naive, strict=True))]
        fixed_orders(rows)
        lam = point[-2:]
        e = [a + b * lam[0] + cc * lam[1] for a, b, cc in self.exponents]
        spin = [self.acb(ek / 2).exp_pi_i() for ek in e]
        return Terms(point[:-2], over[:-2], [row[:-2] for row in rows], e, spin, box, mid)

    def value(self, t: Terms, lo: float, hi: float):
        """Δ Π P_j at the cell's midpoint for ω = lo = hi; else over [lo, hi] x the cell:
        Taylor in ω at the midpoint x_m to second order (remainder over [lo, hi]) plus the
        mean-value term of x, Δ(m) + Δ'(m) d + Δ''(W) d²/2 + Σ_i (x_i - x_m,i) ∂_i Δ(W, X),
        d = ω - m, m = √(lo hi)."""
        arb, acb = self.arb, self.acb
        if lo == hi:
            w = arb(lo)
            return sum((ck * sk * w ** ek for ck, sk, ek in zip(t.mid, t.spin, t.e,
                                                                strict=True)), acb(0))
        m = math.sqrt(lo * hi)
        w, mm = self._interval(lo, hi), arb(m)
        d = w - m
        slope = sum((ck * sk * ek * mm ** (ek - 1) for ck, sk, ek in zip(t.mid, t.spin, t.e,
                                                                         strict=True)), acb(0))
        powers = [w ** ek for ek in t.e]
        bend = sum((ck * sk * ek * (ek - 1) * pk / (w * w)
                    for ck, sk, ek, pk in zip(t.mid, t.spin, t.e, powers, strict=True)), acb(0))
        total = self.value(t, m, m) + d * slope + d * d / 2 * bend
        for row, x, xm in zip(t.slopes, t.box, t.x_mid, strict=True):
            d_x = sum((jk * sk * pk for jk, sk, pk in zip(row, t.spin, powers, strict=True)),
                      acb(0))
            total += (x - xm) * d_x
        return total

    def widening(self, t: Terms, lo: float, hi: float) -> list[float]:
        """Each coordinate's share of the enclosure's size over [lo, hi] (where to split)."""
        w = self._interval(lo, hi)
        powers = [w ** ek for ek in t.e]
        return [float(abs(sum((jk * sk * pk for jk, sk, pk in zip(row, t.spin, powers,
                                                                   strict=True)), self.acb(0))
                          ).mid()) * float((x - xm).mid() + (x - xm).rad())
                for row, x, xm in zip(t.slopes, t.box, t.x_mid, strict=True)]


@dataclass
class Terms:
    """One parameter cell's data: coefficients at the midpoint and over the cell, their
    slopes in each coordinate over the cell, exponents and j^e, the cell as balls."""

    mid: list
    over: list
    slopes: list
    e: list
    spin: list
    box: list
    x_mid: list


def margin_checks(gains: dict, disk: float | None = None,
                  delay: float | None = None) -> tuple[list, list]:
    """Variants of θ and the margin-floor tests on them.

    Both floors scale the voltages, u_j = f v_j. For one channel Δ is affine in f,
    Δ_f = Δ_0 + f (Δ - Δ_0); for all channels at once and two joints it is quadratic,
    Δ_f = P_0 + f P_1 + f² P_2 with P_0 = Δ_0 (all open), P_1 = (Δ - Δ_-1)/2 and
    P_2 = (Δ + Δ_-1)/2 - Δ_0 (Δ_-1: all negated). Each test is a polynomial that must not
    vanish on a region (:func:`holds`), each coefficient a combination
    [[weight, variant], ...] of the variants' Δ:

    - disk α, f = (2 + αδ)/(2 - αδ) over |δ| <= 1 (``"region": "disk"``, in δ):
      (2 - αδ) Δ_f = 2Δ + αδ (Δ - 2Δ_0) for a channel, and for all at once
      (2 - αδ)² Δ_f = 4Δ + 4αδ (P_2 - P_0) + α²δ² Δ_-1;
    - delay τ, f = e^(-jφ) with φ = ωθ in [0, ωτ] (``"region": "arc"``, in f): Δ_f itself.
    """
    if not disk and not delay:
        return [[]], []
    kp, ki = gains["Kp"], gains["Ki"]
    n = len(kp)
    variants = [[]] + [[[kp[j], 0.0], [ki[j], 0.0]] for j in range(n)]
    if n == 2:
        variants += [[[i, 0.0] for i in kp + ki], [[i, -1.0] for i in kp + ki]]
    opened, negated = n + 1, n + 2
    checks: list[dict] = []
    if disk:
        checks += [{"name": f"disk margin {disk} of channel {j + 1}", "region": "disk",
                    "polynomial": [[[2.0, 0]], [[disk, 0], [-2.0 * disk, j + 1]]]}
                   for j in range(n)]
        if n == 2:
            checks.append({"name": f"disk margin {disk} of all channels at once",
                           "region": "disk", "polynomial": [
                               [[4.0, 0]], [[2 * disk, 0], [2 * disk, negated],
                                            [-8 * disk, opened]], [[disk * disk, negated]]]})
    if delay:
        checks += [{"name": f"delay margin {delay} s of channel {j + 1}", "region": "arc",
                    "delay": delay, "polynomial": [[[1.0, j + 1]], [[1.0, 0], [-1.0, j + 1]]]}
                   for j in range(n)]
        if n == 2:
            checks.append({"name": f"delay margin {delay} s of all channels at once",
                           "region": "arc", "delay": delay, "polynomial": [
                               [[1.0, opened]], [[0.5, 0], [-0.5, negated]],
                               [[0.5, 0], [0.5, negated], [-1.0, opened]]]})
    return variants, checks


def holds(flint, check: dict, forms: list, weights: list, b: float | None) -> bool:
    """A margin test over a cell whose frequencies reach up to ``b`` (None: ∞), on its
    coefficients as first-order forms with ``weights`` (:func:`bound`)."""
    if check["region"] == "disk":
        return disk_free([bound(form, weights) for form in forms])
    return arc_free(flint, forms, weights,
                    None if b is None else up(flint.arb(b) * check["delay"]))


def disk_free(q: list) -> bool:
    """Q_0 + Q_1 δ (+ Q_2 δ²) ≠ 0 for every |δ| <= 1 (balls): |Q_0| > Σ_(k>0) |Q_k|, or
    for degree two (exactly, Schur–Cohn) |Q_0| > |Q_2| and
    |Q_0|² - |Q_2|² > |conj(Q_0) Q_1 - Q_2 conj(Q_1)| (the reduced polynomial has no zero
    in the disk, and by Rouché neither has Q)."""
    triangle = bool(abs(q[0]) - sum((abs(v) for v in q[1:]), 0 * abs(q[0])) > 0)
    if triangle or len(q) == 2:
        return triangle
    q0, q1, q2 = q
    reduced = q0.conjugate() * q1 - q2 * q1.conjugate()
    return bool(abs(q0) - abs(q2) > 0 and abs(q0) ** 2 - abs(q2) ** 2 - abs(reduced) > 0)


def bound(form: list, weights: list):
    """The ball Σ_i form_i weights_i of a first-order form: terms times their coordinates'
    ranges (the rest's weight is 1). Combining forms before this keeps the correlation of
    their first-order terms, which combining balls loses."""
    return sum((c * w for c, w in zip(form, weights, strict=True)), 0 * form[0])


def arc_free(flint, coefficients: list, weights: list, phi: float | None,
             depth: int = ARC_DEPTH) -> bool:
    """Σ_k P_k f^k ≠ 0 for every f = e^(-jφ), 0 <= φ <= ``phi`` (None or >= 2π: the whole
    circle), P_k first-order forms: the sub-arcs' balls of f exclude the zero, halved at
    most ``depth`` times."""
    arb, acb = flint.arb, flint.acb
    top = up(2 * arb.pi()) if phi is None else min(phi, up(2 * arb.pi()))
    stack = [(0.0, top, 0)]
    while stack:
        lo, hi, level = stack.pop()
        f = acb(0, -(arb(lo).union(arb(hi)))).exp()
        value = coefficients[-1]
        for p in reversed(coefficients[:-1]):
            value = [v * f + c for v, c in zip(value, p, strict=True)]
        if abs(bound(value, weights)) > 0:
            continue
        if level >= depth:
            return False
        stack += [(lo, (lo + hi) / 2, level + 1), ((lo + hi) / 2, hi, level + 1)]
    return True


def combine(terms: list[Terms], combination: list) -> Terms:
    """A linear combination of variants' terms (the same exponents and cell)."""
    first = terms[combination[0][1]]

    def mix(field: str, k: int | None = None):
        parts = [(w, getattr(terms[v], field) if k is None else getattr(terms[v], field)[k])
                 for w, v in combination]
        return [sum((w * p[i] for w, p in parts), 0 * parts[0][1][i])
                for i in range(len(parts[0][1]))]

    return Terms(mix("mid"), mix("over"), [mix("slopes", i) for i in range(len(first.slopes))],
                 first.e, first.spin, first.box, first.x_mid)


def _reference(scenario: Scenario) -> ca.Function:
    """t -> q(t) of the two-link analytic inverse kinematics (SX)."""
    model, traj = scenario.model, scenario.trajectory
    if model.structure != layout.Structure("planar", 2) or not isinstance(traj, Circle):
        raise InputError(scenario.source, "trajectory", "a circle for two planar links (the "
                         "path needs an inverse kinematics in closed form), or one frozen pose")
    ref = _circle_functions(traj, float(model.l[0]), float(model.l[1]), scenario.elbow)[1]
    t = ca.SX.sym("t")
    return ca.Function("q", [t], [ref(t)[0]])


def centred(centre, whole, rates: list, box: list, mid: list):
    """The mean-value form centre + Σ_e rates_e (x_e - m_e) over the cell ``box`` (balls)
    about ``mid``, within the direct enclosure ``whole`` where they meet."""
    value = centre + sum((r * (x - m) for r, x, m in zip(rates, box, mid, strict=True)),
                         0 * centre)
    return value.intersection(whole) if value.overlaps(whole) else value


def fixed_orders(rows: list) -> None:
    """The orders (the programs' last two outputs) must not vary over a cell: their slopes
    in every coordinate are zero."""
    if any(not row[k].is_zero() for row in rows for k in (-2, -1)):
        raise InputError("the box", "controller.lambda1", "fixed orders (a box over λ1 or "
                         "λ2 is not supported by the proof)")


def frequency_edges(lo: float, hi: float) -> list[float]:
    """The first frequency cells' edges: PER_DECADE per decade from lo to hi, ends exact."""
    edges = np.geomspace(lo, hi, max(2, round(PER_DECADE * math.log10(hi / lo)) + 1))
    edges[0], edges[-1] = lo, hi
    return [float(w) for w in edges]


def down(x) -> float:
    """A float <= every point of the ball x."""
    lo = x.lower()
    return math.nextafter(float(lo.mid()) - float(lo.rad()) * (1 + 2**-50), -math.inf)


def up(x) -> float:
    """A float >= every point of the ball x."""
    hi = x.upper()
    return math.nextafter(float(hi.mid()) + float(hi.rad()) * (1 + 2**-50), math.inf)


def rectangle(z) -> list[list[float]]:
    """An acb ball as [[re lo, re hi], [im lo, im hi]], outward, padded (:data:`PAD`)."""
    out = []
    for part in (z.real, z.imag):
        lo, hi = down(part), up(part)
        pad = PAD * max(abs(lo), abs(hi))
        out.append([lo - pad, hi + pad])
    return out


def arg_in(arb, z):
    """arg z for a ball known to lie in Re > 0: clipped to [-π/2, π/2]."""
    half = arb.pi() / 2
    return z.arg().intersection(arb(0).union(half).union(-half))


def _tails(pr: Prover, box: list[list[float]]) -> tuple[list[dict], list[float], int,
                                                     int] | None:
    """The tail cells [0, ω_lo] and [ω_hi, ∞) of a parameter cell (Δ and every margin
    test bounded there), the first edges between them, the constant and the leading
    term's index; None where no tail bound holds."""
    arb, acb = pr.arb, pr.acb
    variants, tests = pr.prepared(box)
    c, e = variants[0].over, variants[0].e
    zero = pr.exponents.index([0, 0, 0]) if [0, 0, 0] in pr.exponents else None
    lead = max(range(len(e)), key=lambda k: float(e[k].mid()))
    if zero is None or c[zero].contains(0) or not all(
            k == lead or (e[lead] - e[k]) > 0 for k in range(len(e))):
        return None

    def tail(limit, end: int, w: float, top: bool) -> bool:
        return limit(pr, c, e, end, w)[0] and all(
            holds(pr.flint, check, [[v] for v in _tail_values(pr, fs, end, lead, w, top,
                                                              c[lead])],
                  [acb(1)], None if top else w) for check, fs in tests)

    w_lo = next((10.0**-k for k in range(1, 16) if tail(_low, zero, 10.0**-k, False)), None)
    w_hi = next((10.0**k for k in range(1, 16) if tail(_high, lead, 10.0**k, True)), None)
    if w_lo is None or w_hi is None:
        return None
    low, high = _low(pr, c, e, zero, w_lo)[1], _high(pr, c, e, lead, w_hi)[1]
    cells = [{"box": box, "kind": "low", "omega": [0.0, w_lo], "enclosure": rectangle(
                 acb(c[zero]) + acb(arb(0, up(low)), arb(0, up(low))))},
             {"box": box, "kind": "high", "omega": [w_hi, None], "enclosure": rectangle(
                 acb(1 + arb(0, up(high)), arb(0, up(high))))}]
    return cells, frequency_edges(w_lo, w_hi), zero, lead


def spine(pr: Prover, point: list[list[float]]) -> tuple[list[dict], int | None, dict | None]:
    """The zero count at ``point`` (every coordinate's width zero): its tails and
    frequency cells whose enclosures lie in half-planes through 0, halved until they do."""
    arb, acb = pr.arb, pr.acb
    found = _tails(pr, point)
    if found is None:
        return [], None, {"box": point, "omega": [0.0, None],
                          "why": "a tail bound fails (of Δ or of a margin test)"}
    (low, high), edges, zero, lead = found
    t = pr.prepared(point)[0][0]
    out, w_lo, w_hi = [low], edges[0], edges[-1]
    values = {w_lo: pr.value(t, w_lo, w_lo)}
    winding = arg_in(arb, values[w_lo] * (1 if t.over[zero] > 0 else -1))
    stack = [(a, b, 0) for a, b in itertools.pairwise(edges)][::-1]
    while stack:
        a, b, depth = stack.pop()
        enclosure, va = pr.value(t, a, b), values[a]
        r = acb(float(va.real.mid()), -float(va.imag.mid()))
        if (enclosure * r).real > 0:
            vb = values.setdefault(b, pr.value(t, b, b))
            winding += arg_in(arb, vb * r) - arg_in(arb, va * r)
            out.append({"box": point, "kind": "mid", "omega": [a, b],
                        "enclosure": rectangle(enclosure)})
            continue
        mid = math.sqrt(a * b)
        if depth >= OMEGA_DEPTH or not a < mid < b:
            return out, None, {"box": point, "omega": [a, b], "why": "Δ may vanish"}
        values[mid] = pr.value(t, mid, mid)
        stack += [(mid, b, depth + 1), (a, mid, depth + 1)]
    out.append(high)
    winding -= arg_in(arb, values[w_hi] / (t.mid[lead] * t.spin[lead]))
    zeros = (t.e[lead] / 2 - winding / arb.pi()).unique_fmpz()
    if zeros is None:
        return out, None, {"box": point, "omega": [0.0, None], "why": "winding undetermined"}
    return out, int(zeros), None


def _tail_values(pr: Prover, fs: list, end: int, lead: int, w: float, top: bool,
                 scale) -> list:
    """Enclosures of the combinations F on [0, w] (``end`` the constant term) or, over
    c_L (jω)^(e_L) (``scale`` = c_L), on [w, ∞) (``end`` the leading one):
    g_end ± Σ_(k≠end) |g_k| w^(e_k - e_end)."""
    arb, acb = pr.arb, pr.acb
    out = []
    for f in fs:
        g, e = f.over, f.e
        base = e[lead] if top else 0
        spread = up(sum((abs(g[k]) * arb(w) ** (e[k] - base) for k in range(len(g))
                         if k != end), arb(0)) / (abs(scale) if top else 1))
        out.append(acb(g[end] / scale if top else g[end]) + acb(arb(0, spread), arb(0, spread)))
    return out


def _low(pr: Prover, c: list, e: list, zero: int, w: float) -> tuple[bool, Any]:
    """|Δ - c_0| <= R < |c_0| on [0, w] (every other exponent positive, w < 1)."""
    radius = pr.arb(0)
    for k, (ck, ek) in enumerate(zip(c, e, strict=True)):
        if k != zero:
            if not ek > 0:
                return False, radius
            radius += abs(ck) * pr.arb(w) ** ek
    return bool(abs(c[zero]) - radius > 0), radius


def _high(pr: Prover, c: list, e: list, lead: int, w: float) -> tuple[bool, Any]:
    """|Δ / (c_L (jω)^(e_L)) - 1| <= R < 1 on [w, ∞) (w > 1)."""
    radius = pr.arb(0)
    for k, (ck, ek) in enumerate(zip(c, e, strict=True)):
        if k != lead:
            radius += abs(ck / c[lead]) * pr.arb(w) ** (ek - e[lead])
    return bool(1 - radius > 0), radius


def prove(pr: Prover, depth_limit: int = CELL_DEPTH,
          report: Callable[[float], None] | None = None, workers: int = 1) -> Outcome:
    """The zero count at the domain's centre, then the cover of the domain x ω by cells
    that exclude 0 (module docstring), halving each undecided cell in ω (at most
    :data:`OMEGA_DEPTH` times) or in a coordinate (at most ``depth_limit`` times);
    ``report`` gets each proved cell's share of the domain. With ``workers`` > 1 the
    domain is first cut into parts (halving the relatively widest coordinate) covered by
    that many local processes."""
    point = [[(lo + hi) / 2] * 2 for lo, hi in pr.span]
    spine, zeros, failure = pr.spine(point)
    if failure is None and zeros:
        failure = {"box": point, "omega": [0.0, None], "why": f"{zeros} {pr.unstable}"}
    if failure is not None:
        return Outcome(False, [], 0, failure, spine)
    parts = [([list(s) for s in pr.span], 0, 1.0)]
    forks = multiprocessing.get_start_method() == "fork"  # workers inherit the prover
    while forks and workers > 1 and pr.span and len(parts) < PARTS * workers:
        box, depth, share = parts.pop(0)
        parts += [(half, depth + 1, share / 2)
                  for half in _halves(box, pr.widest(box, [math.nan] * len(box)))]
    parts.sort(key=lambda part: part[0])  # in the domain's order
    if len(parts) == 1:
        found = [_cover(pr, *parts[0], depth_limit, report)]
    else:
        found = _cover_parts(pr, parts, depth_limit, report, workers)
    cells = [cell for part, _ in found for cell in part]
    failures = [why for _, why in found if why is not None]
    failure = next((why for why in failures if why != STOPPED), failures[0]) \
        if failures else None  # the first that is not a stopped part's
    return Outcome(failure is None, cells, len({json.dumps(c["box"]) for c in cells}),
                   failure, spine)


STOPPED = {"box": [], "omega": [0.0, None], "why": "stopped: another part failed"}


def _cover(pr: Prover, box: list, depth: int, share: float, depth_limit: int,
           report: Callable[[float], None] | None,
           stop: Any = None) -> tuple[list[dict], dict | None]:
    """The cells of :func:`prove` over one part of the domain, or the first that fails
    (:data:`STOPPED` once ``stop``, an event, is set)."""
    # (parameter cell, its halvings, its share of the domain, its frequency intervals with
    # their halvings in ω and shares: None before its first ones), halved only where
    # undecided; a parameter cell's intervals are tested together (Prover.cells)
    todo: list[tuple[list, int, float, list | None]] = [(box, depth, share, None)]
    cells: list[dict] = []
    while todo:
        if stop is not None and stop.is_set():
            return cells, STOPPED
        box, depth, share, omegas = todo.pop()
        if omegas is None:
            found = pr.start(box)
            if found is None:
                failure = {"box": box, "omega": [0.0, None],
                           "why": "a tail bound fails (of Δ or of a margin test)"}
                if depth >= depth_limit or not box:
                    return cells, failure
                todo += [(half, depth + 1, share / 2, None) for half in
                         _halves(box, pr.widest(box, [math.nan] * len(box)))[::-1]]
                continue
            tails, edges = found
            cells += tails
            parts = list(itertools.pairwise(edges))
            omegas = [(list(w), 0, share / len(parts)) for w in parts]
        again, halves = [], {}  # ω halves of each undecided interval, coordinate halves
        for (w, level, part), (cell, i, why) in zip(
                omegas, pr.cells(box, [w for w, _, _ in omegas]), strict=True):
            if cell is not None:
                cells.append(cell)
                if report:
                    report(part)
                continue
            a, b = w
            mid = math.sqrt(a * b) if a > 0 else b / 10
            if i is None and level < OMEGA_DEPTH and a < mid < b:
                again += [([a, mid], level + 1, part / 2), ([mid, b], level + 1, part / 2)]
            elif depth >= depth_limit or not box or i is None:
                return cells, {"box": box, "omega": w, "why": why}
            else:
                halves.setdefault(i, []).append((w, level, part / 2))
        for i, ws in halves.items():
            todo += [(half, depth + 1, 0.0, ws) for half in _halves(box, i)[::-1]]
        # the same cell next, its data at hand, at most BATCH intervals at a time (an
        # undecided band meets its depth limit without all its neighbours' halvings)
        todo += [(box, depth, share, again[k:k + BATCH])
                 for k in range(0, len(again), BATCH)][::-1]
    return cells, None


def _halves(box: list, i: int) -> list[list]:
    """The lower and the upper half of ``box`` in coordinate ``i``."""
    lo, hi = box[i]
    return [[*box[:i], part, *box[i + 1:]] for part in ([lo, (lo + hi) / 2], [(lo + hi) / 2, hi])]


_FORKED: list = []  # the prover and the stop event that forked workers inherit


def _cover_chunk(depth_limit: int, parts: list) -> list:
    """:func:`_cover` of each part in a forked worker, with the share it proved; a part
    that fails stops the others."""
    pr, stop = _FORKED
    out = []
    for box, depth, share in parts:
        shares: list[float] = []
        cells, failure = _cover(pr, box, depth, share, depth_limit, shares.append, stop)
        if failure is not None:
            stop.set()
        out.append((cells, failure, sum(shares)))
    return out


def _cover_parts(pr: Prover, parts: list, depth_limit: int,
                 report: Callable[[float], None] | None, workers: int) -> list:
    """:func:`_cover` of each part on local worker processes (forked: they inherit the
    prover); ``report`` gets each part's proved share as it arrives."""
    _FORKED[:] = [pr, multiprocessing.get_context("fork").Event()]

    def arrived(_, results: list) -> None:
        for *_, share in results:
            report(share)

    found = map_chunks(_cover_chunk, depth_limit, parts, scheduler="", workers=workers,
                       chunk=1, progress=False, on_chunk=arrived if report else None)
    return [(cells, failure) for cells, failure, _ in found]


def certificate(pr: Prover, outcome: Outcome, claim: dict) -> dict:
    """The file :mod:`fracjoint.prove.check` reads: the header, the claim and the cells."""
    return {**pr.header(), "claim": claim, "proved": outcome.proved,
            "failure": outcome.failure, "spine": outcome.spine, "cells": outcome.cells}


def certify(prover: Prover, scenario: Scenario, box: Box | None,
            pose: np.ndarray | None = None, report: Callable[[float], None] | None = None,
            workers: int = 1) -> tuple[Outcome, dict]:
    """Run ``prover`` (:class:`Prover`, or the digital loop's
    :class:`~fracjoint.sim.analysis.rigorous_digital.DigitalProver`) over ``box`` x the whole
    trajectory (or at ``pose``): the outcome and the contents of ``certificate.json``
    (``report``, ``workers``: as in :func:`prove`)."""
    outcome = prove(prover, report=report, workers=workers)
    claim = {"statement": f"the {prover.statement()} for every parameter of the "
             "domain and every ω", "scenario": str(scenario.source),
             "box": box.to_json() if box else [],
             "pose": "the whole trajectory" if pose is None else np.asarray(pose).tolist(),
             "floors": [check["name"] for check in prover.checks]}
    return outcome, certificate(prover, outcome, claim)
