"""A stability-and-margin certificate over an uncertainty set that does not trust the optimiser.

The set (a :class:`~.uncertainty.Box` of scenario keys times frozen poses along the
trajectory) is covered by a dense grid. At every grid point the coupled loop as analysed
(the digital loop as it runs by default, else the continuous one; :mod:`.margins`) is
classified by the argument principle, and its coupled margins are held against the floors.
Between neighbouring grid points the parameters move along a path: a straight segment along
each range, and the trajectory itself from pose to pose round the closed circle. Along it a
*zero-exclusion* test runs on the floors' slack (:func:`~.margins.floor_slack`): a
frequency function that is positive exactly where no perturbation the floors allow brings
the loop to its boundary. If at every frequency the slack at both ends exceeds what its rate
of change along the segment (forward differences, with a safety factor) can consume in half
a segment, it stays positive in between: every floor holds, and the zero count cannot change
(a disk of any radius holds the factor 1, so the loop itself is covered). Where the ends
meet no floor the same test runs without floors, for stability alone. Segments that fail
are halved (the midpoint checked exactly) down to a fixed depth; what is still unresolved
counts against the certificate.

What this proves, and what not: it certifies the *frozen-pose linearisation* over the set
(on the principal sheet), with sampled frequencies and sampled rates; it is no proof for the
time-varying nonlinear loop, for which the nonlinear simulations are the evidence.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..core.scenario import Scenario
from .margins import Floors, combine, coupled_loop, coupled_margins, floor_slack, worst
from .uncertainty import Box, trajectory_poses

MIN_POINTS = 1000  # grid points of set x poses (the segments between them are checked too)
SAFETY = 2.0  # the end-point rates of change are trusted up to this factor
DEPTH = 6  # a segment is halved at most this often (1/64 of a grid step)
SLACK_POINTS = 600  # frequencies of the floors' zero exclusion, from 1e-4 rad/s


@dataclass
class Certificate:
    """The verdict over the grid and the figures of ``tune.json``'s ``certificate``."""

    stable: bool
    points: int
    segments: int
    margins: dict  # the worst coupled margins over the grid (:func:`~.margins.combine`)
    floors: dict
    shortfalls: list[dict]  # floors missed: margin, floor, value, where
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
                "worst_point": self.worst_point,
                "failures": self.failures[:20]}


def grid_size(box: Box, poses: int, points: int = MIN_POINTS) -> int:
    """Values per range so that the grid has at least ``points`` points with the poses.

    Parameters
    ----------
    box : Box
        The uncertainty set; its number of ranges is the grid's dimension.
    poses : int
        The frozen poses each box point is taken at.
    points : int
        The fewest grid points (box points times poses).

    Returns
    -------
    int
        The values per range, at least 2.
    """
    return max(2, math.ceil((points / poses) ** (1 / box.dim)))


def _slack_grid(loop) -> np.ndarray:
    """The frequencies of the floors' zero exclusion for a loop."""
    return np.geomspace(1e-4, loop.w_max, SLACK_POINTS)


def _node(args) -> tuple[dict | None, np.ndarray | None]:
    """A grid point: the worst coupled margins of the loop as analysed and its floors'
    slack, which the segments from it start with (None, None: unstable)."""
    scenario, pose, floors, digital = args
    loop = coupled_loop(scenario, pose, digital)
    if loop.unstable_zeros() != 0:
        return None, None
    return worst(coupled_margins(loop)), floor_slack(loop, floors, _slack_grid(loop))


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

    @cached_property
    def start(self) -> Scenario:
        """The scenario at ``a`` (the whole segment's, along the trajectory)."""
        return self.scenario.updated(self.box.assignments(self.a))

    def loop(self, s: float, digital: bool):
        """The coupled loop at ``s`` in [0, 1]."""
        if self.times is None:
            v = tuple(x + s * (y - x) for x, y in zip(self.a, self.b, strict=True))
            sc = self.start if s == 0.0 else self.scenario.updated(self.box.assignments(v))
            return coupled_loop(sc, self.pose, digital)
        t0, t1 = self.times
        return coupled_loop(self.start, self.start.reference([t0 + s * (t1 - t0)]).q[0],
                            digital)


def check_floors(segment: Segment, floors: Floors, digital: bool, depth: int = DEPTH,
                 ends: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[bool, float | None, bool]:
    """(clear, s of a failing point, unstable there) along a segment whose ends are stable
    and meet the floors (with ``Floors()``: stability alone); ``ends``: the slack at both
    ends, where it is known.

    At every frequency the slack at both ends must exceed what its rate along the segment
    (forward differences, safety factor 2) can consume in half of it; where it cannot
    decide, the segment is halved and its midpoint checked exactly (stable, every floor
    met).

    Parameters
    ----------
    segment : Segment
        The path between two grid points.
    floors : Floors
        The floors to hold along it (``Floors()``: stability alone).
    digital : bool
        Analyse the digital loop (else the continuous one).
    depth : int
        The most halvings of a segment before it counts as unresolved.
    ends : tuple of ndarray or None
        The floors' slack at s = 0 and s = 1 on the segment's frequency grid, reused where
        known; None: computed.

    Returns
    -------
    tuple of (bool, float or None, bool)
        Whether the segment is clear; where (s in [0, 1]) the failing midpoint lies, None when
        clear; whether the loop is unstable there.
    """
    w = _slack_grid(segment.loop(0.0, digital))
    seen: dict[float, np.ndarray] = {} if ends is None else {0.0: ends[0], 1.0: ends[1]}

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
        if loop.unstable_zeros() != 0:
            return False, mid, True
        if level >= depth or floors.shortfalls(coupled_margins(loop)):
            return False, mid, False
        stack += [(lo, mid, level + 1), (mid, hi, level + 1)]
    return True, None, False


def _edge(args) -> tuple[bool, float | None, bool]:
    """:func:`check_floors` of one segment."""
    segment, floors, digital, ends = args
    return check_floors(segment, floors, digital, ends=ends)


def certify(scenario: Scenario, box: Box, poses: int, points: int = MIN_POINTS,
            floors: Floors | None = None, digital: bool = True, workers: int | None = None,
            progress=None) -> Certificate:
    """Classify a grid of ≥ ``points`` points of box × poses and the segments between them;
    the coupled margins (digital loop, unless ``digital`` is False) at every grid point
    against the ``floors``.

    Parameters
    ----------
    scenario : Scenario
        The nominal scenario; the box's values and the poses are applied to it.
    box : Box
        The uncertainty set.
    poses : int
        Frozen poses along one period of the trajectory (:func:`~.uncertainty.trajectory_poses`).
    points : int
        The fewest grid points of box × poses (:func:`grid_size`).
    floors : Floors or None
        The margin floors to certify; None: stability alone (``Floors()``).
    digital : bool
        Analyse the digital loop as it runs (else the continuous one).
    workers : int or None
        Worker processes; None: every CPU.
    progress : callable or None
        Called as ``progress(done, total, unit)`` as grid points and segments finish.

    Returns
    -------
    Certificate
        The verdict, the worst margins and where, the floors missed and the failures.
    """
    floors = floors or Floors()
    per = grid_size(box, poses, points)
    values = box.grid(per)
    q = trajectory_poses(scenario, poses)
    at = [scenario.updated(box.assignments(v)) for v in values]
    shape = (len(values), len(q))
    workers = max(1, workers or os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        done = list(_mapped(pool, _node, [(sc, pose, floors, digital) for sc in at
                                          for pose in q], progress, "grid points"))
        nodes = [low for low, _ in done]
        stable = np.array([low is not None for low in nodes]).reshape(shape)
        edges = _neighbours(shape, per, box.dim) if stable.all() else []
        period = scenario.trajectory.period
        tasks = []
        for i, j in edges:
            gi, pi, gj = i // shape[1], i % shape[1], j // shape[1]
            if gi == gj:  # along the trajectory, from pose to pose
                times = (pi * period / shape[1], (pi + 1) * period / shape[1])
                segment = Segment(scenario, box, values[gi], values[gi], q[pi], times)
            else:  # along a range, at one pose
                segment = Segment(scenario, box, values[gi], values[gj], q[pi])
            meet = not (floors.misses(nodes[i]) or floors.misses(nodes[j]))
            tasks.append((segment, floors, digital, (done[i][1], done[j][1])) if meet
                         else (segment, Floors(), digital, None))
        checks = list(_mapped(pool, _edge, tasks, progress, "segments"))
    failures = [{"kind": "point", "box": box.labelled(values[g]), "pose": q[p].tolist()}
                for g, p in zip(*np.nonzero(~stable), strict=True)]
    floor_segments = []
    for (i, j), (_, used, _, _), (ok, where, unstable) in zip(edges, tasks, checks,
                                                              strict=True):
        if ok:
            continue
        if unstable or used == Floors():  # unstable, or stability alone unresolved
            failures.append({"kind": "segment", "between": [int(i), int(j)], "at": where,
                             "unstable": unstable})
        else:
            floor_segments.append([int(i), int(j)])
    lows = [low for low in nodes if low is not None]
    disk = np.array([np.nan if low is None else low["disk"] for low in nodes]).reshape(shape)
    finite = np.where(np.isfinite(disk), disk, np.inf)
    g, p = np.unravel_index(int(np.argmin(finite)), shape)
    worst_point = {"box": box.labelled(values[g]), "pose": q[p].tolist(),
                   "margins": nodes[g * shape[1] + p]}
    shortfalls = []
    for k, low in enumerate(nodes):  # the worst miss of each floor, and where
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
    return Certificate(stable=bool(stable.all() and not failures), points=int(stable.size),
                       segments=len(checks), margins=combine(lows),
                       floors=floors.to_json(), shortfalls=shortfalls,
                       worst_point=worst_point, failures=failures, margins_grid=disk)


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
