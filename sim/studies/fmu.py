"""`fracjoint export fmu`: a scenario's plant, controller or closed loop as an FMU.

The scenario's closed loop is built here and handed to :mod:`fracjoint.codegen.fmu` as a
plain :class:`~fracjoint.codegen.fmu.LoopData`, which writes the archive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fracjoint.codegen import fmu
from fracjoint.codegen.abi import trajectory_vector
from fracjoint.derive.kinematics import Circle, rest_posture
from fracjoint.derive.methods import METHODS, operator_fields

from ..core.closed_loop import build_closed_loop
from ..core.scenario import Scenario


def loop_data(scenario: Scenario) -> fmu.LoopData:
    """The closed loop of a scenario as the FMU export reads it.

    Parameters
    ----------
    scenario : Scenario
        The plant, controller, operators and task.

    Returns
    -------
    LoopData
        The plain description :mod:`fracjoint.codegen.fmu` exports.
    """
    loop = build_closed_loop(scenario)
    integer = scenario.controller.kind == "integer"
    outer, inner = (operator_fields(op) for op in loop.operators)
    return fmu.LoopData(
        model=scenario.model, source=scenario.source, p=np.asarray(loop.p), k=np.asarray(loop.k),
        x0=np.asarray(loop.x0), orders=scenario.controller.orders, dt=scenario.dt, T=scenario.T,
        accel=scenario.controller.accel,
        method="integer" if integer else scenario.operator.method,
        weights_in_c=not integer and METHODS[scenario.operator.method].fmu_weights,
        outer=outer, inner=inner, circle=isinstance(scenario.trajectory, Circle),
        traj=tuple(trajectory_vector(scenario)), q0_offset=scenario.q0_offset,
        rest=rest_posture(scenario.model, scenario.rest))


def variables(kind: str, scenario: Scenario) -> fmu.Spec:
    """The variables of an FMU of a scenario, as the export lists them.

    Parameters
    ----------
    kind : str
        ``"plant"``, ``"controller"`` or ``"closed-loop"``.
    scenario : Scenario
        Where the start values come from.

    Returns
    -------
    Spec
        The variables and the C constants (:func:`fracjoint.codegen.fmu.variables`).
    """
    return fmu.variables(kind, loop_data(scenario))


def export_fmu(kind: str, scenario: Scenario, out: Path, fmi: int = 2) -> Path:
    """Write an FMU of a scenario (:func:`fracjoint.codegen.fmu.export_fmu` of its loop).

    Parameters
    ----------
    kind : str
        What of the loop the FMU holds (one of :data:`fracjoint.codegen.fmu.KINDS`).
    scenario : Scenario
        The loop's scenario.
    out : Path
        Where the archive goes (a name ending in ``.fmu``).
    fmi : int
        2 for FMI 2.0, 3 for FMI 3.0.

    Returns
    -------
    Path
        The archive written.
    """
    return fmu.export_fmu(kind, loop_data(scenario), out, fmi)
