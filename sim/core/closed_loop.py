"""The closed loop of a scenario as numbers and one CasADi step Function.

Data flows one way: the scenario picks the model, the reference, the operators and the
controller tuning; :func:`build_closed_loop` turns them into the arrays and the Function
every backend runs (the CasADi virtual machine here, generated C in the compiled backend).
Runs go in chunks of samples, so a long run needs memory for its operators only: the
reference of the whole run is kept when it is small, else computed chunk by chunk.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.controller import Controller, build_controller
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.errors import InputError
from fracjoint.derive.gl import BlockConvolution
from fracjoint.derive.methods import make_operator
from fracjoint.derive.operators import FilterOperator, SampledOperator, StreamedHistory

from .resources import CHUNK, REFERENCE_BYTES, REFERENCE_CHUNK, check_resources, reference_bytes
from .scenario import Scenario


@dataclass(frozen=True)
class Reference:
    """Joint targets ``q`` (N, n) and task-space targets ``x`` (N, d) from sample ``first``."""

    first: int
    q: np.ndarray
    x: np.ndarray


def reference_chunks(scenario: Scenario, size: int = REFERENCE_CHUNK) -> Iterator[Reference]:
    """The joint targets in pieces of ``size`` samples, angles unwrapped across them."""
    total, last, seed = scenario.steps + 1, None, None
    for first in range(0, total, size):
        t = np.arange(first, min(first + size, total)) * scenario.dt
        ref = scenario.reference(t, seed)  # the inverse kinematics continues across pieces
        seed = ref.seed
        q = ref.q
        if last is not None:  # continue the unwrapping of the previous piece
            q = q + 2 * np.pi * np.round((last - q[0]) / (2 * np.pi))
        last = q[-1]
        yield Reference(first, q, ref.x)


@dataclass(frozen=True)
class ClosedLoop:
    """Everything a backend needs to run one scenario.

    ``step(x, mem, q_d, p, k, c1, c2, phi, h) -> (x_next, mem_next, u, e, i_d, i_e, v)``:
    the controller sampled at x (zero-order hold), then one RK4 plant step of length h.
    ``operators`` are the outer and inner operators the loop runs; the controller holds
    their closed-loop forms (full-memory GL keeps its history outside the step).
    ``reference`` is the whole run's (None when too large: see :meth:`reference_chunks`).
    """

    scenario: Scenario
    controller: Controller
    step: ca.Function
    reference: Reference | None
    x0: np.ndarray
    mem0: np.ndarray
    p: np.ndarray
    k: np.ndarray
    operators: tuple[SampledOperator, SampledOperator]

    @property
    def n(self) -> int:
        return self.scenario.model.n

    @property
    def structure(self) -> layout.Structure:
        return self.scenario.model.structure

    def reference_chunks(self, size: int = CHUNK) -> Iterator[Reference]:
        """The reference in pieces of ``size`` samples, in order."""
        if self.reference is not None:
            ref = self.reference
            for first in range(0, ref.q.shape[0], size):
                yield Reference(first, ref.q[first:first + size], ref.x[first:first + size])
            return
        for big in reference_chunks(self.scenario):
            for start in range(0, big.q.shape[0], size):
                yield Reference(big.first + start, big.q[start:start + size],
                                big.x[start:start + size])

    def history_streams(self) -> list[tuple[slice, BlockConvolution, str]]:
        """(slice of the step's memory, stream, input signal) of each operator whose history
        the backend keeps outside the step (:class:`StreamedHistory`)."""
        n, out, start = self.n, [], 0
        forms = (self.controller.outer, self.controller.inner)
        for op, form, signal in zip(self.operators, forms, ("e", "i_e"), strict=True):
            if isinstance(form, StreamedHistory):
                out.append((slice(start, start + n), op.history_stream(n), signal))
            start += form.memory_rows * n
        return out

    @property
    def c1(self) -> np.ndarray:
        return self.controller.outer.coefficients

    @property
    def c2(self) -> np.ndarray:
        return self.controller.inner.coefficients


@dataclass
class Trace:
    """What a backend returns: the recorded samples and the run's full-rate metrics.

    The recorded samples are every ``record_every``-th and the last (K = steps, or the last
    sample before divergence); the arrays have one row per recorded sample (views into a
    :class:`~fracjoint.sim.core.record.Recording`).
    """

    t: np.ndarray  # (R,) times of the recorded samples
    x: np.ndarray  # (R, 5n) plant state
    u: np.ndarray  # (R, n) applied voltage
    e: np.ndarray
    i_d: np.ndarray
    i_e: np.ndarray
    v: np.ndarray  # unsaturated voltage
    q_d: np.ndarray  # (R, n) joint reference
    target: np.ndarray  # (R, 2) task-space target x_d
    task: np.ndarray  # (R, 2) tip FK(q)
    stats: dict  # full-rate metrics: samples, e2_sum, e_max, e_final, task_max, u_max, ie_max
    diverged: bool
    t_end: float  # end of the run, or the time the state diverged
    steps: int  # RK4 steps taken
    wall_s: float  # wall time of the loop itself
    cpu_s: float  # its processor time (this thread): the figure a shared machine disturbs less


def operators(scenario: Scenario) -> tuple[SampledOperator, SampledOperator]:
    """The outer (λ1) and inner (λ2) operators: the scenario's method, or exact integrals."""
    ctrl, h, samples = scenario.controller, scenario.dt, scenario.steps + 1
    if ctrl.kind == "integer":
        return FilterOperator.integrator(h), FilterOperator.integrator(h)
    lam1, lam2 = ctrl.orders
    return (make_operator(-lam1, h, scenario.operator, samples),
            make_operator(-lam2, h, scenario.operator, samples))


@lru_cache(maxsize=8)
def rest_state(structure: layout.Structure) -> ca.Function:
    """``(q, p) -> x``: rest at static equilibrium holding q, θ = q + K⁻¹ g(q), i = km⁻¹ g(q)
    (SX: the simulation's start in numbers, the linearised loop's operating point in its
    expression graph)."""
    plant = derive_plant(structure)
    q, p = ca.SX.sym("q", plant.n), ca.SX.sym("p", layout.plant_params(structure).size)
    P, g = layout.plant_params(structure).split(p), plant.gravity(q, p)
    zero = ca.SX.zeros(plant.n)
    parts = {"q": q, "qdot": zero, "theta": q + g / P["K"], "thetadot": zero, "i": g / P["km"]}
    x = ca.vertcat(*(parts[b.name] for b in layout.state(plant.n).blocks))
    return ca.Function("rest_state", [q, p], [x])


def initial_state(scenario: Scenario, q0: np.ndarray) -> np.ndarray:
    """Rest at static equilibrium holding q0 (:func:`rest_state`).

    ``q0`` is the reference's start plus the scenario's ``simulation.q0_offset``.
    """
    model = scenario.model
    return np.asarray(rest_state(model.structure)(q0, model.params())).ravel()


def closed_loop_step(structure: layout.Structure | int, controller_step: ca.Function,
                     delay_steps: int = 0) -> ca.Function:
    """Controller at the sample (θ'' exact from the plant state), then one RK4 plant step.

    With ``delay_steps`` d > 0 the plant gets the voltage computed d samples earlier: the
    memory ends with a delay line of d voltage vectors (oldest first), and ``u`` is the
    voltage applied.
    """
    plant = derive_plant(structure)
    n = plant.n
    rk4 = rk4_step(plant.ode)
    size = controller_step.size1_in
    line = delay_steps * n
    x, mem, q_d = ca.MX.sym("x", plant.nx), ca.MX.sym("mem", size(3) + line), ca.MX.sym("q_d", n)
    p, k = ca.MX.sym("p", layout.plant_params(structure).size), ca.MX.sym("k", size(4))
    c1, c2 = ca.MX.sym("c1", size(5)), ca.MX.sym("c2", size(6))
    phi, h = ca.MX.sym("phi", n), ca.MX.sym("h")
    thdd = plant.motor_accel(x, p)  # measured exactly
    u, mem_next, e, i_d, i_e, v = controller_step(x, thdd, q_d, mem[:size(3)], k, c1, c2)
    if line:
        queued = mem[size(3):]
        mem_next = ca.vertcat(mem_next, queued[n:], u)
        u = queued[:n]
    x_next = rk4(x, u, p, phi, h)
    return ca.Function("closed_loop_step", [x, mem, q_d, p, k, c1, c2, phi, h],
                       [x_next, mem_next, u, e, i_d, i_e, v],
                       ["x", "mem", "q_d", "p", "k", "c1", "c2", "phi", "h"],
                       ["x_next", "mem_next", "u", "e", "i_d", "i_e", "v"])


def hold_voltage(loop: ClosedLoop) -> np.ndarray:
    """The voltages a delayed loop applies before its first output: those that hold the
    initial state (R i + kb θ')."""
    x = layout.state(loop.n).split(loop.x0)
    model = loop.scenario.model
    return np.asarray(model.R) * x["i"] + np.asarray(model.kb) * x["thetadot"]


def controller_parameters(scenario: Scenario) -> np.ndarray:
    """The controller parameter vector k of a scenario: gains, limits, estimated actuator.

    Parameters
    ----------
    scenario : Scenario
        Its controller settings and the true actuator the estimates are factors on.

    Returns
    -------
    numpy.ndarray
        k in the layout of :func:`fracjoint.derive.layout.controller_params`.
    """
    model, ctrl = scenario.model, scenario.controller
    est = ctrl.estimates
    gains = {"Kp": ctrl.Kp, "Ki": ctrl.Ki, "K1": ctrl.K1, "v_max": ctrl.v_max,
             "accel_tau": ctrl.accel_tau, **{f"{p}_hat": est[p] * np.asarray(getattr(model, p))
                                             for p in ("Jm", "Bm", "K", "km")}}
    return layout.controller_params(model.n).pack(gains)


_CACHE: dict[tuple, Reference] = {}  # the last reference table or two (runs that share one)
CACHE_BYTES = 64 * 2**20


def whole_reference(scenario: Scenario) -> Reference:
    """The whole run's reference, evaluated in pieces (bounded transient memory).

    Tables up to :data:`CACHE_BYTES` are kept for the next run with the same model, circle,
    branch and sampling (sweeps and benchmarks build many loops on one reference).
    """
    key = (scenario.model.digest(), scenario.trajectory, scenario.elbow, scenario.rest,
           scenario.dt, scenario.steps)
    if key in _CACHE:
        return _CACHE[key]
    pieces = list(reference_chunks(scenario))
    ref = Reference(0, np.concatenate([p.q for p in pieces]),
                    np.concatenate([p.x for p in pieces]))
    ref.q.flags.writeable = ref.x.flags.writeable = False
    if reference_bytes(scenario) <= CACHE_BYTES:
        while len(_CACHE) >= 2:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = ref
    return ref


def build_closed_loop(scenario: Scenario) -> ClosedLoop:
    """Assemble reference, initial state, parameters and the step Function of a scenario.

    A run too large for this machine is refused first (:func:`.resources.check_resources`).

    Parameters
    ----------
    scenario : Scenario
        What to run.

    Returns
    -------
    ClosedLoop
        Everything a backend needs to run it.
    """
    check_resources(scenario)
    model, ctrl = scenario.model, scenario.controller
    n = model.n
    try:
        outer, inner = operators(scenario)
    except ValueError as exc:  # a gl-soe tolerance no sum of exponentials reaches
        raise InputError(scenario.source, "operator.tolerance", f"a reachable tolerance ({exc})",
                         scenario.operator.tolerance) from None
    controller = build_controller(n, outer.closed_loop_form(), inner.closed_loop_form(),
                                  ctrl.accel)
    if reference_bytes(scenario) <= REFERENCE_BYTES:
        ref = whole_reference(scenario)
        q0 = ref.q[0]
    else:
        ref = None
        q0 = next(reference_chunks(scenario, 1)).q[0]
    x0 = initial_state(scenario, q0 + scenario.q0_offset)
    loop = ClosedLoop(scenario=scenario, controller=controller,
                      step=closed_loop_step(model.structure, controller.step,
                                            scenario.delay_steps),
                      reference=ref, x0=x0,
                      mem0=controller.initial_memory(layout.state(n).split(x0)["thetadot"]),
                      p=model.params(),
                      k=controller_parameters(scenario), operators=(outer, inner))
    if scenario.delay_steps:
        line = np.tile(hold_voltage(loop), scenario.delay_steps)
        loop = replace(loop, mem0=np.concatenate([loop.mem0, line]))
    return loop
