"""Uncertainty sets over scenario keys, and the frozen poses along a trajectory.

A :class:`Box` is a product of ranges; each range moves one or more scenario keys together
(``controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K=0.2:1.8`` is the
shared actuator-estimate factor of the paper's study). Model keys are allowed
(``model.scale.m=0.5:2`` is a payload change). The robust tuner optimises over sample points
of the box and certifies a dense grid of it; every point becomes a scenario through
:meth:`fracjoint.sim.core.scenario.Scenario.updated`, so each is validated like user input.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from fracjoint.derive.errors import InputError

from ..core.scenario import KEYS, Scenario

#: The default set: the estimate factor of Jm, Bm and K together over [0.2, 1.8] (±80%).
DEFAULT_BOX = ("controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
               "=0.2:1.8",)


#: Up to this many corners (4 ranges) the box is sampled at all of them.
MAX_CORNERS = 16


def two_level(dim: int) -> np.ndarray:
    """Rows of ±1, one column per range: all 2^dim corners up to :data:`MAX_CORNERS`, else
    columns 1..dim of a Sylvester-Hadamard matrix of order m (the smallest power of two above
    dim, at least 16) and the all-minus row. Every range sits at each end in half the rows and
    every pair of ranges meets each of its four corners equally often (Plackett and Burman's
    two-level screening design); all-plus and all-minus are among the rows. 7 ranges: 17
    corners of 128, 49 ranges: 65 of 2^49.

    Parameters
    ----------
    dim : int
        The number of ranges.

    Returns
    -------
    ndarray
        Integer rows of ±1, shape (rows, dim).
    """
    if 2 ** dim <= MAX_CORNERS:
        return np.array(list(itertools.product((-1, 1), repeat=dim)), dtype=int)
    m = MAX_CORNERS
    while m <= dim:
        m *= 2
    h = np.ones((1, 1), dtype=int)
    while h.shape[0] < m:
        h = np.block([[h, h], [h, -h]])
    return np.vstack([h[:, 1:dim + 1], -np.ones((1, dim), dtype=int)])


@dataclass(frozen=True)
class Range:
    """Scenario keys that move together over [lo, hi]."""

    keys: tuple[str, ...]
    lo: float
    hi: float

    @property
    def label(self) -> str:
        return "+".join(self.keys)

    def at(self, value: float) -> dict[str, float]:
        return {k: float(value) for k in self.keys}


@dataclass(frozen=True)
class Box:
    """A product of ranges; a point is one value per range."""

    ranges: tuple[Range, ...]

    @property
    def dim(self) -> int:
        return len(self.ranges)

    def assignments(self, point: Iterable[float]) -> dict[str, float]:
        """The scenario keys of a point."""
        out: dict[str, float] = {}
        for r, v in zip(self.ranges, point, strict=True):
            out |= r.at(v)
        return out

    def corners(self) -> list[tuple[float, ...]]:
        """Every corner, or for more than :data:`MAX_CORNERS` a balanced two-level design
        of them (:func:`two_level`): the points the tuner optimises and checks at."""
        signs = two_level(self.dim)
        return [tuple(r.hi if sg > 0 else r.lo for r, sg in zip(self.ranges, row, strict=True))
                for row in signs]

    def grid(self, per_range: int) -> list[tuple[float, ...]]:
        """The full product grid with ``per_range`` evenly spaced values on each range."""
        return list(itertools.product(*(np.linspace(r.lo, r.hi, per_range).tolist()
                                        for r in self.ranges)))

    def lines(self, count: int) -> list[tuple[float, ...]]:
        """``count`` values along each range, the other ranges at their midpoints."""
        mid = [(r.lo + r.hi) / 2 for r in self.ranges]
        out = []
        for i, r in enumerate(self.ranges):
            for v in np.linspace(r.lo, r.hi, count):
                point = list(mid)
                point[i] = float(v)
                out.append(tuple(point))
        return out

    def samples(self, per_range: int) -> list[tuple[float, ...]]:
        """The corners and ``per_range`` values along each range, without repeats."""
        seen: dict[tuple, None] = {}
        for pt in [*self.corners(), *self.lines(per_range)]:
            seen.setdefault(tuple(round(v, 12) for v in pt), None)
        return list(seen)

    def labelled(self, point: Iterable[float]) -> dict[str, float]:
        """A point as {range label: value} (what reports and tune.json show)."""
        return {r.label: float(v) for r, v in zip(self.ranges, point, strict=True)}

    def to_json(self) -> list[dict]:
        return [{"keys": list(r.keys), "lo": r.lo, "hi": r.hi} for r in self.ranges]


def parse_range(text: str, source: str) -> Range:
    """``KEY[+KEY...]=LO:HI`` with scenario keys and finite LO < HI.

    Parameters
    ----------
    text : str
        ``KEY[+KEY...]=LO:HI``; the keys are scenario keys, not ``robust.*``.
    source : str
        Where the text came from, for the error.

    Returns
    -------
    Range
        The keys and bounds.

    Raises
    ------
    InputError
        On an unknown key, a missing ``=`` or bounds that are not finite with LO < HI.
    """
    key, sep, spec = text.partition("=")
    keys = tuple(k.strip() for k in key.split("+") if k.strip())
    bad = [k for k in keys if k not in KEYS or k.startswith("robust.")]
    if not sep or not keys or bad:
        raise InputError(source, (bad or [key or text])[0], "KEY=LO:HI with scenario keys "
                         "(join several with +)")
    try:
        lo, hi = (float(v) for v in spec.split(":"))
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError
    except ValueError:
        raise InputError(source, key, "LO:HI with finite LO < HI", spec) from None
    return Range(keys, lo, hi)


def make_box(texts: Iterable[str], source: str, scenario: Scenario) -> Box:
    """A box from ``KEY=LO:HI`` texts, checked by building the scenario at its corners
    (:meth:`Box.corners`).

    Parameters
    ----------
    texts : iterable of str
        One ``KEY[+KEY...]=LO:HI`` range each (:func:`parse_range`).
    source : str
        Where the texts came from, for errors.
    scenario : Scenario
        The scenario the corners are checked on.

    Returns
    -------
    Box
        The box, one range per text in order.

    Raises
    ------
    InputError
        On a bad range, no ranges, a key in two ranges or a corner the scenario rejects.
    """
    box = Box(tuple(parse_range(t, source) for t in texts))
    if not box.ranges:
        raise InputError(source, "robust.box", "at least one range KEY=LO:HI")
    seen = [k for r in box.ranges for k in r.keys]
    if len(seen) != len(set(seen)):
        raise InputError(source, "robust.box", "each key in one range only", seen)
    for corner in box.corners():
        scenario.updated(box.assignments(corner))  # bad values name their key
    return box


def trajectory_poses(scenario: Scenario, count: int) -> np.ndarray:
    """``count`` frozen poses q_d(t) evenly spaced in time over one period (rows).

    Parameters
    ----------
    scenario : Scenario
        Its reference trajectory and period.
    count : int
        The number of poses, at t = k T/count for k = 0 .. count - 1.

    Returns
    -------
    ndarray
        The reference link angles q_d (rad), shape (count, n).
    """
    t = np.arange(count) * scenario.trajectory.period / count
    return scenario.reference(t).q
