"""The closed loop of a scenario as numbers and one CasADi step Function.

Data flows one way: the scenario picks the model, the reference, the operators and the
controller tuning; :func:`build_closed_loop` turns them into the arrays and the Function
every backend runs (the CasADi virtual machine here, generated C in the compiled backend).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.controller import Controller, build_controller
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.kinematics import JointReference, circle_reference
from fracjoint.derive.operators import FilterOperator, SampledOperator, make_operator

from .scenario import Scenario


@dataclass(frozen=True)
class ClosedLoop:
    """Everything a backend needs to run one scenario.

    ``step(x, mem, q_d, p, k, c1, c2, phi, h) -> (x_next, mem_next, u, e, i_d, i_e, v)``:
    the controller sampled at x (zero-order hold), then one RK4 plant step of length h.
    """

    scenario: Scenario
    controller: Controller
    step: ca.Function
    reference: JointReference
    x0: np.ndarray
    mem0: np.ndarray
    p: np.ndarray
    k: np.ndarray

    @property
    def n(self) -> int:
        return self.scenario.model.n

    @property
    def c1(self) -> np.ndarray:
        return self.controller.outer.coefficients

    @property
    def c2(self) -> np.ndarray:
        return self.controller.inner.coefficients


@dataclass
class Trace:
    """Signals at samples k = 0..K (K = steps, or the last sample before divergence)."""

    x: np.ndarray  # (K+1, 5n) plant state
    u: np.ndarray  # (K+1, n) applied voltage
    e: np.ndarray
    i_d: np.ndarray
    i_e: np.ndarray
    v: np.ndarray  # unsaturated voltage
    diverged: bool
    t_end: float  # end of the run, or the time the state diverged
    steps: int  # RK4 steps taken
    wall_s: float


def operators(scenario: Scenario) -> tuple[SampledOperator, SampledOperator]:
    """The outer (λ1) and inner (λ2) operators: the scenario's method, or exact integrals."""
    ctrl, h, samples = scenario.controller, scenario.dt, scenario.steps + 1
    if ctrl.kind == "integer":
        return FilterOperator.integrator(h), FilterOperator.integrator(h)
    lam1, lam2 = ctrl.orders
    return (make_operator(-lam1, h, scenario.operator, samples),
            make_operator(-lam2, h, scenario.operator, samples))


def initial_state(scenario: Scenario, q0: np.ndarray) -> np.ndarray:
    """Rest at static equilibrium holding q0: θ = q + K⁻¹ g(q), i = km⁻¹ g(q).

    ``q0`` is the reference's start plus the scenario's ``simulation.q0_offset``.
    """
    model = scenario.model
    g = np.asarray(derive_plant(model.n).gravity(q0, model.params())).ravel()
    return layout.state(model.n).pack({"q": q0, "qdot": 0.0, "theta": q0 + g / np.asarray(model.K),
                                       "thetadot": 0.0, "i": g / np.asarray(model.km)})


def closed_loop_step(n: int, controller_step: ca.Function) -> ca.Function:
    """Controller at the sample (θ'' exact from the plant state), then one RK4 plant step."""
    plant = derive_plant(n)
    rk4 = rk4_step(plant.ode)
    size = controller_step.size1_in
    x, mem, q_d = ca.MX.sym("x", plant.nx), ca.MX.sym("mem", size(3)), ca.MX.sym("q_d", n)
    p, k = ca.MX.sym("p", layout.plant_params(n).size), ca.MX.sym("k", size(4))
    c1, c2 = ca.MX.sym("c1", size(5)), ca.MX.sym("c2", size(6))
    phi, h = ca.MX.sym("phi", n), ca.MX.sym("h")
    thdd = plant.motor_accel(x, p)  # measured exactly
    u, mem_next, e, i_d, i_e, v = controller_step(x, thdd, q_d, mem, k, c1, c2)
    x_next = rk4(x, u, p, phi, h)
    return ca.Function("closed_loop_step", [x, mem, q_d, p, k, c1, c2, phi, h],
                       [x_next, mem_next, u, e, i_d, i_e, v],
                       ["x", "mem", "q_d", "p", "k", "c1", "c2", "phi", "h"],
                       ["x_next", "mem_next", "u", "e", "i_d", "i_e", "v"])


def controller_parameters(scenario: Scenario) -> np.ndarray:
    """The controller parameter vector k of a scenario: gains, limits, estimated actuator."""
    model, ctrl = scenario.model, scenario.controller
    est = ctrl.estimates
    gains = {"Kp": ctrl.Kp, "Ki": ctrl.Ki, "K1": ctrl.K1, "v_max": ctrl.v_max,
             "accel_tau": ctrl.accel_tau, **{f"{p}_hat": est[p] * np.asarray(getattr(model, p))
                                             for p in ("Jm", "Bm", "K", "km")}}
    return layout.controller_params(model.n).pack(gains)


def build_closed_loop(scenario: Scenario) -> ClosedLoop:
    """Assemble reference, initial state, parameters and the step Function of a scenario."""
    model, ctrl = scenario.model, scenario.controller
    n = model.n
    outer, inner = operators(scenario)
    controller = build_controller(n, outer, inner, ctrl.accel)
    t = np.arange(scenario.steps + 1) * scenario.dt
    ref = circle_reference(model, scenario.circle, t, elbow=scenario.elbow)
    x0 = initial_state(scenario, ref.q[0] + scenario.q0_offset)
    return ClosedLoop(scenario=scenario, controller=controller,
                      step=closed_loop_step(n, controller.step), reference=ref, x0=x0,
                      mem0=controller.initial_memory(layout.state(n).split(x0)["thetadot"]),
                      p=model.params(),
                      k=controller_parameters(scenario))
