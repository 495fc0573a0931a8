"""The paper's Figs 2-6 for several runs side by side (one column per estimate case)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..core.io import save_figure
from ..core.simulate import SimResult

STYLE = {"fractional": dict(color="C0", lw=1.3), "integer": dict(color="C3", lw=1.1, ls="--")}
DESIRED = dict(color="k", lw=2.2, alpha=0.35)  # the reference: a wide grey line under the runs
FIGURES = {
    "fig2_joint_angles.png": "Joint angles: desired (wide grey) and actual",
    "fig3_task_space.png": "Task-space path against the circle",
    "fig4_error_norm.png": "Norm of the tracking error |e| [rad]",
    "fig5_voltage.png": "Control voltage u [V]",
    "fig6_current_error.png": "Current-loop error i_e [A]",
}


def _label(res: SimResult) -> str:
    kind = res.scenario.controller.kind
    return kind + (f" (diverged at {res.t_end:.3g} s)" if res.diverged else "")


def _mark_divergence(ax, res: SimResult, x, y) -> None:
    if res.diverged:
        ax.plot(x[-1], y[-1], "x", color=STYLE[res.scenario.controller.kind]["color"], ms=9,
                mew=2)


def paper_figures(cases: Sequence[tuple[str, Sequence[SimResult]]], out: Path) -> list[Path]:
    """Write Figs 2-6; ``cases`` is [(column title, [results compared in it]), ...].

    Parameters
    ----------
    cases : sequence of (str, sequence of SimResult)
        One column each: its title and the runs drawn in it (kinds ``"fractional"`` and
        ``"integer"``). The task-space figure draws the first scenario's circle (the
        trajectory must be a :class:`~fracjoint.derive.kinematics.Circle`).
    out : Path
        The folder the figures are written to.

    Returns
    -------
    list of Path
        The five files written (:data:`FIGURES`), sorted.
    """
    n = cases[0][1][0].scenario.model.n
    cols = len(cases)
    written = []

    def grid(rows: int, height: float):
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, height * rows), squeeze=False,
                                 sharex="col" if rows > 1 else False)
        return fig, axes

    # Fig 2, 5, 6: per joint rows.
    for name, signal, ylabel in [("fig2_joint_angles.png", "q", "q{j} [rad]"),
                                 ("fig5_voltage.png", "u", "u{j} [V]"),
                                 ("fig6_current_error.png", "i_e", "i_e{j} [A]")]:
        fig, axes = grid(n, 2.3)
        for c, (title, runs) in enumerate(cases):
            for j in range(n):
                ax = axes[j, c]
                if signal == "q":
                    ref = max(runs, key=lambda r: r.t.size)
                    ax.plot(ref.t, ref.signals["q_d"][:, j], label="desired", **DESIRED)
                for res in runs:
                    y = res.signals[signal][:, j]
                    ax.plot(res.t, y, label=_label(res), **STYLE[res.scenario.controller.kind])
                    _mark_divergence(ax, res, res.t, y)
                ax.set_ylabel(ylabel.format(j=j + 1))
                ax.grid(alpha=0.3)
            axes[0, c].set_title(title, fontsize=10)
            axes[-1, c].set_xlabel("t [s]")
        axes[0, 0].legend(fontsize=8)
        fig.suptitle(FIGURES[name])
        fig.tight_layout()
        save_figure(out / name, fig)
        written.append(out / name)

    fig, axes = grid(1, 4.0)
    for c, (title, runs) in enumerate(cases):
        ax = axes[0, c]
        ref = max(runs, key=lambda r: r.t.size)
        a = np.linspace(0, 2 * np.pi, 361)
        circle = ref.scenario.trajectory
        ax.plot(circle.center[0] + circle.radius * np.cos(a),
                circle.center[1] + circle.radius * np.sin(a), label="desired", **DESIRED)
        for res in runs:
            ax.plot(res.task[:, 0], res.task[:, 1], label=_label(res),
                    **STYLE[res.scenario.controller.kind])
            _mark_divergence(ax, res, res.task[:, 0], res.task[:, 1])
        ax.set(title=title, xlabel="x [m]", ylabel="y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(FIGURES["fig3_task_space.png"])
    fig.tight_layout()
    save_figure(out / "fig3_task_space.png", fig)
    written.append(out / "fig3_task_space.png")

    fig, axes = grid(1, 3.2)
    for c, (title, runs) in enumerate(cases):
        ax = axes[0, c]
        for res in runs:
            norm = np.linalg.norm(res.signals["e"], axis=1)
            ax.semilogy(res.t, np.maximum(norm, 1e-12), label=_label(res),
                        **STYLE[res.scenario.controller.kind])
            _mark_divergence(ax, res, res.t, norm)
        ax.set(title=title, xlabel="t [s]", ylabel="|e| [rad]")
        ax.set_ylim(bottom=1e-4)  # e(0) = 0 exactly: keep the start from flattening the rest
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(FIGURES["fig4_error_norm.png"])
    fig.tight_layout()
    save_figure(out / "fig4_error_norm.png", fig)
    written.append(out / "fig4_error_norm.png")
    return sorted(written)
