"""Scenarios, the closed loop and its backends, batches of runs and output files."""

from .batch import run_batch
from .closed_loop import ClosedLoop, Trace, build_closed_loop, controller_parameters
from .scenario import Scenario, load_scenario, scenario_from_table
from .simulate import BACKENDS, DEFAULT_BACKEND, SimResult, simulate

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "ClosedLoop",
    "Scenario",
    "SimResult",
    "Trace",
    "build_closed_loop",
    "controller_parameters",
    "load_scenario",
    "run_batch",
    "scenario_from_table",
    "simulate",
]
