"""Linear stability prediction beside the nonlinear simulation, along the estimate factor.

Each point simulates the full nonlinear loop holding the trajectory's start pose (a circle
too slow to move), with no voltage limit and a 0.01 rad initial error, so that an
unstable loop diverges instead of hiding behind saturation; the outcome is "stable" when
the error's envelope decays, "unstable" when the run diverges or the envelope grows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fracjoint.derive.methods import REFERENCE_RATIONAL

from ..core.scenario import Scenario
from ..core.simulate import simulate
from .margins import worst
from .stability import check

HOLD = {"trajectory.period": 1e9, "controller.v_max": 1e9, "simulation.q0_offset": 0.01,
        "simulation.T": 12.0, "operator.method": REFERENCE_RATIONAL}


def outcome(result) -> str:
    """'unstable' when the run diverges or the error's envelope grows, else 'stable'.

    The envelope is the largest |e| over the middle and over the last third of the run.

    Parameters
    ----------
    result : SimResult
        A simulation's result (:func:`~fracjoint.sim.core.simulate.simulate`).

    Returns
    -------
    str
        ``"stable"`` or ``"unstable"``.
    """
    if result.diverged:
        return "unstable"
    e = np.linalg.norm(result.signals["e"], axis=1)
    third = e.size // 3
    return "stable" if e[2 * third:].max() < e[third:2 * third].max() else "unstable"


def agreement(scenario: Scenario, factors: Sequence[float]) -> list[dict]:
    """For both controllers and each estimate factor on (Jm, Bm, K): prediction and outcome.

    Parameters
    ----------
    scenario : Scenario
        The loop; each point sets ``controller.kind`` and the three estimates, and its
        simulation holds the start pose (:data:`HOLD`).
    factors : sequence of float
        The estimate factors.

    Returns
    -------
    list of dict
        One row per controller and factor: the predicted verdict (zeros in Re s >= 0, the
        coupled loop's smallest phase margin), the simulated outcome and whether they agree.
    """
    rows = []
    for kind in ("fractional", "integer"):
        for f in factors:
            values = {"controller.kind": kind,
                      **{f"controller.estimates.{p}": f for p in ("Jm", "Bm", "K")}}
            predicted = check(scenario.updated(values))
            result = simulate(scenario.updated({**values, **HOLD}), progress=False)
            sim = outcome(result)
            pm = None if predicted["margins"] is None \
                else worst(predicted["margins"])["phase_deg"]  # the coupled loop's
            rows.append({"controller": kind, "factor": f,
                         "predicted": "stable" if predicted["stable"] else "unstable",
                         "unstable_roots": predicted["mimo"]["unstable_roots"],
                         "min_phase_margin_deg": pm, "simulated": sim,
                         "diverged": result.diverged, "t_end": result.t_end,
                         "agree": (sim == "stable") == predicted["stable"]})
    return rows


def agreement_table(rows: list[dict]) -> str:
    """The rows of :func:`agreement` as a Markdown table.

    Parameters
    ----------
    rows : list of dict
        What :func:`agreement` returns.

    Returns
    -------
    str
        The table, one line per row.
    """
    lines = ["| controller | estimate factor | predicted | zeros in Re s >= 0 | min phase margin "
             "[deg] | simulated | agree |", "|---|---:|---|---:|---:|---|---|"]
    for r in rows:
        pm = "-" if r["min_phase_margin_deg"] is None else f"{r['min_phase_margin_deg']:.3g}"
        sim = r["simulated"] + (f" (diverged at {r['t_end']:.3g} s)" if r["diverged"] else "")
        lines.append(f"| {r['controller']} | {r['factor']:g} | {r['predicted']} | "
                     f"{r['unstable_roots']} | {pm} | {sim} | {'yes' if r['agree'] else 'NO'} |")
    return "\n".join(lines) + "\n"
