"""The stability map over two scenario keys (`fracjoint stability region`; its files and
figure: :mod:`fracjoint.sim.studies.region`).

Each axis is ``KEY=LO:HI:N``; ``KEY`` may join several keys with ``+`` to move them together
(``controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K`` is the shared
actuator-estimate factor of the paper's study). Every grid point is classified by the
argument principle on the MIMO Δ (parallel over cores); where the two keys enter a joint's
decoupled Δ_j linearly (gains, for instance), the boundary curve of that joint comes from
D-decomposition: Δ_j(jω) = A + x B + y C = 0 solved for (x, y) at each ω.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fracjoint.derive.errors import InputError

from ..core.batch import map_chunks
from ..core.scenario import Scenario
from .margins import coupled_loop
from .stability import LinearLoop, frequency_response, linear_loop, refined_response, winding


@dataclass(frozen=True)
class Axis:
    """Scenario keys that move together over a grid of values."""

    keys: tuple[str, ...]
    grid: np.ndarray

    @property
    def label(self) -> str:
        return "+".join(self.keys)

    def assignments(self, value: float) -> dict[str, float]:
        """Every key of the axis at ``value``."""
        return {k: float(value) for k in self.keys}


def _theta(scenario: Scenario, x: Axis, y: Axis, xv: float, yv: float) -> np.ndarray:
    """θ of the scenario with the x keys at ``xv`` and the y keys at ``yv``."""
    return linear_loop(scenario.updated({**x.assignments(xv), **y.assignments(yv)})).theta


def _corners(scenario: Scenario, x: Axis, y: Axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """θ at (x0, y0), (x1, y0) and (x0, y1): the basis for interpolation and boundaries."""
    (x0, x1), (y0, y1) = x.grid[[0, -1]], y.grid[[0, -1]]
    return (_theta(scenario, x, y, x0, y0), _theta(scenario, x, y, x1, y0),
            _theta(scenario, x, y, x0, y1))


def _thetas(scenario: Scenario, x: Axis, y: Axis, corners) -> np.ndarray:
    """θ at every grid point, shape (Ny, Nx, len θ); affine keys are interpolated."""
    (x0, x1), (y0, y1) = x.grid[[0, -1]], y.grid[[0, -1]]
    t00, t10, t01 = corners
    dx, dy = (t10 - t00) / (x1 - x0), (t01 - t00) / (y1 - y0)
    xm, ym = 0.37 * x0 + 0.63 * x1, 0.71 * y0 + 0.29 * y1
    probe = _theta(scenario, x, y, xm, ym)
    if np.allclose(probe, t00 + (xm - x0) * dx + (ym - y0) * dy, rtol=1e-12, atol=1e-14):
        return (t00[None, None, :] + (x.grid[None, :, None] - x0) * dx[None, None, :]
                + (y.grid[:, None, None] - y0) * dy[None, None, :])
    return np.array([[_theta(scenario, x, y, xv, yv) for xv in x.grid]
                     for yv in y.grid])


def _classify(args) -> list[int]:
    """MIMO zero counts of a chunk of grid points (same refined test as the check)."""
    structure, thetas = args
    out = []
    for th in thetas:
        loop = LinearLoop(structure, th)
        lam1, lam2 = loop.lambdas
        out.append(round(float(winding(refined_response(loop, "delta")[1],
                                       loop.n * (5 + lam1 + lam2)))))
    return out


def d_decomposition(delta: Callable[[np.ndarray, float, float], np.ndarray], w: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """Boundary (x(ω), y(ω)) of Δ(jω; x, y) = 0 when Δ is linear in (x, y) (D-decomposition).

    Parameters
    ----------
    delta : callable
        ``(w, x, y) -> Δ(jω)`` at the frequencies ``w``.
    w : ndarray
        The frequencies (rad/s).

    Returns
    -------
    tuple of ndarray or None
        (x(ω), y(ω)) solving A + x B + y C = 0 at each ω (NaN or inf where B and C are
        parallel), or None when Δ is not linear in (x, y).
    """
    A = delta(w, 0.0, 0.0)
    B, C = delta(w, 1.0, 0.0) - A, delta(w, 0.0, 1.0) - A
    for px, py in ((0.37, -1.3), (2.1, 0.8)):
        if not np.allclose(delta(w, px, py), A + px * B + py * C, rtol=1e-9,
                           atol=1e-12 * np.abs(A).max()):
            return None
    det = B.real * C.imag - C.real * B.imag
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = (-A.real * C.imag + C.real * A.imag) / det
        ys = (-B.real * A.imag + A.real * B.imag) / det
    return xs, ys


def _classify_points(structure, thetas: list[np.ndarray]) -> list[int]:
    """Batch task: MIMO zero counts of grid points."""
    return _classify((structure, thetas))


def _classify_digital(scenario: Scenario, points: list[dict]) -> list[int]:
    """Batch task: zero counts of the digital loop (:mod:`.margins`) at grid points."""
    return [coupled_loop(scenario.updated(values), digital=True).unstable_zeros()
            for values in points]


@dataclass(frozen=True)
class Region:
    """The stability map: the grid's verdicts, the boundary curves, the operating point."""

    x: Axis
    y: Axis
    counts: np.ndarray  # (len y.grid, len x.grid): closed-loop zeros in Re s >= 0 per point
    curves: dict[int, tuple[np.ndarray, np.ndarray]]  # joint -> D-decomposition (x, y) curve
    operating: list[float | None]  # the scenario's values of the first x and y keys
    digital: bool

    def summary(self) -> dict:
        """The map in numbers (``region.json``)."""
        Z = self.counts
        return {"x": self.x.label, "y": self.y.label, "points": int(Z.size),
                "digital": self.digital, "stable_fraction": float(np.mean(Z == 0)),
                "operating_point": self.operating,
                "boundary_curves": {f"joint {j + 1}": int(np.isfinite(c[0]).sum())
                                    for j, c in self.curves.items()}}


def region(scenario: Scenario, x: Axis, y: Axis, workers: int | None = None,
           progress: bool = True, scheduler: str | None = None, digital: bool = False
           ) -> Region:
    """Classify the grid of two scenario keys and find the boundary curves.

    Parameters
    ----------
    scenario : Scenario
        The loop, at every point with the axes' keys set.
    x : Axis
        The horizontal axis.
    y : Axis
        The vertical axis (none of the x axis's keys).
    workers : int, optional
        Local processes (default: cores).
    progress : bool
        Show progress on a terminal.
    scheduler : str, optional
        A Dask scheduler to classify on (default ``$FRACJOINT_SCHEDULER``, else local
        processes).
    digital : bool
        Classify the loop as the controller runs (sampled, held, delayed, discretised
        operator) instead of the continuous loop.

    Returns
    -------
    Region
        The verdicts, boundary curves and operating point.
    """
    shared = set(x.keys) & set(y.keys)
    if shared:
        raise InputError("y", sorted(shared)[0], "a key that is not on the x axis as well")
    structure = scenario.model.structure
    corners = _corners(scenario, x, y)  # validates both axes before the grid is classified
    if digital:
        points = [{**x.assignments(xv), **y.assignments(yv)} for yv in y.grid for xv in x.grid]
        counts = map_chunks(_classify_digital, scenario, points, scheduler=scheduler,
                            workers=workers, progress=progress, unit="point")
    else:
        thetas = _thetas(scenario, x, y, corners)
        flat = thetas.reshape(-1, thetas.shape[-1])
        counts = map_chunks(_classify_points, structure, list(flat), scheduler=scheduler,
                            workers=workers, progress=progress, unit="point")
    return Region(x, y, np.array(counts).reshape(len(y.grid), len(x.grid)),
                  _boundaries(structure, x, y, corners),
                  [_number(scenario.value(x.keys[0])), _number(scenario.value(y.keys[0]))],
                  digital)


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def _boundaries(structure, x: Axis, y: Axis, corners) -> dict[int, tuple]:
    """Per joint, the D-decomposition curve when the keys enter Δ_j linearly."""
    w = np.logspace(-4, 6, 4000)
    (x0, x1), (y0, y1) = x.grid[[0, -1]], y.grid[[0, -1]]
    tb, tx, ty = corners
    curves = {}
    for j in range(structure.n):
        def delta(wv, xv, yv, j=j):
            th = tb + xv * (tx - tb) + yv * (ty - tb)
            return frequency_response(LinearLoop(structure, th), "delta_joint", wv)[j]

        found = d_decomposition(delta, w)  # in units of the axis spans
        if found is not None:
            xs, ys = found
            curves[j] = (x0 + xs * (x1 - x0), y0 + ys * (y1 - y0))
    return curves
