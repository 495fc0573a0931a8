"""A proof of stability of the frozen-pose linearisation, in complex ball arithmetic.

The loop of :func:`fracjoint.sim.analysis.margins.coupled_loop` about the pose, with θ''
read from the plant state, continuous or as the digital controller runs it (the state
sampled every h, the voltage held, applied d samples late, the operators full-memory
Grünwald–Letnikov), has a characteristic function Φ = det M, M = Σ_k c_k C_k affine in
seven coefficients c_k, polynomials in three frequency variables:

- digital: q = (1 - e^{-jωh})/h, a = q^λ1, b = q^λ2 from ω = 0 to π/h; the state rows
  [A_d q - (A_d - I)/h, (1 - hq)^(d+1) B_d/h], the controller rows
  [(Kp_j b + Ki_j)(M0_j a + M1_j), a b e_j]; Φ has the zeros of the closed loop for |z| > 1;
- continuous: σ = 1/(1 + s), α = 1/(1 + s^λ1), β = 1/(1 + s^λ2), s = jω from ω = 0 to ∞:
  the rows above with s for q, divided by 1 + s and (1 + s^λ1)(1 + s^λ2), so that M is
  bounded and tends to a matrix of determinant 1 as ω -> ∞; Φ has the zeros of the
  closed loop in Re s >= 0 (principal sheet).

The matrices C_k come from one CasADi program of the cell coordinate x (the box's keys,
θ affine in them, then the time on the path: the pose of the two-link inverse kinematics),
written out as data (:mod:`.balls`) and evaluated, with its derivatives in x, on
python-flint balls by the checker's own runner. The proof has two parts (:func:`prove`):

- **the count at one point**, the domain's centre (the *spine*): frequency cells whose
  enclosures of Φ lie in open half-planes through 0; their argument increments give
  Z = -Δarg Φ/π, which must be 0;
- **zero exclusion everywhere**: the domain x the frequencies is cut into cells (parameter
  cell x frequency interval, halved where undecided, in whichever coordinate matters most)
  on each of which the enclosure of det(G M) excludes 0, and so does every margin floor's
  polynomial.

Φ is continuous and nowhere zero on the connected domain x the frequencies, so Z is the
centre's everywhere. The enclosure is the checker's own (:func:`fracjoint.prove.loop.
enclosure`: the mean value over the cell to second order with a Hadamard bound on the
rest, the 12 x 12 algebra in verified midpoint-radius floats), so what the prover accepts,
:mod:`fracjoint.prove.check` recomputes to the bit on the same machine from the file alone.

Proved: the frozen-pose linearisation, for every parameter of the box and every pose on
the path (or at one pose), every ω; with disk- and delay-margin floors, their tests on the
loop's complementary sensitivity broken at the voltages (:func:`fracjoint.prove.loop.
transfer`) too. Not proved: the time-varying nonlinear loop (see the robust-design
guide, docs/robust.md).

It imports python-flint (the ``[prove]`` extra) and the checker at once: its callers
(:mod:`fracjoint.sim.studies.proof`) import it after ``require`` has found them.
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
from flint import acb, arb, ctx

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError
from fracjoint.derive.kinematics import Circle, _circle_functions
from fracjoint.derive.operators import FilterOperator, GLOperator
from fracjoint.prove.balls import up
from fracjoint.prove.check import FORMAT, half, judge, phi
from fracjoint.prove.loop import Model, terms

from ..core.batch import map_chunks
from ..core.closed_loop import operators
from ..core.scenario import Scenario
from .balls import program
from .margins import loop_matrices
from .stability import linear_loop
from .uncertainty import Box

PREC = 80  # bits of the balls
PAD = 2.0**-24  # relative padding of the stored enclosures (the checker recomputes its own)
PER_DECADE = 4  # first frequency cells per decade
W_FIRST = 1e-3  # rad/s: the first frequency cell is [0, W_FIRST]
W_TOP = 1e8  # rad/s: the continuous loop's last cell is [W_TOP, ∞]
OMEGA_DEPTH = 40  # a frequency cell is halved at most this often
CELL_DEPTH = 22  # a parameter cell is halved at most this often
MEMO = 256  # parameter cells whose data is kept
PARTS = 64  # parts of the domain per worker process (enough to balance them)
BATCH = 64  # frequency intervals tested together: entries of the stack until they hold as
# many; an entry holds at most as many of one parameter cell's
OMEGA_FIRST = 3  # a coordinate is halved where its width's share exceeds this many times the
# frequency interval's, or 1 (a parameter cell's terms cost about 70 frequency tests)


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
    One program maps (x, θ_0, directions, lo, hi) to the blocks of the C_k, with
    θ = θ_0 + Σ_r (x_r - lo_r)/(hi_r - lo_r) d_r and the pose q(t) of the inverse
    kinematics; the checker differentiates it in x itself.
    """

    def __init__(self, scenario: Scenario, box: Box | None, path: bool = True,
                 pose: np.ndarray | None = None, disk: float | None = None,
                 delay: float | None = None, digital: bool = False):
        ctx.prec = PREC
        if digital:
            _check_loop(scenario)
        self.h = float(scenario.dt) if digital else None
        self.delay = int(scenario.delay_steps) if digital else 0
        self.end = up(arb.pi() / self.h) if digital else None
        structure = scenario.model.structure
        lay = layout.loop_params(structure)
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
            self._check_box(scenario, box, start, lay)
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
            q, at = _reference(scenario)(x[m - 1]), lay.slice("q")
            theta = ca.vertcat(theta[:at.start], q, theta[at.stop:])
        self.values = program(ca.Function("values", [x, theta0, dirs, lo, hi],
                                          [self._outputs(theta, structure)], {"cse": True}))
        n = structure.n
        self.shape = [layout.state(n).size, n]
        self.orders = [float(self.theta[lay.slice(b).start]) for b in ("lambda1", "lambda2")]
        self.disk, self.delay_floor = disk, delay
        self.floors = [f"{name} of channel {j + 1}" for name in _floor_names(disk, delay)
                       for j in range(n)] + [f"{name} of all channels at once" for name in
                                             _floor_names(disk, delay) if n == 2]
        self.model = Model(self.header())  # the checker's view of the certificate
        self._memo: dict[str, Any] = {}

    @property
    def unstable(self) -> str:
        """What a nonzero count counts."""
        return "closed-loop modes with |z| >= 1" if self.h else "zeros in Re s >= 0"

    def _outputs(self, theta: ca.SX, structure: layout.Structure) -> ca.SX:
        """The blocks of the C_k, row by row (:func:`fracjoint.prove.loop.blocks`)."""
        A, B, M0, M1, _ = loop_matrices(structure, True)(theta)
        k = layout.controller_params(structure.n).split(
            layout.loop_params(structure).split(theta)["k"])
        kp, ki = ca.diag(k["Kp"]), ca.diag(k["Ki"])
        eye = ca.SX.eye(A.shape[0])
        state = [ca.horzcat(A, B) * self.h] if self.h else [eye, -(eye + A), B]
        return ca.densify(ca.vertcat(*(ca.vec(m.T) for m in (*state, kp @ M0, ki @ M0,
                                                               kp @ M1, ki @ M1))))

    def statement(self) -> str:
        """What a proof establishes about the loop."""
        if self.h:
            return (f"digital frozen-pose linearisation (dt = {self.h} s, zero-order hold, "
                    f"{self.delay} sample(s) of delay) has no closed-loop mode with |z| >= 1")
        return ("continuous frozen-pose linearisation has no closed-loop zero in Re s >= 0 "
                "(principal sheet)")

    def header(self) -> dict:
        """Everything but the cells: what the checker needs to re-evaluate them."""
        return {"format": FORMAT, "precision": PREC, "values": self.values,
                "theta": self.theta.tolist(), "ranges": self.ranges, "domain": self.span,
                "disk": self.disk, "delay": self.delay_floor, "dt": self.h,
                "delay_steps": self.delay, "orders": self.orders, "shape": self.shape,
                "end": self.end}

    def prepared(self, box: list[list[float]]) -> dict:
        """The terms of a parameter cell, kept for the cells used last (the cover
        revisits a cell for each of its frequency intervals, and a halved cell after its
        halves)."""
        key = json.dumps(box)
        found = self._memo.pop(key, None)
        if found is None:
            if len(self._memo) >= MEMO:
                self._memo.pop(next(iter(self._memo)))
            found = terms(self.model, box)
        self._memo[key] = found
        return found

    def edges(self) -> list[float | None]:
        """The first frequency cells' edges, from 0 to π/h or to ∞ (None)."""
        if self.h:
            return [0.0, *frequency_edges(W_FIRST, self.end)]
        return [0.0, *frequency_edges(W_FIRST, W_TOP), None]

    def spine(self, point: list[list[float]]) -> tuple[list[dict], int | None, dict | None]:
        """Frequency cells at one point whose enclosures of Φ lie in half-planes through 0,
        halved until they do, and its count of unstable modes."""
        t = self.prepared(point)
        stack = [(a, b, 0) for a, b in itertools.pairwise(self.edges())][::-1]
        values = {0.0: phi(self.model, t, 0.0)}
        winding, out = arb(0), []
        while stack:
            a, b, depth = stack.pop()
            va = values[a]
            r = acb(float(va.real.mid()), -float(va.imag.mid()))
            value, why, _ = judge(self.model, [(t, [(a, b)])], False, r)[0]
            if why is None:
                if b not in values:
                    values[b] = phi(self.model, t, arb.pi() / self.h if self.h and b == self.end
                                    else b)
                vb = values[b]
                winding += half(vb * r) - half(va * r)
                out.append({"box": point, "omega": [a, b], "enclosure": rectangle(value)})
                continue
            mid = split(a, b)
            if depth >= OMEGA_DEPTH or mid is None:
                return out, None, {"box": point, "omega": [a, b], "why": "Φ may vanish"}
            values[mid] = phi(self.model, t, mid)
            stack += [(mid, b, depth + 1), (a, mid, depth + 1)]
        zeros = (-winding / arb.pi()).unique_fmpz()
        if zeros is None:
            return out, None, {"box": point, "omega": [0.0, self.end],
                               "why": "winding undetermined"}
        return out, int(zeros), None

    def cells(self, groups: list[tuple[list, list]]) -> list[tuple[dict | None, int | None,
                                                                    str]]:
        """For each parameter cell and each [a, b] of its intervals (``groups``: pairs of
        them, tested at once), the cell box x [a, b] if N and every margin test exclude 0
        there, else None, the coordinate to halve (None: the frequency interval) and why."""
        out = []
        found = judge(self.model, [(self.prepared(box), omegas) for box, omegas in groups])
        for box, (a, b), (value, why, got) in zip([box for box, w in groups for _ in w], [
                w for _, omegas in groups for w in omegas], found, strict=True):
            if why is None:
                out.append(({"box": box, "omega": [a, b], "enclosure": rectangle(value)},
                            None, ""))
                continue
            # halve the coordinate whose share outweighs OMEGA_FIRST times the frequency
            # interval's (or is large alone)
            shares = got["margin shares" if why == "a margin test fails" else "shares"]
            i = self.widest(box, shares[:len(box)]) if box else None
            halve = i is not None and not shares[i] <= min(1, OMEGA_FIRST * sum(
                shares[len(box):]))
            out.append((None, i if halve else None, why))
        return out

    def widest(self, box: list[list[float]], shares: list[float]) -> int:
        """The coordinate to halve: the largest share, one that is not a number (no ball,
        as where the inverse kinematics fails over a long arc) the largest of all, ties to
        the relatively widest."""
        def key(k: int) -> tuple[float, float]:
            return (math.inf if math.isnan(shares[k]) else shares[k],
                    (box[k][1] - box[k][0]) / (self.span[k][1] - self.span[k][0]))
        return max(range(len(box)), key=key)

    def _check_box(self, scenario: Scenario, box: Box, pose: np.ndarray,
                   lay: layout.Layout) -> None:
        """θ must be affine in the box's keys (the centre equals the affine map's value),
        and the orders fixed."""
        mid = [(r.lo + r.hi) / 2 for r in box.ranges]
        theta = linear_loop(scenario.updated(box.assignments(mid)), pose).theta
        guess = self.theta + sum(0.5 * np.asarray(r["direction"]) for r in self.ranges)
        if np.max(np.abs(theta - guess) / (1e-300 + np.abs(theta) + np.abs(guess))) > 1e-12:
            raise InputError("the box", box.ranges[0].label, "ranges in which the linearised "
                             "loop's parameters are affine (a proof needs that map)")
        for r in self.ranges:
            if any(r["direction"][lay.slice(b).start] for b in ("lambda1", "lambda2")):
                raise InputError("the box", r["label"], "fixed orders (a box over λ1 or "
                                 "λ2 is not supported by the proof)")


def _floor_names(disk: float | None, delay: float | None) -> list[str]:
    return [f"disk margin {disk}"] * bool(disk) + [f"delay margin {delay} s"] * bool(delay)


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


def split(a: float, b: float | None) -> float | None:
    """Where a frequency interval is halved (None: it cannot be)."""
    mid = 10 * a if b is None else math.sqrt(a * b) if a > 0 else b / 10
    return mid if a < mid and (b is None or mid < b) else None


def _reference(scenario: Scenario) -> ca.Function:
    """t -> q(t) of the two-link analytic inverse kinematics (SX)."""
    model, traj = scenario.model, scenario.trajectory
    if model.structure != layout.Structure("planar", 2) or not isinstance(traj, Circle):
        raise InputError(scenario.source, "trajectory", "a circle for two planar links (the "
                         "path needs an inverse kinematics in closed form), or one frozen pose")
    ref = _circle_functions(traj, float(model.l[0]), float(model.l[1]), scenario.elbow)[1]
    t = ca.SX.sym("t")
    return ca.Function("q", [t], [ref(t)[0]])


def frequency_edges(lo: float, hi: float) -> list[float]:
    """The first frequency cells' edges: PER_DECADE per decade from lo to hi, ends exact."""
    edges = np.geomspace(lo, hi, max(2, round(PER_DECADE * math.log10(hi / lo)) + 1))
    edges[0], edges[-1] = lo, hi
    return [float(w) for w in edges]


def down(x) -> float:
    """A float <= every point of the ball x."""
    lo = x.lower()
    return math.nextafter(float(lo.mid()) - float(lo.rad()) * (1 + 2**-50), -math.inf)


def rectangle(z) -> list[list[float]]:
    """An acb ball as [[re lo, re hi], [im lo, im hi]], outward, padded (:data:`PAD`)."""
    out = []
    for part in (z.real, z.imag):
        lo, hi = down(part), up(part)
        pad = PAD * max(abs(lo), abs(hi))
        out.append([lo - pad, hi + pad])
    return out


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
        failure = {"box": point, "omega": [0.0, pr.end], "why": f"{zeros} {pr.unstable}"}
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
    # undecided; the entries on top are tested together, BATCH intervals or more (Prover.cells)
    todo: list[tuple[list, int, float, list | None]] = [(box, depth, share, None)]
    cells: list[dict] = []
    while todo:
        if stop is not None and stop.is_set():
            return cells, STOPPED
        batch, size = [], 0
        while todo and size < BATCH:
            box, depth, share, omegas = todo.pop()
            if omegas is None:
                parts = list(itertools.pairwise(pr.edges()))
                omegas = [(list(w), 0, share / len(parts)) for w in parts]
            batch.append((box, depth, omegas))
            size += len(omegas)
        found = iter(pr.cells([(box, [w for w, _, _ in omegas]) for box, _, omegas in batch]))
        later: list[list] = []  # each entry's next ones, the first entry's on top
        for box, depth, omegas in batch:
            again, halves = [], {}  # ω halves of each undecided interval, coordinate halves
            for (w, level, part), (cell, i, why) in zip(
                    omegas, itertools.islice(found, len(omegas)), strict=True):
                if cell is not None:
                    cells.append(cell)
                    if report:
                        report(part)
                    continue
                a, b = w
                mid = split(a, b)
                if i is None and level < OMEGA_DEPTH and mid is not None:
                    again += [([a, mid], level + 1, part / 2), ([mid, b], level + 1, part / 2)]
                elif depth >= depth_limit or not box or i is None:
                    return cells, {"box": box, "omega": w, "why": why}
                else:
                    halves.setdefault(i, []).append((w, level, part / 2))
            later.append([(half, depth + 1, 0.0, ws) for i, ws in halves.items()
                          for half in _halves(box, i)[::-1]])
            # the same cell next, its data at hand, at most BATCH intervals at a time (an
            # undecided band meets its depth limit without all its neighbours' halvings)
            later[-1] += [(box, depth, 0.0, again[k:k + BATCH])
                          for k in range(0, len(again), BATCH)][::-1]
        todo += [entry for entries in later[::-1] for entry in entries]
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
    """Run ``prover`` over ``box`` x the whole trajectory (or at ``pose``): the outcome and
    the contents of ``certificate.json`` (``report``, ``workers``: as in :func:`prove`)."""
    outcome = prove(prover, report=report, workers=workers)
    claim = {"statement": f"the {prover.statement()} for every parameter of the "
             "domain and every ω", "scenario": str(scenario.source),
             "box": box.to_json() if box else [],
             "pose": "the whole trajectory" if pose is None else np.asarray(pose).tolist(),
             "floors": prover.floors}
    return outcome, certificate(prover, outcome, claim)
