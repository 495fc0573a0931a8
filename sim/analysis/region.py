"""`fracjoint stability region`: the stability map over two scenario keys.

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
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError

from ..core.batch import map_chunks
from ..core.io import save_figure, write_csv, write_json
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
    """Boundary (x(ω), y(ω)) of Δ(jω; x, y) = 0 when Δ is linear in (x, y), else None."""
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


def region(scenario: Scenario, x: Axis, y: Axis, out: Path, workers: int | None = None,
           progress: bool = True, scheduler: str | None = None, digital: bool = False) -> dict:
    """Classify the grid, find boundary curves, write region.csv, region.png, region.json.

    The grid goes through the batch layer: local processes, or the Dask cluster of
    ``scheduler`` (default ``$FRACJOINT_SCHEDULER``). With ``digital`` the points are
    classified as the controller runs (sampled, held, delayed, discretised operator).
    """
    shared = set(x.keys) & set(y.keys)
    if shared:
        raise InputError("y", sorted(shared)[0], "a key that is not on the x axis as well")
    structure = scenario.model.structure
    corners = _corners(scenario, x, y)  # validates both axes before anything is written
    if digital:
        points = [{**x.assignments(xv), **y.assignments(yv)} for yv in y.grid for xv in x.grid]
        counts = map_chunks(_classify_digital, scenario, points, scheduler=scheduler,
                            workers=workers, progress=progress, unit="point")
    else:
        thetas = _thetas(scenario, x, y, corners)
        flat = thetas.reshape(-1, thetas.shape[-1])
        counts = map_chunks(_classify_points, structure, list(flat), scheduler=scheduler,
                            workers=workers, progress=progress, unit="point")
    Z = np.array(counts).reshape(len(y.grid), len(x.grid))
    curves = _boundaries(structure, x, y, corners)
    operating = [_number(scenario.value(x.keys[0])), _number(scenario.value(y.keys[0]))]
    X, Y = np.meshgrid(x.grid, y.grid)
    write_csv(out / "region.csv", {"x": X.ravel(), "y": Y.ravel(),
                                   "stable": (Z.ravel() == 0).astype(float),
                                   "unstable_roots": Z.ravel().astype(float)})
    summary = {"x": x.label, "y": y.label, "points": int(Z.size), "digital": digital,
               "stable_fraction": float(np.mean(Z == 0)), "operating_point": operating,
               "boundary_curves": {f"joint {j + 1}": int(np.isfinite(c[0]).sum())
                                   for j, c in curves.items()}}
    for j, (cx, cy) in curves.items():
        write_csv(out / f"boundary_joint{j + 1}.csv", {"x": cx, "y": cy})
    _plot(out / "region.png", x, y, Z, curves, operating)
    write_json(out / "region.json", summary)
    return summary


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


def _plot(path: Path, x: Axis, y: Axis, Z, curves, operating) -> None:
    import matplotlib  # deferred: matplotlib, only for the figures

    matplotlib.use("Agg")  # before pyplot: no display
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    ax.pcolormesh(x.grid, y.grid, (Z == 0).astype(float), shading="nearest",
                  cmap=ListedColormap(["#f4c7c3", "#c8e6c9"]), vmin=0, vmax=1)
    for j, (cx, cy) in curves.items():
        ax.plot(cx, cy, lw=1.4, label=f"joint {j + 1} decoupled boundary (D-decomposition)")
    if None not in operating:
        ax.plot(*operating, "k*", ms=13, label="scenario's operating point")
    ax.set(xlim=(x.grid[0], x.grid[-1]), ylim=(y.grid[0], y.grid[-1]),
           xlabel=x.label, ylabel=y.label,
           title="MIMO stability (green: stable, red: unstable)")
    ax.legend(fontsize=8, loc="best")
    save_figure(path, fig)
