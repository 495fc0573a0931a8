"""Inverse kinematics and the circular reference trajectory, with exact derivatives.

Joint references q_d, q_d', q_d'' come from differentiating the inverse-kinematics map
along the task-space path with CasADi's algorithmic differentiation (no finite
differences). Two links: the analytic solution, elbow branch selectable. Any n: the
posture closest to a rest posture that reaches the target (KKT system solved by Newton,
differentiated through the implicit-function theorem).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .dynamics import derive_plant
from .errors import InputError
from .layout import plant_params
from .model import Model


@dataclass(frozen=True)
class Circle:
    """A circle traversed once counter-clockwise at a constant rate, from angle 0."""

    center: tuple[float, float] = (0.8, 1.0)
    radius: float = 0.2
    period: float = 10.0

    def point(self, t: ca.SX | ca.MX | float) -> ca.SX | ca.MX:
        """Task-space target x_d(t) as a CasADi expression of t."""
        a = 2 * np.pi * t / self.period  # starts at angle 0, like the generated reference
        return ca.vertcat(self.center[0] + self.radius * ca.cos(a),
                          self.center[1] + self.radius * ca.sin(a))


def ik_two_link(target: ca.SX | ca.MX, l1: float, l2: float, elbow: int = 1) -> ca.SX | ca.MX:
    """Analytic inverse kinematics of a two-link arm; ``elbow=+1`` gives q2 >= 0."""
    x, y = target[0], target[1]
    c2 = (x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2)
    s2 = elbow * ca.sqrt(1 - c2**2)
    q2 = ca.atan2(s2, c2)
    q1 = ca.atan2(y, x) - ca.atan2(l2 * s2, l1 + l2 * c2)
    return ca.vertcat(q1, q2)


def check_reachable(model: Model, points: np.ndarray, what: str = "trajectory") -> None:
    """Raise :class:`InputError` unless every point (rows of ``points``) is in the workspace."""
    l = np.asarray(model.l)
    r_max = l.sum()
    r_min = max(0.0, 2 * l.max() - r_max)
    dist = np.hypot(points[:, 0], points[:, 1])
    bad = np.flatnonzero((dist > r_max * (1 - 1e-12)) | (dist < r_min * (1 + 1e-12)))
    if bad.size:
        k = bad[0]
        raise InputError(
            None, what,
            f"targets strictly inside the workspace of model '{model.name}' "
            f"({r_min:.4g} m < distance from the base < {r_max:.4g} m)",
            f"point ({points[k, 0]:.4g}, {points[k, 1]:.4g}) at {dist[k]:.4g} m",
        )


@lru_cache(maxsize=8)
def _kkt_solver(n: int) -> ca.Function:
    """Newton solver of the KKT system of min |q - q_rest|^2 s.t. fk(q) = target."""
    plant = derive_plant(n)
    z = ca.SX.sym("z", n + 2)
    target, q_rest = ca.SX.sym("target", 2), ca.SX.sym("q_rest", n)
    p = ca.SX.sym("p", plant_params(n).size)
    q, lam = z[:n], z[n:]
    residual = ca.vertcat(q - q_rest + plant.jacobian(q, p).T @ lam, plant.fk(q, p) - target)
    g = ca.Function("ik_kkt", [z, ca.vertcat(target, q_rest, p)], [residual])
    return ca.rootfinder("ik", "newton", g, {"abstol": 1e-13, "max_iter": 50,
                                             "error_on_fail": True})


def numerical_ik(model: Model, target, q_rest=None, q_guess=None) -> np.ndarray:
    """Joint angles reaching ``target`` that are closest to ``q_rest`` (any number of links)."""
    target = np.asarray(target, dtype=float).reshape(2)
    check_reachable(model, target[None, :], "target")
    q_rest = rest_posture(model, q_rest)
    guess = q_rest if q_guess is None else np.asarray(q_guess, float)
    z = _kkt_solver(model.n)(np.r_[guess, 0.0, 0.0], np.r_[target, q_rest, model.params()])
    return np.asarray(z).ravel()[: model.n]


def rest_posture(model: Model, q_rest=None) -> np.ndarray:
    """The rest posture of the n-link inverse kinematics (default 0.5 rad at every joint)."""
    return np.full(model.n, 0.5) if q_rest is None else np.asarray(q_rest, float).reshape(model.n)


@dataclass(frozen=True)
class JointReference:
    """Sampled joint reference: ``q``, ``qd``, ``qdd`` with shape (N, n), target ``x`` (N, 2)."""

    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


def circle_reference(model: Model, circle: Circle, t, elbow: int = 1, q_rest=None
                     ) -> JointReference:
    """Joint targets along ``circle`` at times ``t``, exact derivatives, angles unwrapped.

    Two links use the analytic inverse kinematics on branch ``elbow``; other chains the
    rest-posture solution of :func:`numerical_ik`, continued from sample to sample.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    ts = ca.MX.sym("t")
    xd = circle.point(ts)
    points = np.asarray(ca.Function("x", [ts], [xd])(t[None, :])).T
    check_reachable(model, points)
    if model.n == 2:
        q = ik_two_link(xd, model.l[0], model.l[1], elbow)
        fun = ca.Function("ref", [ts], [q, ca.jacobian(q, ts), ca.jacobian(ca.jacobian(q, ts), ts)])
        q, qd, qdd = (np.asarray(v).T for v in fun(t[None, :]))
    else:
        q, qd, qdd = _numerical_reference(model, xd, ts, t, rest_posture(model, q_rest))
    return JointReference(t=t, x=points, q=np.unwrap(q, axis=0), qd=qd, qdd=qdd)


def _numerical_reference(model, xd, ts, t, q_rest):
    n = model.n
    z0 = ca.MX.sym("z0", n + 2)
    z = _kkt_solver(n)(z0, ca.vertcat(xd, q_rest, model.params()))
    q = z[:n]
    qd = ca.jacobian(q, ts)
    fun = ca.Function("ref", [ts, z0], [z, qd, ca.jacobian(qd, ts)])
    guess = np.r_[q_rest, 0.0, 0.0]
    out = np.empty((3, t.size, n))
    for k, tk in enumerate(t):  # continuation: each solution seeds the next
        zk, qdk, qddk = fun(tk, guess)
        guess = np.asarray(zk).ravel()
        out[:, k] = guess[:n], np.asarray(qdk).ravel(), np.asarray(qddk).ravel()
    return out[0], out[1], out[2]
