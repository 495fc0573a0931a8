"""The CasADi Functions fracjoint emits as C for an n-link model.

All are SX (flat, allocation-free C), named with the ``fj_`` prefix; parameters are inputs,
so the sources depend on the model's structure (its number of links) only.
"""

from __future__ import annotations

import casadi as ca

from fracjoint.derive import layout
from fracjoint.derive.controller import ACCEL_SOURCES, controller_core
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.kinematics import ik_two_link

IK_ITERATIONS = 30  # Newton steps of the n-link reference (quadratic convergence)


def _renamed(f: ca.Function, name: str) -> ca.Function:
    args = f.sx_in()
    return ca.Function(name, args, f.call(args), f.name_in(), f.name_out(), {"cse": True})


def reference_function(n: int) -> ca.Function:
    """``fj_reference(t, traj, z_guess, p) -> (q_d, x_d, z)``: the circle's joint target.

    ``traj = [cx, cy, radius, period, elbow]``. Two links: analytic inverse kinematics on
    the elbow branch (``z`` passes through). Otherwise ``z = [q, λ, q_rest]`` and q_d is the
    rest-posture solution of :func:`fracjoint.derive.kinematics.numerical_ik`, by a fixed
    number of Newton steps on its KKT system seeded with the previous sample's ``z``. Angles
    are not unwrapped here; the harness does that sample by sample.
    """
    plant = derive_plant(n)
    t, traj = ca.SX.sym("t"), ca.SX.sym("traj", layout.trajectory_params().size)
    z0 = ca.SX.sym("z_guess", layout.reference_state(n).size)
    p = ca.SX.sym("p", layout.plant_params(n).size)
    c = layout.trajectory_params().split(traj)
    a = 2 * ca.pi * t / c["period"]
    x_d = ca.vertcat(c["center"][0] + c["radius"] * ca.cos(a),
                     c["center"][1] + c["radius"] * ca.sin(a))
    if n == 2:
        l = layout.plant_params(n).split(p)["l"]
        q_d = ca.if_else(c["elbow"] > 0, ik_two_link(x_d, l[0], l[1], 1),
                         ik_two_link(x_d, l[0], l[1], -1))
        z = z0
    else:
        zs, target, rest = ca.SX.sym("z", n + 2), ca.SX.sym("target", 2), ca.SX.sym("rest", n)
        q, lam = zs[:n], zs[n:]
        G = ca.vertcat(q - rest + plant.jacobian(q, p).T @ lam, plant.fk(q, p) - target)
        newton = ca.Function("newton", [zs, target, rest, p],
                             [zs - ca.solve(ca.jacobian(G, zs), G)])
        zl = layout.reference_state(n)
        q_rest, z = z0[zl.slice("q_rest")], z0[: zl.offset("q_rest")]
        for _ in range(IK_ITERATIONS):
            z = newton(z, x_d, q_rest, p)
        q_d, z = z[:n], ca.vertcat(z, q_rest)
    return ca.Function("fj_reference", [t, traj, z0, p], [q_d, x_d, z],
                       ["t", "traj", "z_guess", "p"], ["q_d", "x_d", "z"], {"cse": True})


def model_functions(n: int) -> list[ca.Function]:
    """Every Function of the generated sources, in a fixed order."""
    plant = derive_plant(n)
    functions = [
        _renamed(plant.ode, "fj_plant_ode"),
        _renamed(rk4_step(plant.ode), "fj_plant_rk4"),
        _renamed(plant.motor_accel, "fj_motor_accel"),
        _renamed(plant.fk, "fj_fk"),
        _renamed(plant.jacobian, "fj_fk_jacobian"),
    ]
    functions += [_renamed(controller_core(n, accel), f"fj_controller_{accel}")
                  for accel in ACCEL_SOURCES]
    functions.append(reference_function(n))
    return functions
