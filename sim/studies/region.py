"""`fracjoint stability region`'s files: the map of :mod:`fracjoint.sim.analysis.region` as
``region.csv``, ``boundary_joint<j>.csv``, ``region.png`` and ``region.json``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..analysis.region import Axis, Region, region
from ..core.io import save_figure, write_csv, write_json
from ..core.scenario import Scenario


def region_study(scenario: Scenario, x: Axis, y: Axis, out: Path, workers: int | None = None,
                 progress: bool = True, scheduler: str | None = None, digital: bool = False
                 ) -> dict:
    """Classify the grid (:func:`~fracjoint.sim.analysis.region.region`) and write the map.

    Parameters
    ----------
    scenario : Scenario
        The loop, at every point with the axes' keys set.
    x : Axis
        The horizontal axis.
    y : Axis
        The vertical axis (none of the x axis's keys).
    out : Path
        The folder the files go to (it exists).
    workers : int, optional
        Local processes (default: cores).
    progress : bool
        Show progress on a terminal.
    scheduler : str, optional
        A Dask scheduler to classify on (default ``$FRACJOINT_SCHEDULER``).
    digital : bool
        Classify the loop as the controller runs instead of the continuous loop.

    Returns
    -------
    dict
        The summary written as ``region.json``.
    """
    result = region(scenario, x, y, workers, progress, scheduler, digital)
    X, Y = np.meshgrid(x.grid, y.grid)
    Z = result.counts.ravel()
    write_csv(out / "region.csv", {"x": X.ravel(), "y": Y.ravel(),
                                   "stable": (Z == 0).astype(float),
                                   "unstable_roots": Z.astype(float)})
    for j, (cx, cy) in result.curves.items():
        write_csv(out / f"boundary_joint{j + 1}.csv", {"x": cx, "y": cy})
    plot_region(result, out / "region.png")
    summary = result.summary()
    write_json(out / "region.json", summary)
    return summary


def plot_region(result: Region, path: Path) -> None:
    """The map as a PNG: stable and unstable points, boundary curves, the operating point.

    Parameters
    ----------
    result : Region
        The map.
    path : Path
        The PNG file.
    """
    import matplotlib  # deferred: matplotlib, only for the figures

    matplotlib.use("Agg")  # before pyplot: no display
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    x, y = result.x, result.y
    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    ax.pcolormesh(x.grid, y.grid, (result.counts == 0).astype(float), shading="nearest",
                  cmap=ListedColormap(["#f4c7c3", "#c8e6c9"]), vmin=0, vmax=1)
    for j, (cx, cy) in result.curves.items():
        ax.plot(cx, cy, lw=1.4, label=f"joint {j + 1} decoupled boundary (D-decomposition)")
    if None not in result.operating:
        ax.plot(*result.operating, "k*", ms=13, label="scenario's operating point")
    ax.set(xlim=(x.grid[0], x.grid[-1]), ylim=(y.grid[0], y.grid[-1]),
           xlabel=x.label, ylabel=y.label,
           title="MIMO stability (green: stable, red: unstable)")
    ax.legend(fontsize=8, loc="best")
    save_figure(path, fig)
