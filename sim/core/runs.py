"""Many runs of one structure in one process, without per-run setup.

What does not change between runs of the same structure is made once per process and
kept: the operators (kind, orders, step, method, horizon), the controller and closed-loop
step Functions (structure, operators, θ'' source), the reference (kinematics, path, branch,
step, horizon) and the compiled library (found once per process, loaded once). A run then
costs its own numbers (p, k, x0) and the run itself. :func:`run_metrics` runs the compiled
loop in one C call and records nothing (the harness folds the metrics in at every sample
either way). Results equal :func:`~fracjoint.sim.core.simulate.simulate` bit for bit.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.controller import build_controller
from fracjoint.derive.errors import InputError
from fracjoint.derive.operators import SampledOperator

from .closed_loop import (
    ClosedLoop,
    Reference,
    closed_loop_step,
    controller_parameters,
    initial_state,
    operators,
    reference_bytes,
    reference_chunks,
    whole_reference,
)
from .compiled import run_compiled_metrics
from .resources import REFERENCE_BYTES
from .scenario import Scenario
from .simulate import BACKENDS, SimResult, result_from_trace

CACHED_REFERENCE_BYTES = 32 * 2**20  # references up to this size are kept between runs
ENTRIES = 8  # entries kept per cache (the oldest goes first)

T = TypeVar("T")
_caches: dict[str, dict[tuple, object]] = {"operators": {}, "controller": {}, "reference": {}}
_lock = threading.RLock()  # Dask workers may run tasks on several threads


def _kept(cache: str, key: tuple, make: Callable[[], T]) -> T:
    with _lock:
        entries = _caches[cache]
        if key not in entries:
            if len(entries) >= ENTRIES:
                del entries[next(iter(entries))]
            entries[key] = make()
        return entries[key]  # type: ignore[return-value]


def clear() -> None:
    """Forget everything kept (tests; a process that changed its build cache)."""
    with _lock:
        for entries in _caches.values():
            entries.clear()


def structure_key(scenario: Scenario) -> tuple:
    """What decides the operators and the step Function (equal keys share them)."""
    ctrl = scenario.controller
    return (scenario.model.structure, ctrl.kind, ctrl.orders, scenario.dt, scenario.steps,
            scenario.operator, ctrl.accel)


def reference_key(scenario: Scenario) -> tuple:
    """What decides the reference: trajectory, branch, rest posture, the model's kinematics
    (the inverse kinematics sees the model through its forward kinematics), dt and horizon."""
    return (scenario.model.kinematics(), scenario.trajectory, scenario.elbow, scenario.rest,
            scenario.dt, scenario.steps)


def operators_for(scenario: Scenario) -> tuple[SampledOperator, SampledOperator]:
    def make():
        try:
            return operators(scenario)
        except ValueError as exc:  # a gl-soe tolerance no sum of exponentials reaches
            raise InputError(scenario.source, "operator.tolerance",
                             f"a reachable tolerance ({exc})", scenario.operator.tolerance
                             ) from None

    return _kept("operators", structure_key(scenario), make)


def reference_for(scenario: Scenario) -> Reference | None:
    """The whole run's reference (kept between runs when small), or None when it is too
    large to hold: the loop then computes it chunk by chunk, as :func:`build_closed_loop`."""
    size = reference_bytes(scenario)
    if size > REFERENCE_BYTES:
        return None
    if size > CACHED_REFERENCE_BYTES:
        return whole_reference(scenario)
    return _kept("reference", reference_key(scenario), lambda: whole_reference(scenario))


def start_pose(scenario: Scenario) -> np.ndarray:
    """q_d(0): the reference's first sample."""
    ref = reference_for(scenario)
    return ref.q[0] if ref is not None else next(reference_chunks(scenario, 1)).q[0]


def loop_for(scenario: Scenario) -> ClosedLoop:
    """The closed loop of ``scenario``, equal to :func:`build_closed_loop`'s, from kept
    operators, Functions and reference."""
    outer, inner = operators_for(scenario)
    n = scenario.model.n

    def make():
        ctrl = build_controller(n, outer.closed_loop_form(), inner.closed_loop_form(),
                                scenario.controller.accel)
        return ctrl, closed_loop_step(scenario.model.structure, ctrl.step)

    controller, step = _kept("controller", structure_key(scenario), make)
    ref = reference_for(scenario)
    q0 = ref.q[0] if ref is not None else start_pose(scenario)
    x0 = initial_state(scenario, q0 + scenario.q0_offset)
    return ClosedLoop(scenario=scenario, controller=controller, step=step, reference=ref, x0=x0,
                      mem0=controller.initial_memory(layout.state(n).split(x0)["thetadot"]),
                      p=scenario.model.params(), k=controller_parameters(scenario),
                      operators=(outer, inner))


def run_result(scenario: Scenario, backend: str) -> SimResult:
    """One run with its recording: ``simulate(scenario, backend)`` without the setup."""
    if backend not in BACKENDS:
        raise InputError(None, "backend", "one of " + ", ".join(BACKENDS), backend)
    return result_from_trace(scenario, backend, BACKENDS[backend](loop_for(scenario), False))


def run_metrics(scenario: Scenario, backend: str) -> dict:
    """``simulate(scenario, backend).metrics``; the compiled backend runs the whole run in
    one C call and records nothing."""
    if backend != "compiled":
        return run_result(scenario, backend).metrics
    trace = run_compiled_metrics(loop_for(scenario))
    return result_from_trace(scenario, backend, trace).metrics
