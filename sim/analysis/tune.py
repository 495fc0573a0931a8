"""Robust design: gains and orders that track well over an uncertainty set, with the coupled
loop's margins at their floors everywhere in it.

The problem, for one controller (fractional or integer) over a :class:`~.uncertainty.Box`
of scenario keys and frozen poses along the trajectory:

    minimise    τ
    subject to  J_i(z) <= τ                                    for every sample point i
                every floor of the coupled margins holds         every pose and point
                bounds on z

z holds the free gains (as logarithms, so they stay positive and are scaled alike) and, for
the fractional controller, the free orders λ1, λ2 in [0.05, 1] (λ1 = λ2 = 1 is the integer
law, so the fractional family contains the integer controller). J_i is the p-mean
(p = 48) of the joint-error norm over the whole run, a smooth stand-in for e_max, from the
nonlinear closed loop simulated as one CasADi Function (``mapaccum``) with a finite-state
operator (Oustaloup's filter with coefficients that are expressions of λ, or the exact
integrator) and the scenario's computation delay. CasADi generates C for J and its Jacobian
(algorithmic differentiation), so those gradients are exact and fast. The margins are the
coupled loop's broken at the motor voltages (:mod:`.margins`), of the digital loop as it
runs unless the problem says continuous; each trust-region round linearises the floors'
slack of the nearly active loops by forward differences, and keeps a step only where the
exact check passes. IPOPT (bundled with CasADi) solves it from several starts; the
certificate (:mod:`.certify`) checks a dense grid afterwards.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from fracjoint.codegen.build import compiled_with_jacobian
from fracjoint.derive import layout
from fracjoint.derive.controller import build_controller
from fracjoint.derive.layout import Structure
from fracjoint.derive.methods import RATIONAL_METHODS, REFERENCE_RATIONAL, rational_approx
from fracjoint.derive.methods import method as operator_method
from fracjoint.derive.operators import FilterOperator, OperatorSpec
from fracjoint.derive.rational import oustaloup_coefficients

from ..core.batch import map_chunks
from ..core.closed_loop import build_closed_loop, closed_loop_step, hold_voltage
from ..core.scenario import Scenario
from .margins import Floors, combine, coupled_loop, coupled_margins, worst
from .uncertainty import Box

FREE_KEYS = ("Kp", "Ki", "K1", "lambda1", "lambda2")
GAINS = ("Kp", "Ki", "K1")
GAIN_BOUNDS = (1e-3, 1e2)
ORDER_BOUNDS = (0.05, 1.0)
POWER = 48  # J is the p-mean of |e| with this p (a smooth e_max: within a few % of it)


@dataclass(frozen=True)
class Design:
    """The decision vector z of one controller: which gains (per joint) and orders are free."""

    kind: str
    structure: Structure
    free: tuple[str, ...]
    order_max: float = ORDER_BOUNDS[1]  # below 1 where the operator cannot express order 1

    @property
    def n(self) -> int:
        return self.structure.n

    def entries(self) -> list[tuple[str, int | None]]:
        out: list[tuple[str, int | None]] = []
        for key in self.free:
            if key in GAINS:
                out += [(key, j) for j in range(self.n)]
            elif self.kind == "fractional":
                out.append((key, None))
        return out

    def names(self) -> list[str]:
        return [k if j is None else f"{k}[{j}]" for k, j in self.entries()]

    @property
    def size(self) -> int:
        return len(self.entries())

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = [math.log(GAIN_BOUNDS[0]) if j is not None else ORDER_BOUNDS[0]
              for _, j in self.entries()]
        hi = [math.log(GAIN_BOUNDS[1]) if j is not None else self.order_max
              for _, j in self.entries()]
        return np.array(lo), np.array(hi)

    def radius(self) -> np.ndarray:
        """How far one trust-region round may move each entry of z (:data:`TRUST`)."""
        return np.array([TRUST["gain"] if j is not None else TRUST["order"]
                         for _, j in self.entries()])

    def encode(self, scenario: Scenario) -> np.ndarray:
        """z of a scenario's controller settings (clipped into the bounds)."""
        c = scenario.controller
        z = [math.log(float(getattr(c, k)[j])) if j is not None else float(getattr(c, k))
             for k, j in self.entries()]
        lo, hi = self.bounds()
        return np.clip(np.array(z), lo, hi)

    def values(self, z: np.ndarray, scenario: Scenario) -> dict:
        """The scenario keys that z sets (gains as per-joint lists)."""
        out: dict = {}
        c = scenario.controller
        for (key, j), v in zip(self.entries(), z, strict=True):
            if j is None:
                out[f"controller.{key}"] = float(v)
            else:
                current = out.setdefault(f"controller.{key}", [float(x) for x in getattr(c, key)])
                current[j] = float(math.exp(v))
        return out

    def expressions(self, z: ca.MX, k_fixed: ca.MX, orders: tuple[float, float]):
        """(k, λ1, λ2) as expressions of z; what is not free comes from ``k_fixed``/``orders``."""
        k = layout.controller_params(self.n)
        blocks = k.split(k_fixed)
        lam = {"lambda1": orders[0], "lambda2": orders[1]}
        parts = {name: [blocks[name][j] for j in range(self.n)] for name in GAINS}
        for i, (key, j) in enumerate(self.entries()):
            if j is None:
                lam[key] = z[i]
            else:
                parts[key][j] = ca.exp(z[i])
        pieces = [ca.vertcat(*parts[b.name]) if b.name in GAINS else blocks[b.name]
                  for b in k.blocks]
        return ca.vertcat(*pieces), lam["lambda1"], lam["lambda2"]


def _operator_template(scenario: Scenario, kind: str) -> tuple[FilterOperator, OperatorSpec]:
    """The finite-state operator the rollout uses: Oustaloup (fractional) or the integrator."""
    spec = scenario.operator if scenario.operator.method in RATIONAL_METHODS else OperatorSpec()
    if kind == "integer":
        return FilterOperator.integrator(scenario.dt), spec
    return FilterOperator.rational(rational_approx(REFERENCE_RATIONAL, -0.5, spec.band, spec.order),
                                   scenario.dt), spec


@dataclass
class Sample:
    """The numbers of one sample point: its scenario and the rollout's data vector."""

    point: tuple[float, ...]
    scenario: Scenario
    data: np.ndarray


class Objective:
    """J_i(z) and its Jacobian, compiled C of the closed-loop rollout (one library)."""

    def __init__(self, design: Design, base: Scenario, power: int = POWER):
        self.design, n = design, design.n
        op, self.spec = _operator_template(base, design.kind)
        self.controller = controller = build_controller(n, op, op)
        self.delay = base.delay_steps  # the rollout delays the voltage as the drive does
        step = closed_loop_step(design.structure, controller.step, self.delay)
        self.steps, self.h = base.steps, base.dt
        nx, nm = layout.state(n).size, controller.memory_size + self.delay * n
        nc = op.coefficients.size
        xm, q_d = ca.MX.sym("xm", nx + nm), ca.MX.sym("q_d", n)
        p = ca.MX.sym("p", layout.plant_params(design.structure).size)
        k = ca.MX.sym("k", layout.controller_params(n).size)
        c1, c2 = ca.MX.sym("c1", nc), ca.MX.sym("c2", nc)
        res = step(xm[:nx], xm[nx:], q_d, p, k, c1, c2, ca.DM.zeros(n), self.h)
        one = ca.Function("one", [xm, q_d, p, k, c1, c2],
                          [ca.vertcat(res[0], res[1]), ca.sumsqr(res[3]) ** (power / 2)])
        roll = one.mapaccum("rollout", self.steps)
        self.sizes = {"xm0": nx + nm, "q": n * self.steps, "p": p.numel(), "k": k.numel()}
        data = ca.MX.sym("data", sum(self.sizes.values()))
        parts = dict(zip(self.sizes, ca.vertsplit(data, np.cumsum([0, *self.sizes.values()])
                                                        .tolist()), strict=True))
        z = ca.MX.sym("z", design.size)
        orders = base.controller.orders
        kz, lam1, lam2 = design.expressions(z, parts["k"], orders)
        if design.kind == "integer":
            cz1 = cz2 = ca.DM(op.coefficients)
        else:
            cz1 = oustaloup_coefficients(-lam1, self.spec.band, self.spec.order, self.h)
            cz2 = oustaloup_coefficients(-lam2, self.spec.band, self.spec.order, self.h)
        _, cost = roll(parts["xm0"], ca.reshape(parts["q"], n, self.steps), parts["p"], kz,
                       cz1, cz2)
        J = (ca.sum2(cost) / self.steps) ** (1.0 / power)
        name = f"fj_tune_{design.kind}_p{power}_d{self.delay}"
        f = ca.Function(name, [z, data], [J], ["z", "data"], ["J"])
        self.function = compiled_with_jacobian(f)
        self._batch: dict[int, ca.Function] = {}

    def batch(self, z, data):
        """J at every column of ``data`` (threads share the samples across cores)."""
        count = data.shape[1]
        if count not in self._batch:
            self._batch[count] = self.function.map(count, "thread", min(count, os.cpu_count()
                                                                        or 1))
        return self._batch[count](z, data)

    def data(self, scenario: Scenario) -> np.ndarray:
        """The data vector of a sample's scenario: initial state and memory, reference, p, k."""
        loop = build_closed_loop(scenario)
        mem0 = self.controller.initial_memory(layout.state(self.design.n).split(loop.x0)
                                              ["thetadot"])
        line = np.tile(hold_voltage(loop), self.delay)
        return np.concatenate([loop.x0, mem0, line, loop.reference.q[:self.steps].ravel(),
                               loop.p, loop.k])


@dataclass
class Problem:
    """A robust-design problem for one controller, ready for IPOPT."""

    design: Design
    base: Scenario
    box: Box
    poses: np.ndarray
    floors: Floors
    digital: bool
    samples: list[Sample]
    stability_points: list[tuple[float, ...]]
    objective: Objective
    evaluations: dict = field(default_factory=lambda: {"objective": 0, "jacobian": 0})

    @property
    def data(self) -> np.ndarray:
        """The samples' data vectors as columns."""
        return np.column_stack([s.data for s in self.samples])

    def values(self, z: np.ndarray) -> np.ndarray:
        """J_i(z) at every sample point."""
        return np.asarray(self.objective.batch(z, self.data)).ravel()

    def worst(self, z: np.ndarray) -> float:
        v = self.values(z)
        return float(v.max()) if np.all(np.isfinite(v)) else math.inf

    def meets(self, check: Check) -> bool:
        """Stable at every stability point and pose, with every floor met."""
        return check.stable and not self.floors.misses(check.worst)

    def count(self, stats: dict) -> None:
        """Add an IPOPT run's evaluations (one rollout per sample each)."""
        self.evaluations["objective"] += len(self.samples) * stats.get("n_call_nlp_g", 0)
        self.evaluations["jacobian"] += len(self.samples) * stats.get("n_call_nlp_jac_g", 0)

    def scenario(self, z: np.ndarray, point: tuple[float, ...] | None = None) -> Scenario:
        """The base scenario with the gains and orders of z (at a box point, if given)."""
        values = self.design.values(z, self.base)
        if point is not None:
            values |= self.box.assignments(point)
        return self.base.updated(values)

    def reports(self, z: np.ndarray, which: list[tuple[int, int]] | None = None,
                zeros: bool = True) -> list[dict | None]:
        """The worst coupled margins (:func:`~.margins.worst`) of the loops at the stability
        points and poses (``which``: (point, pose) index pairs; default all), analysed as
        :attr:`digital` says; None for a loop that is unstable (zero counts only with
        ``zeros``). Spread over local processes."""
        which = which or [(i, j) for i in range(len(self.stability_points))
                          for j in range(len(self.poses))]
        scenarios: dict[int, Scenario] = {}
        items = []
        for i, j in which:
            if i not in scenarios:
                scenarios[i] = self.scenario(z, self.stability_points[i])
            items.append((scenarios[i], self.poses[j]))
        return map_chunks(_loop_reports, (self.digital, zeros), items, progress=False,
                          unit="loop")


def _loop_reports(shared: tuple[bool, bool], items: list) -> list[dict | None]:
    """Batch task: :meth:`Problem.reports` of (scenario, pose) items."""
    digital, zeros = shared
    out = []
    for scenario, pose in items:
        loop = coupled_loop(scenario, pose, digital)
        out.append(None if zeros and loop.unstable_zeros() != 0
                   else worst(coupled_margins(loop)))
    return out


def build_problem(base: Scenario, kind: str, free: tuple[str, ...], box: Box,
                  poses: np.ndarray, floors: Floors, digital: bool = True,
                  objective_points: int = 3, stability_points: int = 3,
                  power: int = POWER) -> Problem:
    """A robust-design problem: the box sampled and the objective compiled.

    Parameters
    ----------
    base : Scenario
        The plant, trajectory, operator and starting gains.
    kind : str
        ``"fractional"`` or ``"integer"``.
    free : tuple of str
        The free gains and orders (:data:`FREE_KEYS`).
    box : Box
        The uncertainty set.
    poses : numpy.ndarray
        Frozen poses along the trajectory (rows).
    floors : Floors
        The margin floors every loop must meet.
    digital : bool
        Margins of the digital loop as it runs (else the continuous loop).
    objective_points : int
        Values along each range where J is evaluated, besides the corners
        (:meth:`Box.samples`).
    stability_points : int
        The same for the stability and margin constraints.
    power : int
        p of the p-mean of the error norm, J's smooth stand-in for e_max.

    Returns
    -------
    Problem
        Ready for :func:`tune`.
    """
    base = base.updated({"controller.kind": kind})
    order_max = 0.99 if operator_method(base.operator.method).below_one else ORDER_BOUNDS[1]
    design = Design(kind, base.model.structure, free, order_max)
    objective = Objective(design, base, power)
    samples_at = box.samples(objective_points)
    samples = [Sample(pt, sc := base.updated(box.assignments(pt)), objective.data(sc))
               for pt in samples_at]
    return Problem(design, base, box, poses, floors, digital, samples,
                   box.samples(stability_points), objective)


@dataclass(frozen=True)
class Check:
    """The coupled loops at every stability point and pose: all stable?, the worst margins
    (:func:`~.margins.worst` combined), and each loop's slack above the floors."""

    stable: bool
    worst: dict
    slacks: list[float]


@dataclass
class Solution:
    z: np.ndarray
    worst_J: float
    check: Check
    status: str
    start: str
    seconds: float


def coupled_check(problem: Problem, z: np.ndarray, first: list[int] | None = None) -> Check:
    """Stability and margins of the coupled loop at every stability point and pose.

    Parameters
    ----------
    problem : Problem
        The loops and floors.
    z : numpy.ndarray
        The design (log-gains, orders).
    first : list of int, optional
        Loops (indices into the (point, pose) pairs) to check before the others; if one of
        them is unstable or misses a floor, the check stops there and its ``slacks`` cover
        those loops only (a trial step is rejected without analysing every loop).

    Returns
    -------
    Check
        All stable?, the worst margins, each loop's slack above the floors.
    """
    pairs = [(i, j) for i in range(len(problem.stability_points))
             for j in range(len(problem.poses))]
    first = [int(k) for k in first or []]
    rest = [k for k in range(len(pairs)) if k not in set(first)]
    lows, slacks, stable = [], {}, True
    for part in (first, rest):
        if not part:
            continue
        for k, low in zip(part, problem.reports(z, [pairs[k] for k in part]), strict=True):
            if low is None:
                stable = False
                slacks[k] = -math.inf
                continue
            lows.append(low)
            slacks[k] = problem.floors.slack(low)
        if not stable or problem.floors.misses(combine(lows)):
            break
    return Check(stable, combine(lows), [slacks[k] for k in sorted(slacks)])


TRUST = {"gain": 0.7, "order": 0.15}  # a round moves log-gains and orders at most this far


def solve(problem: Problem, z0: np.ndarray, start: str = "", max_iter: int = 12,
          rounds: int = 6) -> Solution:
    """IPOPT from z0 in trust-region rounds.

    Each round may move the log-gains by at most ±0.7 (a factor 2) and the orders by ±0.15.
    Its margin constraints are the floors' slack of every nearly active loop (stability
    point × pose) linearised at the round's start (forward differences of the exact coupled
    margins in z). A round's result is kept only if every loop is stable and meets every
    floor, checked exactly (:func:`coupled_check`); otherwise it backtracks towards z and
    then redoes the round with a quarter of the radius. The iterates stay in the feasible
    set the certificate checks afterwards.

    Parameters
    ----------
    problem : Problem
        What to minimise, subject to what.
    z0 : numpy.ndarray
        The start.
    start : str
        Its name, for the report.
    max_iter : int
        IPOPT iterations per round.
    rounds : int
        Trust-region rounds.

    Returns
    -------
    Solution
        The last accepted design, its worst J, its check and IPOPT's status.
    """
    t0 = time.perf_counter()
    design = problem.design
    lo, hi = design.bounds()
    radius = design.radius()
    z = np.clip(np.asarray(z0, float), lo, hi)
    check = coupled_check(problem, z)
    if check.stable and not problem.meets(check):
        z, check = restore(problem, z, check, radius)
    if not problem.meets(check):
        return Solution(z=z, worst_J=problem.worst(z), check=check,
                        status="no point meeting the margin floors found from this start"
                        if check.stable else "start is not MIMO-stable", start=start,
                        seconds=time.perf_counter() - t0)
    status, value = "not run", problem.worst(z)
    for _ in range(rounds):
        x = ca.MX.sym("x", design.size + 1)
        zz, tau = x[:-1], x[-1]
        g = [ca.vec(problem.objective.batch(zz, problem.data) - tau)]
        lbg, ubg = [-np.inf] * len(problem.samples), [0.0] * len(problem.samples)
        for slack, grad in _linearised_slacks(problem, z, check):
            g.append(slack + ca.dot(ca.DM(grad), zz - z))
            lbg.append(0.0)
            ubg.append(np.inf)
        solver = ca.nlpsol("tune", "ipopt", {"x": x, "f": tau, "g": ca.vertcat(*g)}, {
            "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-5,
            "ipopt.acceptable_tol": 1e-4, "ipopt.sb": "yes"})
        step, accepted = radius, None
        weakest = list(np.argsort(check.slacks)[:len(problem.poses)])  # checked first
        for _ in range(3):  # IPOPT in the trust region, then backtrack towards z if needed
            rlo, rhi = np.maximum(lo, z - step), np.minimum(hi, z + step)
            try:
                sol = solver(x0=np.r_[z, value], lbx=np.r_[rlo, -np.inf],
                             ubx=np.r_[rhi, np.inf], lbg=lbg, ubg=ubg)
            except RuntimeError as exc:  # every evaluation IPOPT tried failed
                status = f"failed: {exc}"
                break
            stats = solver.stats()
            problem.count(stats)
            status = stats["return_status"]
            candidate = np.clip(np.asarray(sol["x"]).ravel()[:-1], lo, hi)
            for alpha in (1.0, 0.5, 0.25):
                trial = z + alpha * (candidate - z)
                t_value = problem.worst(trial)
                if t_value >= value:
                    continue
                t_check = coupled_check(problem, trial, weakest)
                if problem.meets(t_check):
                    accepted = (trial, t_value, t_check)
                    break
            if accepted is not None:
                break
            step = step / 4
        if accepted is None:
            break
        improved = value - accepted[1]
        z, value, check = accepted
        if improved < 1e-4 * value:
            break
    return Solution(z=z, worst_J=value, check=check, status=status, start=start,
                    seconds=time.perf_counter() - t0)


def restore(problem: Problem, z: np.ndarray, check: Check, radius: np.ndarray,
            rounds: int = 12) -> tuple[np.ndarray, Check]:
    """Phase one: from a stable z that misses a floor, raise the smallest slack over the
    loops (IPOPT on the slacks linearised in a trust region, every step checked exactly)
    until every floor is met, or no round gains.

    Parameters
    ----------
    problem : Problem
        The loops and floors.
    z : numpy.ndarray
        A stable design.
    check : Check
        Its :func:`coupled_check`.
    radius : numpy.ndarray
        The trust region's half-widths in z.
    rounds : int
        Rounds at most.

    Returns
    -------
    tuple
        The design reached and its check.
    """
    for _ in range(rounds):
        if problem.meets(check):
            break
        low = min(check.slacks)
        terms = _linearised_slacks(problem, z, check, active=low + 0.25)  # the worst loops
        if not terms:
            break

        def better(trial: np.ndarray, low: float = low):
            t_check = coupled_check(problem, trial)
            return t_check if t_check.stable and min(t_check.slacks) > low + 1e-4 else None

        accepted = _raise_round(problem, z, terms, [], low, radius, "restore", better)
        if accepted is None:
            break
        z, check = accepted
    return z, check


def _raise_round(problem: Problem, z: np.ndarray, raised: list, held: list, start: float,
                 radius: np.ndarray, name: str, accept: Callable):
    """One round of :func:`restore` and :func:`max_disk`: IPOPT maximises t subject to every
    ``raised`` term (value, gradient at z) ≥ t and every ``held`` term ≥ 0, linearised, in
    the trust region ``radius`` (then a quarter of it); the first step 1, 1/2, 1/4 of the way
    to its result for which ``accept(trial)`` is not None is kept: (trial, that value), or
    None."""
    lo, hi = problem.design.bounds()
    x = ca.MX.sym("x", problem.design.size + 1)
    zz, t = x[:-1], x[-1]
    g = [v + ca.dot(ca.DM(grad), zz - z) - t for v, grad in raised] + \
        [v + ca.dot(ca.DM(grad), zz - z) for v, grad in held]
    solver = ca.nlpsol(name, "ipopt", {"x": x, "f": -t, "g": ca.vertcat(*g)}, {
        "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": 50, "ipopt.sb": "yes"})
    for step in (radius, radius / 4):
        sol = solver(x0=np.r_[z, start], lbx=np.r_[np.maximum(lo, z - step), -np.inf],
                     ubx=np.r_[np.minimum(hi, z + step), np.inf], lbg=0.0, ubg=np.inf)
        candidate = np.clip(np.asarray(sol["x"]).ravel()[:-1], lo, hi)
        for alpha in (1.0, 0.5, 0.25):
            trial = z + alpha * (candidate - z)
            result = accept(trial)
            if result is not None:
                return trial, result
    return None


ACTIVE = 0.5  # loops whose slack is below this are linearised each round
FD_STEP = 1e-4


def _linearised_slacks(problem: Problem, z: np.ndarray, check: Check, active: float = ACTIVE):
    """(slack, d slack/dz) of each loop whose slack at z is below ``active``, by forward
    differences."""
    pairs = [(i, j) for i in range(len(problem.stability_points))
             for j in range(len(problem.poses))]
    active = [pair for pair, slack in zip(pairs, check.slacks, strict=True)
              if slack < active]
    return _linearised(problem, z, active, [problem.floors.slack])[0]


def _linearised(problem: Problem, z: np.ndarray, pairs: list[tuple[int, int]],
                measures: list[Callable[[dict], float]]) -> list[list[tuple[float, np.ndarray]]]:
    """Per measure of a loop's worst margins: (value, d value/dz) at each loop of ``pairs``
    where it is finite, by forward differences (backwards at an upper bound)."""
    if not pairs:
        return [[] for _ in measures]
    base = [[m(low) for low in problem.reports(z, pairs, zeros=False)] for m in measures]
    grads = np.zeros((len(measures), len(pairs), z.size))
    hi = problem.design.bounds()[1]
    for k in range(z.size):
        dz = np.zeros(z.size)
        dz[k] = FD_STEP if z[k] + FD_STEP <= hi[k] else -FD_STEP
        moved = problem.reports(z + dz, pairs, zeros=False)
        for i, m in enumerate(measures):
            grads[i, :, k] = (np.array([m(low) for low in moved]) - np.array(base[i])) / dz[k]
    return [[(b, grads[i, p]) for p, b in enumerate(values) if math.isfinite(b)]
            for i, values in enumerate(base)]


def max_disk(problem: Problem, z: np.ndarray, rounds: int = 12) -> Solution:
    """The max–min design: from a z that meets the problem's floors (its disk floor aside),
    raise the smallest coupled disk margin over the loops as far as it goes, keeping every
    other floor (IPOPT on the margins linearised in a trust region, like :func:`restore`;
    each step checked exactly).

    Parameters
    ----------
    problem : Problem
        The loops and floors.
    z : numpy.ndarray
        The start.
    rounds : int
        Rounds at most.

    Returns
    -------
    Solution
        The most robust design reached.
    """
    t0 = time.perf_counter()
    others = replace(problem.floors, disk=None)
    radius = problem.design.radius()
    pairs = [(i, j) for i in range(len(problem.stability_points))
             for j in range(len(problem.poses))]

    def ok(lows: list[dict | None]) -> bool:
        return all(low is not None for low in lows) and not others.misses(combine(lows))

    lows = problem.reports(z)
    status = "the start is unstable or misses a floor" if not ok(lows) else "no gain"
    for _ in range(rounds if ok(lows) else 0):
        smallest = min(low["disk"] for low in lows)
        near = [pairs[k] for k, low in enumerate(lows) if low["disk"] < smallest + 0.1]
        held = [pairs[k] for k, low in enumerate(lows) if others.slack(low) < ACTIVE]
        disks = _linearised(problem, z, near, [lambda low: low["disk"]])[0]
        kept = _linearised(problem, z, held, [others.slack])[0]

        def better(trial: np.ndarray, smallest: float = smallest):
            t_lows = problem.reports(trial)
            return t_lows if ok(t_lows) and min(low["disk"] for low in t_lows) \
                > smallest + 1e-4 else None

        accepted = _raise_round(problem, z, disks, kept, smallest, radius, "max_disk", better)
        if accepted is None:
            break
        (z, lows), status = accepted, "raised"
    return Solution(z=z, worst_J=problem.worst(z), check=coupled_check(problem, z),
                    status=status, start="max-min", seconds=time.perf_counter() - t0)


def starts(problem: Problem, seed: int, count: int, extra: dict[str, np.ndarray],
           pool: int = 48, checks: int = 12) -> list[tuple[str, np.ndarray]]:
    """The starts: every named one in ``extra`` (the scenario's gains, an integer optimum),
    and the ``count`` best of ``pool`` random points (log-normal gains about the scenario's,
    uniform orders; deterministic for a seed) by worst J that are MIMO-stable at every
    stability point and pose (IPOPT keeps to the stable set from there).

    Parameters
    ----------
    problem : Problem
        The design space and the loops.
    seed : int
        Seed of the random points.
    count : int
        Random starts wanted.
    extra : dict
        Named starts, name -> z.
    pool : int
        Random points drawn.
    checks : int
        Of them, the best by J checked for stability.

    Returns
    -------
    list of tuple
        (name, z) pairs.
    """
    rng = np.random.default_rng(seed)
    lo, hi = problem.design.bounds()
    center = problem.design.encode(problem.base)
    is_gain = np.array([j is not None for _, j in problem.design.entries()])
    random = [np.clip(np.where(is_gain, center + rng.normal(0.0, 1.5, center.size),
                               rng.uniform(lo, hi)), lo, hi) for _ in range(pool)]
    out = list(extra.items())
    if count <= 0:
        return out
    ranked = sorted(range(pool), key=lambda i: problem.worst(random[i]))
    found = 0
    for i in ranked[:checks]:
        if coupled_check(problem, random[i]).stable:
            found += 1
            out.append((f"random {found} (of {pool}, seed {seed})", random[i]))
            if found == count:
                break
    return out


def tune(problem: Problem, seed: int = 0, random_starts: int = 1,
         extra: dict[str, np.ndarray] | None = None,
         progress: Callable[[str], None] | None = None) -> list[Solution]:
    """Multi-start IPOPT (:func:`starts`, then :func:`solve` from each).

    Parameters
    ----------
    problem : Problem
        What to solve.
    seed : int
        Seed of the random starts.
    random_starts : int
        Random starts besides the named ones.
    extra : dict, optional
        Named starts, name -> z.
    progress : callable, optional
        Called with a line of text per stage.

    Returns
    -------
    list of Solution
        Best first: MIMO-stable and within the margin floors before the others, then by
        worst J.
    """
    solutions = []
    for name, z0 in starts(problem, seed, random_starts, extra or {}):
        if progress is not None:
            progress(f"{problem.design.kind}: start '{name}'")
        solutions.append(solve(problem, z0, name))
    return sorted(solutions, key=lambda s: (not feasible(problem, s), s.worst_J))


def feasible(problem: Problem, s: Solution) -> bool:
    """Whether a solution is stable and meets the problem's floors at every loop.

    Parameters
    ----------
    problem : Problem
        The floors.
    s : Solution
        A solution.

    Returns
    -------
    bool
        Its check passed.
    """
    return problem.meets(s.check)
