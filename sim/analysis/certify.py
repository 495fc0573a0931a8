"""A stability-and-margin certificate over an uncertainty set that does not trust the optimiser.

The set (a :class:`~.uncertainty.Box` of scenario keys times frozen poses along the
trajectory) is covered by a dense grid. Every grid point is classified by the MIMO argument
principle of the continuous loop (:func:`~.stability.mimo_zeros`) and of the coupled loop as
analysed (digital by default, :mod:`.margins`), and its coupled margins are held against the
floors. Between neighbouring grid points the parameters move along a path: a straight
segment along each range (θ is affine in the keys that scale plant or controller
parameters), and the trajectory itself from pose to pose round the closed circle. Two
*zero-exclusion* tests run along it. Δ(jω; θ(t)) ≠ 0 for the continuous loop: a zero of Δ
can only cross the imaginary axis where Δ(jω) vanishes, so if at every frequency |Δ| at the
ends exceeds what its rate of change along the segment (forward-mode AD, with a safety
factor) can consume in half a segment, no stability boundary lies in between. And the same
argument for the floors' slack of the loop as analysed (:func:`~.margins.floor_slack`,
rates by forward differences): positive along the path means every floor holds and the
digital loop keeps its zero count. Segments that fail a test are halved (the midpoint
checked exactly) down to a fixed depth; what is still unresolved counts against the
certificate.

What this proves, and what not: it certifies the *frozen-pose linearisation* over the set
(on the principal sheet), with sampled frequencies and sampled rates; it is no proof for the
time-varying nonlinear loop, for which the nonlinear simulations are the evidence.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.layout import Structure
from fracjoint.derive.stability import loop_functions

from ..core.scenario import Scenario
from .margins import Floors, combine, coupled_loop, coupled_margins, floor_slack, worst
from .stability import (
    LinearLoop,
    boundary_distance,
    frequency_grid,
    linear_loop,
    mimo_zeros,
    voltage_gain_indices,
)
from .uncertainty import Box, trajectory_poses

MIN_POINTS = 2000
SAFETY = 2.0  # the end-point rates of change are trusted up to this factor
DEPTH = 6  # a segment is halved at most this often (1/64 of a grid step)
SLACK_POINTS = 600  # frequencies of the floors' zero exclusion, from 1e-4 rad/s


@lru_cache(maxsize=4)
def _delta_rate(structure: Structure, points: int) -> ca.Function:
    """``(w, theta, dtheta) -> (Δ re, im, dΔ/dt re, im)`` along θ + t dθ, mapped over ω."""
    delta = loop_functions(structure)["delta"]
    w, th, d = ca.SX.sym("w"), ca.SX.sym("theta", delta.size1_in(1)), \
        ca.SX.sym("dtheta", delta.size1_in(1))
    re, im = delta(w, th)
    out = ca.vertcat(re, im)
    rate = ca.jtimes(out, th, d)
    f = ca.Function("delta_rate", [w, th, d], [re, im, rate[0], rate[1]])
    return f.map(points)


def _response(structure: Structure, w: np.ndarray, theta: np.ndarray, dtheta: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Δ(jω) and its rate along dθ at the frequencies ``w``."""
    re, im, dre, dim = _delta_rate(structure, w.size)(w[None, :], theta, dtheta)
    return (np.asarray(re).ravel() + 1j * np.asarray(im).ravel(),
            np.asarray(dre).ravel() + 1j * np.asarray(dim).ravel())


def _stable(structure: Structure, theta: np.ndarray) -> bool:
    return mimo_zeros(LinearLoop(structure, theta)).stable


@dataclass(frozen=True)
class Chord:
    """θ(s) = a + s (b - a): the exact path along a range (θ is affine in the scenario keys
    that scale plant or controller parameters)."""

    a: np.ndarray
    b: np.ndarray

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """(θ(s), dθ/ds)."""
        return self.a + s * (self.b - self.a), self.b - self.a


@dataclass(frozen=True)
class Arc:
    """θ along the trajectory from time t0 to t1 at one point of the set (the frozen pose
    moves with the reference, not along a chord)."""

    scenario: Scenario
    t0: float
    t1: float

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """(θ(s), dθ/ds) from one evaluation of the reference at t0 + s (t1 - t0)."""
        sc = self.scenario
        ref = sc.reference([self.t0 + s * (self.t1 - self.t0)])
        lay = layout.loop_params(sc.model.structure)
        rate = np.zeros(lay.size)
        rate[lay.slice("q")] = ref.qd[0] * (self.t1 - self.t0)
        return linear_loop(sc, ref.q[0]).theta, rate


def _clear(structure: Structure, a, b, da, db, w: np.ndarray) -> bool:
    """Zero exclusion between two ends with values a, b and path rates da, db."""
    va, ra = _response(structure, w, a, da)
    vb, rb = _response(structure, w, b, db)
    rate = SAFETY * np.maximum.reduce([np.abs(ra), np.abs(rb), np.abs(vb - va)])
    return bool(np.all(np.abs(va) > 0.5 * rate) and np.all(np.abs(vb) > 0.5 * rate))


def check_path(structure: Structure, path, depth: int = DEPTH) -> tuple[bool, np.ndarray | None]:
    """(clear, θ of an unstable or unresolved point) along a path between two stable ends."""
    w = frequency_grid()
    seen: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def at(s: float) -> tuple[np.ndarray, np.ndarray]:  # each point of the path once
        if s not in seen:
            seen[s] = path.at(s)
        return seen[s]

    stack = [(0.0, 1.0, 0)]
    while stack:
        lo, hi, level = stack.pop()
        span = hi - lo
        (a, da), (b, db) = at(lo), at(hi)
        if _clear(structure, a, b, da * span, db * span, w):
            continue
        mid = 0.5 * (lo + hi)
        if level >= depth or not _stable(structure, at(mid)[0]):
            return False, at(mid)[0]
        stack += [(lo, mid, level + 1), (mid, hi, level + 1)]
    return True, None


@dataclass
class Certificate:
    """The verdict over the grid and the figures of ``tune.json``'s ``certificate``."""

    stable: bool
    points: int
    segments: int
    margins: dict  # the worst coupled margins over the grid (:func:`~.margins.combine`)
    floors: dict
    shortfalls: list[dict]  # floors missed: margin, floor, value, where
    min_mimo_margin: float | None
    worst_point: dict
    failures: list[dict] = field(default_factory=list)
    margins_grid: np.ndarray | None = None  # (box points, poses) smallest disk margin

    @property
    def certified(self) -> bool:
        """Stable everywhere and every floor met."""
        return self.stable and not self.shortfalls

    def to_json(self) -> dict:
        return {"certified": self.certified, "stable": self.stable, "points": self.points,
                "segments": self.segments, "min_disk": self.margins["disk"],
                "min_delay_s": self.margins["delay_s"], "margins": self.margins,
                "floors": self.floors, "shortfalls": self.shortfalls,
                "min_mimo_margin": self.min_mimo_margin, "worst_point": self.worst_point,
                "failures": self.failures[:20]}


def grid_size(box: Box, poses: int, points: int = MIN_POINTS) -> int:
    """Values per range so that the grid has at least ``points`` points with the poses."""
    return max(2, math.ceil((points / poses) ** (1 / box.dim)))


def _node(args) -> tuple[bool, dict | None]:
    """A grid point: the continuous MIMO verdict (which the segments extend), and the
    coupled loop as analysed (stable with its worst margins, or None)."""
    structure, theta, scenario, pose, digital = args
    if not _stable(structure, theta):
        return False, None
    loop = coupled_loop(scenario, pose, digital)
    if loop.unstable_zeros() != 0:
        return False, None
    return True, worst(coupled_margins(loop))


@dataclass(frozen=True)
class Segment:
    """The scenario along an edge of the grid: the box values from ``a`` to ``b`` at one
    pose, or, with ``times``, one box point along the trajectory from t0 to t1."""

    scenario: Scenario
    box: Box
    a: tuple[float, ...]
    b: tuple[float, ...]
    pose: np.ndarray | None = None
    times: tuple[float, float] | None = None

    def loop(self, s: float, digital: bool):
        """The coupled loop at ``s`` in [0, 1]."""
        if self.times is None:
            v = tuple(x + s * (y - x) for x, y in zip(self.a, self.b, strict=True))
            return coupled_loop(self.scenario.updated(self.box.assignments(v)), self.pose,
                                digital)
        sc = self.scenario.updated(self.box.assignments(self.a))
        t0, t1 = self.times
        return coupled_loop(sc, sc.reference([t0 + s * (t1 - t0)]).q[0], digital)


def check_floors(segment: Segment, floors: Floors, digital: bool, depth: int = DEPTH
                 ) -> tuple[bool, float | None]:
    """(clear, s of a failing point) along a segment whose ends meet the floors.

    The zero-exclusion argument of :func:`check_path` applied to the floors' slack
    (:func:`~.margins.floor_slack`) of the loop as analysed: at every frequency the slack at
    both ends must exceed what its rate along the segment (forward differences, safety
    factor 2) can consume in half of it; where it cannot decide, the segment is halved and
    its midpoint checked exactly (stable, every floor met).
    """
    w = np.geomspace(1e-4, segment.loop(0.0, digital).w_max, SLACK_POINTS)
    seen: dict[float, np.ndarray] = {}

    def slack(s: float) -> np.ndarray:
        if s not in seen:
            seen[s] = floor_slack(segment.loop(s, digital), floors, w)
        return seen[s]

    stack = [(0.0, 1.0, 0)]
    while stack:
        lo, hi, level = stack.pop()
        span = hi - lo
        d = 1e-3 * span
        ma, mb = slack(lo), slack(hi)
        rate = SAFETY * np.maximum.reduce([np.abs(slack(lo + d) - ma) / d * span,
                                           np.abs(mb - slack(hi - d)) / d * span,
                                           np.abs(mb - ma)])
        if np.all(ma > 0.5 * rate) and np.all(mb > 0.5 * rate):
            continue
        mid = 0.5 * (lo + hi)
        loop = segment.loop(mid, digital)
        if level >= depth or loop.unstable_zeros() != 0 or \
                floors.shortfalls(coupled_margins(loop)):
            return False, mid
        stack += [(lo, mid, level + 1), (mid, hi, level + 1)]
    return True, None


def _edge(args) -> tuple[bool, list | None, bool]:
    """(Δ clear, θ where not, floors clear): the floors only where both ends meet them."""
    structure, path, segment, floors, digital, ends_meet = args
    ok, where = check_path(structure, path)
    if not ok:
        return False, where.tolist(), False
    return True, None, (not ends_meet) or check_floors(segment, floors, digital)[0]


def certify(scenario: Scenario, box: Box, poses: int, points: int = MIN_POINTS,
            floors: Floors | None = None, digital: bool = True, workers: int | None = None,
            progress=None) -> Certificate:
    """Classify a grid of ≥ ``points`` points of box × poses and the segments between them;
    the coupled margins (digital loop, unless ``digital`` is False) at every grid point
    against the ``floors``."""
    floors = floors or Floors()
    per = grid_size(box, poses, points)
    values = box.grid(per)
    q = trajectory_poses(scenario, poses)
    structure = scenario.model.structure
    at = [scenario.updated(box.assignments(v)) for v in values]
    thetas = np.array([[linear_loop(sc, pose).theta for pose in q] for sc in at])  # (G, P, θ)
    shape = thetas.shape[:2]
    flat = thetas.reshape(-1, thetas.shape[-1])
    workers = max(1, workers or os.cpu_count() or 1)
    tasks = [(structure, flat[g * shape[1] + p], at[g], q[p], digital)
             for g in range(shape[0]) for p in range(shape[1])]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        nodes = list(_mapped(pool, _node, tasks, progress, "grid points"))
        stable = np.array([s for s, _ in nodes]).reshape(shape)
        edges = _neighbours(shape, per, box.dim)
        checks = []
        if stable.all():
            period = scenario.trajectory.period
            tasks = []
            for i, j in edges:
                gi, pi, gj = i // shape[1], i % shape[1], j // shape[1]
                if gi == gj:  # along the trajectory, from pose to pose
                    times = (pi * period / shape[1], (pi + 1) * period / shape[1])
                    path = Arc(at[gi], *times)
                    segment = Segment(scenario, box, values[gi], values[gi], q[pi], times)
                else:  # along a range, at one pose
                    path = Chord(flat[i], flat[j])
                    segment = Segment(scenario, box, values[gi], values[gj], q[pi])
                meet = not (floors.misses(nodes[i][1]) or floors.misses(nodes[j][1]))
                tasks.append((structure, path, segment, floors, digital, meet))
            checks = list(_mapped(pool, _edge, tasks, progress, "segments"))
    failures = [{"kind": "point", "box": box.labelled(values[g]), "pose": q[p].tolist()}
                for g, p in zip(*np.nonzero(~stable), strict=True)]
    failures += [{"kind": "segment", "between": [int(i), int(j)], "theta_at": where}
                 for (i, j), (ok, where, _) in zip(edges, checks, strict=False) if not ok]
    floor_segments = [[int(i), int(j)] for (i, j), (ok, _, clear) in zip(edges, checks,
                                                                          strict=False)
                      if ok and not clear]
    lows = [low for _, low in nodes if low is not None]
    disk = np.array([np.nan if low is None else low["disk"] for _, low in nodes]).reshape(shape)
    finite = np.where(np.isfinite(disk), disk, np.inf)
    g, p = np.unravel_index(int(np.argmin(finite)), shape)
    worst_low = nodes[g * shape[1] + p][1]
    worst_point = {"box": box.labelled(values[g]), "pose": q[p].tolist(), "margins": worst_low}
    shortfalls = []
    for k, (_, low) in enumerate(nodes):  # the worst miss of each floor, and where
        for miss in ([] if low is None else floors.misses(low)):
            kept = next((s for s in shortfalls if s["margin"] == miss["margin"]), None)
            lower_is_worse = miss["margin"] != "gain_lower"
            if kept is None or (miss["value"] < kept["value"]) == lower_is_worse:
                if kept is not None:
                    shortfalls.remove(kept)
                shortfalls.append({**miss, "box": box.labelled(values[k // shape[1]]),
                                   "pose": q[k % shape[1]].tolist()})
    if floor_segments:
        shortfalls.append({"margin": "between grid points", "floor": None, "value": None,
                           "segments": floor_segments[:20], "count": len(floor_segments)})
    mimo = _mimo_margin(structure, thetas, finite)
    return Certificate(stable=bool(stable.all() and not failures), points=int(stable.size),
                       segments=len(checks), margins=combine(lows),
                       floors=floors.to_json(), shortfalls=shortfalls, min_mimo_margin=mimo,
                       worst_point=worst_point, failures=failures, margins_grid=disk)


def _mimo_margin(structure: Structure, thetas: np.ndarray, pm: np.ndarray, count: int = 4
                 ) -> float | None:
    """The smallest common relative change of every Kp and Ki that reaches the boundary,
    over the ``count`` grid points with the lowest phase margins (it is costly everywhere)."""
    flat, pm = thetas.reshape(-1, thetas.shape[-1]), pm.ravel()
    out = []
    for i in np.argsort(pm)[:count]:
        d = boundary_distance(LinearLoop(structure, flat[i]), voltage_gain_indices(structure))
        if d is not None:
            out.append(abs(d))
    return min(out) if out else None


def _neighbours(shape: tuple[int, int], per: int, dim: int) -> list[tuple[int, int]]:
    """Flat index pairs of neighbouring grid points: along each range, and pose to pose
    (cyclically: the trajectory is closed)."""
    G, P = shape
    index = np.arange(G * P).reshape([per] * dim + [P])
    pairs = []
    for axis in range(dim + 1):
        a = index
        b = np.roll(index, -1, axis=axis)
        keep = [slice(None)] * (dim + 1)
        if axis < dim:  # ranges are not cyclic
            keep[axis] = slice(0, per - 1)
        elif P < 2:
            continue
        pairs += list(zip(a[tuple(keep)].ravel().tolist(), b[tuple(keep)].ravel().tolist(),
                          strict=True))
    return pairs


def _mapped(pool, fn, items, progress, unit):
    """``pool.map`` in chunks, advancing ``progress(done, total, unit)`` when given."""
    chunk = max(1, len(items) // 64)
    done = 0
    for result in pool.map(fn, items, chunksize=chunk):
        done += 1
        if progress is not None and (done % chunk == 0 or done == len(items)):
            progress(done, len(items), unit)
        yield result
