"""Symbolic plant of an n-link planar flexible-joint robot with DC motors, in CasADi.

The link dynamics come from the Lagrangian of a planar serial chain of revolute joints
(relative joint angles, gravity along -y); the actuators follow the paper's (6)-(8) with
the back-EMF on the motor *rate* (the paper prints kb θ in (7); (25) has kb θ'):

    D(q) q'' + C(q, q') q' + g(q) = K (θ - q)
    Jm θ'' + Bm θ' + K (θ - q) = km i
    L i' + R i + kb θ' + φ = u

State ``x = [q, q', θ, θ', i]`` and parameters ``p`` follow :mod:`.layout` (``state`` and
``plant_params``). Every physical parameter is a symbolic input, so one derivation serves
every parameter set; only the number of links needs a new one.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca

from .layout import plant_params, state

_CSE = {"cse": True}


@dataclass(frozen=True)
class ParamSymbols:
    """The symbolic parameter vector ``p`` and named views into it."""

    p: ca.SX
    blocks: dict[str, ca.SX]

    def __getattr__(self, name: str) -> ca.SX:
        try:
            return self.blocks[name]
        except KeyError:
            raise AttributeError(name) from None


def param_symbols(n: int) -> ParamSymbols:
    """One scalar SX symbol per parameter, named like the model file (``l_1``, ``Jm_2``...)."""
    scalars = []
    for b in plant_params(n).blocks:
        scalars += [ca.SX.sym(b.name)] if b.scalar else [ca.SX.sym(f"{b.name}_{j + 1}")
                                                         for j in range(n)]
    p = ca.vertcat(*scalars)
    return ParamSymbols(p, plant_params(n).split(p))


@dataclass(frozen=True)
class Plant:
    """CasADi Functions of the plant for ``n`` links (all with the parameter vector ``p``).

    ``ode(x, u, p, phi) -> xdot``; ``mass(q, p) -> D``; ``coriolis(q, qd, p) -> C`` (the
    Christoffel-symbol matrix, so that D' - 2C is skew); ``coriolis_force(q, qd, p) -> C q'``;
    ``gravity(q, p) -> g``; ``fk(q, p) -> tip (x, y)``; ``jacobian(q, p) -> d tip / dq``;
    ``energy(x, p) ->`` link kinetic + potential + motor kinetic + spring energy;
    ``motor_accel(x, p) -> θ''`` (what the controller measures; independent of u and φ).
    """

    n: int
    ode: ca.Function
    mass: ca.Function
    coriolis: ca.Function
    coriolis_force: ca.Function
    gravity: ca.Function
    fk: ca.Function
    jacobian: ca.Function
    energy: ca.Function
    motor_accel: ca.Function

    @property
    def nx(self) -> int:
        return state(self.n).size


def chain_points(q: ca.SX, l: ca.SX, lc: ca.SX) -> tuple[list[ca.SX], list[ca.SX], ca.SX]:
    """Centres of mass, absolute link angles and the tip position of the planar chain."""
    n = q.numel()
    angle = ca.SX(0)
    joint = ca.SX.zeros(2)
    coms, angles = [], []
    for j in range(n):
        angle = angle + q[j]
        axis = ca.vertcat(ca.cos(angle), ca.sin(angle))
        coms.append(joint + lc[j] * axis)
        angles.append(angle)
        joint = joint + l[j] * axis
    return coms, angles, joint


@lru_cache(maxsize=8)
def derive_plant(n: int) -> Plant:
    """Derive the plant of an ``n``-link chain (cached: one derivation per structure)."""
    if n < 1:
        raise ValueError("a chain needs at least one link")
    P = param_symbols(n)
    q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    th, thd, cur = ca.SX.sym("theta", n), ca.SX.sym("thetad", n), ca.SX.sym("i", n)
    u, phi = ca.SX.sym("u", n), ca.SX.sym("phi", n)
    x = ca.vertcat(q, qd, th, thd, cur)  # the order of layout.STATE_BLOCKS

    coms, angles, tip = chain_points(q, P.l, P.lc)
    D = ca.SX.zeros(n, n)
    potential = ca.SX(0)
    for j in range(n):
        Jv = ca.jacobian(coms[j], q)
        Jw = ca.jacobian(angles[j], q)
        D += P.m[j] * (Jv.T @ Jv) + P.I[j] * (Jw.T @ Jw)
        potential += P.m[j] * P.gravity * coms[j][1]
    D = ca.simplify(D)
    g = ca.gradient(potential, q)

    # Christoffel symbols of the first kind: C[k, j] = sum_i c_ijk qd_i.
    dD = [ca.jacobian(D[:, j], q) for j in range(n)]  # dD[j][k, i] = dD_kj / dq_i
    C = ca.SX.zeros(n, n)
    for k in range(n):
        for j in range(n):
            C[k, j] = 0.5 * sum(
                (dD[j][k, i] + dD[i][k, j] - dD[j][i, k]) * qd[i] for i in range(n)
            )
    Cqd = C @ qd

    spring = P.K * (th - q)
    qdd = ca.solve(D, spring - Cqd - g)
    thdd = (P.km * cur - P.Bm * thd - spring) / P.Jm
    curd = (u - P.R * cur - P.kb * thd - phi) / P.L
    xdot = ca.vertcat(qd, qdd, thd, thdd, curd)

    energy = (0.5 * qd.T @ D @ qd + potential
              + 0.5 * ca.sum1(P.Jm * thd**2) + 0.5 * ca.sum1(P.K * (th - q) ** 2))
    p = P.p
    return Plant(
        n=n,
        ode=ca.Function("plant_ode", [x, u, p, phi], [xdot], ["x", "u", "p", "phi"], ["xdot"],
                        _CSE),
        mass=ca.Function("mass", [q, p], [D], ["q", "p"], ["D"], _CSE),
        coriolis=ca.Function("coriolis", [q, qd, p], [C], ["q", "qd", "p"], ["C"], _CSE),
        coriolis_force=ca.Function("coriolis_force", [q, qd, p], [Cqd], ["q", "qd", "p"], ["Cqd"],
                                   _CSE),
        gravity=ca.Function("gravity", [q, p], [g], ["q", "p"], ["g"], _CSE),
        fk=ca.Function("fk", [q, p], [tip], ["q", "p"], ["tip"], _CSE),
        jacobian=ca.Function("fk_jacobian", [q, p], [ca.jacobian(tip, q)], ["q", "p"], ["J"],
                             _CSE),
        energy=ca.Function("energy", [x, p], [energy], ["x", "p"], ["E"], _CSE),
        motor_accel=ca.Function("motor_accel", [x, p], [thdd], ["x", "p"], ["thdd"], _CSE),
    )


def rk4_step(ode: ca.Function, name: str = "plant_rk4") -> ca.Function:
    """One classical RK4 step ``(x, u, p, phi, h) -> x_next`` with u and phi held (ZOH)."""
    x, u, p, phi = (ca.SX.sym(nm, ode.size1_in(k)) for k, nm in enumerate(ode.name_in()))
    h = ca.SX.sym("h")
    k1 = ode(x, u, p, phi)
    k2 = ode(x + 0.5 * h * k1, u, p, phi)
    k3 = ode(x + 0.5 * h * k2, u, p, phi)
    k4 = ode(x + h * k3, u, p, phi)
    x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [x, u, p, phi, h], [x_next], ["x", "u", "p", "phi", "h"], ["x_next"],
                       _CSE)
