"""`fracjoint reproduce`: the paper's study, fractional against integer order.

Three actuator-model cases (estimates 0.2 and 1.8 x true on Jm, Bm and K with km exact,
and exact estimates), each simulated with both controllers; the paper's Figs 2-6, the
metrics and a report that says plainly where the fractional controller tracks better.
"""

from __future__ import annotations

import time
from pathlib import Path

from fracjoint.derive.errors import InputError
from fracjoint.derive.kinematics import Circle

from ..core.batch import run_batch
from ..core.io import write_json, write_text
from ..core.scenario import Scenario
from ..core.simulate import DEFAULT_BACKEND, SimResult
from .figures import paper_figures

CASES = (("estimates 0.2 x (Jm, Bm, K)", 0.2), ("estimates 1.8 x (Jm, Bm, K)", 1.8),
         ("exact estimates", 1.0))
KINDS = ("fractional", "integer")
TABLE_KEYS = ("diverged", "t_end", "e_rms", "e_max", "e_final", "task_max", "u_max", "ie_max")
UNITS = {"t_end": "s", "e_rms": "rad", "e_max": "rad", "e_final": "rad", "task_max": "m",
         "u_max": "V", "ie_max": "A"}  # docs/design.md, section 5


def case_values(factor: float, kind: str) -> dict:
    """The scenario keys of one case: the controller kind and the estimate factors.

    Parameters
    ----------
    factor : float
        The estimate factor of Jm, Bm and K (km stays exact).
    kind : str
        The controller kind, ``"fractional"`` or ``"integer"``.

    Returns
    -------
    dict
        Scenario keys and values (:meth:`~fracjoint.sim.core.scenario.Scenario.updated`).
    """
    return {"controller.kind": kind, "controller.estimates.km": 1.0,
            **{f"controller.estimates.{p}": factor for p in ("Jm", "Bm", "K")}}


def reproduce(out: Path, scenario: Scenario, backend: str = DEFAULT_BACKEND,
              label: str = "paper (packaged)") -> dict:
    """Run the study, write figures, ``metrics.json`` and ``report.md``; return the metrics.

    ``label`` names the scenario in the report and the metrics.

    Parameters
    ----------
    out : Path
        The output folder.
    scenario : Scenario
        A planar model tracking a circle; each case is applied to it.
    backend : str
        The simulation backend, ``"casadi"`` or ``"compiled"``.
    label : str
        The scenario's name in the report and the metrics.

    Returns
    -------
    dict
        ``scenario``, ``operator``, ``backend``, ``cases`` (per case its title, factor and
        each controller kind's metrics) and ``wall_s`` (s), as in ``metrics.json``.

    Raises
    ------
    InputError
        When the model is not planar or the trajectory not a circle.
    """
    if scenario.model.structure.kind != "planar" or not isinstance(scenario.trajectory, Circle):
        raise InputError(scenario.source, "trajectory", "a planar model tracking a circle "
                         "(the paper's study and its figures)", scenario.model.name)
    start = time.perf_counter()
    results = run_batch([scenario.updated(case_values(f, k)) for _, f in CASES for k in KINDS],
                        backend)
    grouped = [(title, results[2 * c: 2 * c + 2]) for c, (title, _) in enumerate(CASES)]
    figures = paper_figures(grouped, out)
    sc = results[0].scenario
    metrics = {
        "scenario": label,
        "operator": sc.operator.method,
        "backend": backend,
        "cases": [{"case": title, "factor": factor,
                   **{res.scenario.controller.kind: res.metrics for res in runs}}
                  for (title, factor), (_, runs) in zip(CASES, grouped, strict=True)],
    }
    metrics["wall_s"] = time.perf_counter() - start
    write_json(out / "metrics.json", metrics)
    write_text(out / "report.md", report(grouped, metrics, [f.name for f in figures]))
    return metrics


def verdict(frac: SimResult, integer: SimResult) -> tuple[str | None, str]:
    """Which controller tracks better (None: neither finished) and a sentence saying why.

    Parameters
    ----------
    frac : SimResult
        The fractional controller's run.
    integer : SimResult
        The integer controller's run of the same case.

    Returns
    -------
    tuple of (str or None, str)
        ``"fractional"`` or ``"integer"`` (the one that finished where the other diverged,
        else the lower e_rms), or None when both diverge; and the sentence.
    """
    mf, mi = frac.metrics, integer.metrics
    if mf["diverged"] and mi["diverged"]:
        return None, "both controllers diverge, so neither tracks"
    if mf["diverged"] != mi["diverged"]:
        winner = "integer" if mf["diverged"] else "fractional"
        loser = "fractional" if winner == "integer" else "integer"
        t = (mf if mf["diverged"] else mi)["t_end"]
        return winner, f"the {loser} controller diverges at t = {t:.3g} s"
    better_rms = "fractional" if mf["e_rms"] < mi["e_rms"] else "integer"
    better_max = "fractional" if mf["e_max"] < mi["e_max"] else "integer"
    ratio = mi["e_rms"] / mf["e_rms"]
    text = (f"e_rms {mf['e_rms']:.3g} rad (fractional) against {mi['e_rms']:.3g} rad "
            f"(integer), a ratio of {ratio:.3g}; e_max {mf['e_max']:.3g} against "
            f"{mi['e_max']:.3g} rad")
    if better_rms != better_max:
        text += f" (mixed: {better_rms} has the lower rms error, {better_max} the lower peak)"
    return better_rms, text


def report(grouped, metrics: dict, figures: list[str]) -> str:
    """The Markdown report: metrics table, a verdict per case and the figures.

    Parameters
    ----------
    grouped : list of tuple
        (case title, (fractional run, integer run)) per case, in that order within a case.
    metrics : dict
        The metrics (:func:`reproduce`).
    figures : list of str
        The figures' file names, linked in the report.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    lines = ["# Reproduction: fractional against integer order", "",
             f"Scenario `{metrics['scenario']}`, operator `{metrics['operator']}`, backend "
             f"`{metrics['backend']}`; the integer controller has λ1 = λ2 = 1 and the same "
             "gains. Estimates scale Jm, Bm and K (km exact).", "", metrics_table(metrics), "",
             "## Does the fractional controller track better?", ""]
    holds, fails = [], []
    for title, (frac, integer) in grouped:
        winner, text = verdict(frac, integer)
        lines.append(f"- **{title}**: {'no verdict' if winner is None else winner + ' better'}"
                     f"; {text}.")
        (holds if winner == "fractional" else fails).append(title)
    lines += ["", "The paper claims the fractional controller tracks better. "
              + (f"It holds for {', '.join(holds)}" if holds else "It holds in no case")
              + (f"; it does not for {', '.join(fails)}." if fails else ".")]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def metrics_table(metrics: dict) -> str:
    """The metrics as a Markdown table: one row per case and controller, units in the head.

    Parameters
    ----------
    metrics : dict
        The metrics (:func:`reproduce`), with both kinds in every case.

    Returns
    -------
    str
        The Markdown table, without a final newline.
    """
    head = "| case | controller | " + " | ".join(
        f"{k} [{UNITS[k]}]" if k in UNITS else k for k in TABLE_KEYS) + " |"
    rows = [head, "|---|---|" + "---:|" * len(TABLE_KEYS)]
    for case in metrics["cases"]:
        for kind in KINDS:
            m = case[kind]
            cells = [("yes" if m[k] else "no") if k == "diverged" else f"{m[k]:.4g}"
                     for k in TABLE_KEYS]
            rows.append(f"| {case['case']} | {kind} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
