"""The rigorous certificate of a design as files: ``certificate.json`` and its summary.

Shared by ``fracjoint certify --rigorous`` and ``fracjoint tune --rigorous``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import require

from ..analysis.uncertainty import Box
from ..core.batch import default_workers
from ..core.io import write_text
from ..core.scenario import Scenario


def not_proved(digital: bool) -> list[str]:
    """What a rigorous certificate does not cover, stated in every summary.

    Parameters
    ----------
    digital : bool
        The certificate is of the digital loop (else the continuous one).

    Returns
    -------
    list of str
        One sentence per thing not proved.
    """
    loop = [] if digital else ["the digital loop: this certificate is of the continuous loop "
                               "(certify --digital proves the loop as it runs)"]
    return [*loop, "the time-varying nonlinear loop: outside any linear certificate"]


def ready(scenario: Scenario, box: Box | None, digital: bool = False) -> None:
    """Fail now, not after a long tune, where a proof cannot run.

    Parameters
    ----------
    scenario : Scenario
        The design's scenario (its trajectory, operators and controller).
    box : Box or None
        The parameter box.
    digital : bool
        The proof will be of the digital loop.

    Raises
    ------
    EnvironmentFailure
        Without the ``[prove]`` extra (exit 3).
    InputError
        Where the proof cannot be set up: a path without a closed-form inverse kinematics,
        a box the loop's parameters are not affine in, an operator the digital proof does
        not cover.
    """
    require("flint", "prove")
    from ..analysis import rigorous  # python-flint is there now

    rigorous.Prover(scenario, box, digital=digital)


def prove_design(scenario: Scenario, box: Box | None, out: Path, pose: np.ndarray | None = None,
                 disk: float | None = None, delay: float | None = None,
                 digital: bool = False, report: Callable[[float], None] | None = None,
                 workers: int | None = None) -> dict:
    """Prove the frozen-pose loop of ``scenario``, continuous over ``box`` x the trajectory
    (or at ``pose``), or ``digital`` at ``pose``, and write ``out/certificate.json``.

    Parameters
    ----------
    scenario : Scenario
        The design: its gains, orders and plant.
    box : Box or None
        The parameter box (None: the scenario's point).
    out : Path
        The folder of ``certificate.json``.
    pose : numpy.ndarray, optional
        One frozen pose instead of the whole trajectory.
    disk : float, optional
        A disk-margin floor to prove.
    delay : float, optional
        A delay-margin floor to prove (s).
    digital : bool
        The loop as the digital controller runs it.
    report : callable, optional
        Called with proved cells' shares of the domain (progress).
    workers : int, optional
        Local processes that cover parts of the domain (default: all cores).

    Returns
    -------
    dict
        ``proved`` (everything asked for), ``stable``, the cell counts, ``seconds``, the
        ``failure`` (the first undecided cell), ``floors_proved`` (when ``stable``),
        ``floors_not_proved``, ``not_proved`` and
        the ``certificate`` path.
    """
    require("flint", "prove")
    from ..analysis import rigorous  # python-flint is there now

    start = time.perf_counter()
    prover = rigorous.Prover(scenario, box, path=pose is None, pose=pose, disk=disk,
                             delay=delay, digital=digital)
    outcome, cert = rigorous.certify(prover, scenario, box, pose, report,
                                     workers or default_workers())
    seconds = time.perf_counter() - start
    floors = [f"{name} (all channels at once: two joints only)"
              for name, value in (("disk", disk), ("delay_s", delay))
              if value and scenario.model.n != 2]
    path = out / "certificate.json"
    write_text(path, json.dumps(cert))
    return {"proved": outcome.proved and not floors, "stable": outcome.proved,
            "parameter_cells": outcome.groups, "cells": len(outcome.cells),
            "seconds": round(seconds, 2), "failure": outcome.failure,
            "floors_proved": cert["claim"]["floors"], "floors_not_proved": floors,
            "not_proved": not_proved(digital), "digital": digital, "certificate": str(path)}


def summary_line(summary: dict) -> str:
    """The summary as one line.

    Parameters
    ----------
    summary : dict
        What :func:`prove_design` returns.

    Returns
    -------
    str
        The verdict, the floors proved, the cells, the time and the file.
    """
    verdict = "NOT proved" if not summary["stable"] else "proved stable" + "".join(
        f"; {name}" for name in summary["floors_proved"])
    return (f"{verdict}: {summary['parameter_cells']} parameter cells, {summary['cells']} "
            f"cells, {summary['seconds']:.1f} s; {summary['certificate']}")
