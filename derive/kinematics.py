"""Inverse kinematics and the reference trajectories, with exact derivatives.

Joint references q_d, q_d', q_d'' come from differentiating the inverse-kinematics map
along the task-space path with CasADi's algorithmic differentiation (no finite
differences). Two planar links: the analytic solution, elbow branch selectable. Any other
chain, planar or spatial: the posture closest to a rest posture whose tip reaches the
target (KKT system solved by Newton, differentiated through the implicit-function
theorem). A :class:`JointPath` is a joint-space reference and needs no inverse kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .dynamics import derive_plant
from .errors import InputError
from .layout import Structure, as_structure, plant_params

CONTINUATION_DEPTH = 10  # halvings of a step the continuation may take where Newton fails
KKT_TOLERANCE = 1e-9  # residual of a converged inverse kinematics (Newton stops at 1e-13)


@dataclass(frozen=True)
class Circle:
    """A circle traversed once counter-clockwise at a constant rate, from angle 0.

    Planar: ``center`` has 2 entries. Spatial: 3, and the circle lies in the plane through
    ``center`` normal to ``normal``, starting along :meth:`axes` ``[0]``.
    """

    center: tuple[float, ...] = (0.8, 1.0)
    radius: float = 0.2
    period: float = 10.0
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Orthonormal in-plane axes (u, v), u × v along the normal; x and y for normal z."""
        if len(self.center) == 2:
            return np.array([1.0, 0.0]), np.array([0.0, 1.0])
        n = np.asarray(self.normal, float) / np.linalg.norm(self.normal)
        e = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = e - (e @ n) * n
        u /= np.linalg.norm(u)
        return u, np.cross(n, u)

    def point(self, t: ca.SX | ca.MX | float) -> ca.SX | ca.MX:
        """Task-space target x_d(t) as a CasADi expression of t."""
        a = 2 * np.pi * t / self.period  # starts at angle 0, like the generated reference
        u, v = self.axes()
        return ca.DM(self.center) + self.radius * (ca.cos(a) * ca.DM(u) + ca.sin(a) * ca.DM(v))


@dataclass(frozen=True)
class JointPath:
    """A joint-space reference q_d = q0 + amplitude (1 - cos(2π t / period)) / 2: it starts
    at rest at q0 and swings to q0 + amplitude and back once per period."""

    q0: tuple[float, ...]
    amplitude: tuple[float, ...]
    period: float = 10.0

    def angles(self, t: ca.SX | ca.MX) -> ca.SX | ca.MX:
        swing = (1 - ca.cos(2 * np.pi * t / self.period)) / 2
        return ca.DM(self.q0) + ca.DM(self.amplitude) * swing


Trajectory = Circle | JointPath


def ik_two_link(target: ca.SX | ca.MX, l1: float, l2: float, elbow: int = 1) -> ca.SX | ca.MX:
    """Analytic inverse kinematics of a two-link arm; ``elbow=+1`` gives q2 >= 0."""
    x, y = target[0], target[1]
    c2 = (x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2)
    s2 = elbow * ca.sqrt(1 - c2**2)
    q2 = ca.atan2(s2, c2)
    q1 = ca.atan2(y, x) - ca.atan2(l2 * s2, l1 + l2 * c2)
    return ca.vertcat(q1, q2)


def check_reachable(model, points: np.ndarray, what: str = "trajectory") -> None:
    """Raise :class:`InputError` unless every point (rows of ``points``) is in the workspace
    of a planar model (spatial chains are checked by their inverse kinematics)."""
    if model.structure.kind != "planar":
        return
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
def kkt_residual(structure: Structure | int) -> ca.Function:
    """``(z, target, q_rest, p) -> r``: the KKT system of min |q - q_rest|² s.t. fk(q) = target,
    z = [q, λ] (layout :func:`~.layout.reference_state` without q_rest)."""
    s = as_structure(structure)
    plant, n, d = derive_plant(s), s.n, s.task_dim
    z, target = ca.SX.sym("z", n + d), ca.SX.sym("target", d)
    q_rest, p = ca.SX.sym("q_rest", n), ca.SX.sym("p", plant_params(s).size)
    q, lam = z[:n], z[n:]
    residual = ca.vertcat(q - q_rest + plant.jacobian(q, p).T @ lam, plant.fk(q, p) - target)
    return ca.Function("ik_kkt", [z, target, q_rest, p], [residual])


@lru_cache(maxsize=8)
def packed_kkt_residual(structure: Structure) -> ca.Function:
    """:func:`kkt_residual` as ``(z, [target, q_rest, p]) -> r``: one parameter vector, as
    rootfinders and folded Newton steps take it."""
    r = kkt_residual(structure)
    z = ca.SX.sym("z", r.size1_in(0))
    args = [ca.SX.sym(r.name_in(k), r.size1_in(k)) for k in (1, 2, 3)]
    return ca.Function("ik_kkt", [z, ca.vertcat(*args)], [r(z, *args)])


@lru_cache(maxsize=8)
def _kkt_solver(structure: Structure) -> ca.Function:
    """Newton solver of :func:`kkt_residual` for z, given (target, q_rest, p)."""
    return ca.rootfinder("ik", "newton", packed_kkt_residual(structure),
                         {"abstol": 1e-13, "max_iter": 50, "error_on_fail": False})


def numerical_ik(model, target, q_rest=None, q_guess=None) -> np.ndarray:
    """Joint angles reaching ``target`` that are closest to ``q_rest`` (any chain)."""
    s, p = model.structure, model.params()
    target = np.asarray(target, dtype=float).reshape(s.task_dim)
    check_reachable(model, target[None, :], "target")
    q_rest = rest_posture(model, q_rest)
    guess = q_rest if q_guess is None else np.asarray(q_guess, float)
    z = np.asarray(_kkt_solver(s)(np.r_[guess, np.zeros(s.task_dim)],
                                  np.r_[target, q_rest, p])).ravel()
    if not np.linalg.norm(np.asarray(kkt_residual(s)(z, target, q_rest, p))) <= KKT_TOLERANCE:
        raise InputError(None, "target", f"targets the tip of model '{model.name}' can reach "
                         "(the inverse kinematics did not converge)",
                         np.round(target, 6).tolist())
    return z[: model.n]


def rest_posture(model, q_rest=None) -> np.ndarray:
    """The rest posture of the numerical inverse kinematics (default 0.5 rad at every joint)."""
    return np.full(model.n, 0.5) if q_rest is None else np.asarray(q_rest, float).reshape(model.n)


@dataclass(frozen=True)
class JointReference:
    """Sampled joint reference: ``q``, ``qd``, ``qdd`` with shape (N, n), target ``x`` (N, d).

    ``seed`` is (t, z) of the last sample of a numerical inverse kinematics (None otherwise):
    the next piece of a long reference continues from it.
    """

    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    seed: tuple[float, np.ndarray] | None = None


def joint_reference(model, trajectory: Trajectory, t, elbow: int = 1, q_rest=None,
                    seed: tuple[float, np.ndarray] | None = None) -> JointReference:
    """Joint targets of ``trajectory`` at times ``t`` with exact derivatives; the task-space
    target ``x`` of a joint path is its tip position. ``seed``: see :func:`circle_reference`."""
    if isinstance(trajectory, Circle):
        return circle_reference(model, trajectory, t, elbow, q_rest, seed)
    t = np.atleast_1d(np.asarray(t, dtype=float))
    q, qd, qdd, x = (np.asarray(v).T for v in _path_function(trajectory, model.structure)(
        t[None, :], model.params()))
    return JointReference(t=t, x=x, q=q, qd=qd, qdd=qdd)


@lru_cache(maxsize=16)
def _path_function(path: JointPath, structure: Structure) -> ca.Function:
    """``(t, p) -> (q, q', q'', tip)`` of a joint path (built once: analyses call it often)."""
    ts, p = ca.SX.sym("t"), ca.SX.sym("p", plant_params(structure).size)
    q = path.angles(ts)
    qd = ca.jacobian(q, ts)
    tip = derive_plant(structure).fk(q, p)
    return ca.Function("ref", [ts, p], [q, qd, ca.jacobian(qd, ts), tip])


@lru_cache(maxsize=16)
def _circle_functions(circle: Circle, l1: float | None = None, l2: float | None = None,
                      elbow: int = 1) -> tuple[ca.Function, ca.Function | None]:
    """``t -> x_d`` of a circle and, with link lengths, ``t -> (q, q', q'')`` of two planar
    links by the analytic inverse kinematics (built once: analyses call them often)."""
    ts = ca.SX.sym("t")
    xd = circle.point(ts)
    if l1 is None:
        return ca.Function("x", [ts], [xd]), None
    q = ik_two_link(xd, l1, l2, elbow)
    qd = ca.jacobian(q, ts)
    return ca.Function("x", [ts], [xd]), ca.Function("ref", [ts], [q, qd, ca.jacobian(qd, ts)])


def circle_reference(model, circle: Circle, t, elbow: int = 1, q_rest=None,
                     seed: tuple[float, np.ndarray] | None = None) -> JointReference:
    """Joint targets along ``circle`` at times ``t``, exact derivatives, angles unwrapped.

    Two planar links use the analytic inverse kinematics on branch ``elbow``; other chains
    the rest-posture solution of :func:`numerical_ik`, continued from sample to sample and
    from ``seed`` (the previous piece's :attr:`JointReference.seed`) when given.
    """
    s = model.structure
    if len(circle.center) != s.task_dim:
        raise InputError(None, "trajectory.center", f"{s.task_dim} coordinates for the "
                         f"{s.kind} model '{model.name}'", list(circle.center))
    t = np.atleast_1d(np.asarray(t, dtype=float))
    two_link = s == Structure("planar", 2)
    lengths = (float(model.l[0]), float(model.l[1]), elbow) if two_link else ()
    point, ref = _circle_functions(circle, *lengths)
    points = np.asarray(point(t[None, :])).T
    check_reachable(model, points)
    if ref is not None:
        q, qd, qdd = (np.asarray(v).T for v in ref(t[None, :]))
    else:
        ts = ca.MX.sym("t")
        xd = circle.point(ts)
        q, qd, qdd, seed = _numerical_reference(model, xd, ts, t, points,
                                                rest_posture(model, q_rest), seed)
    return JointReference(t=t, x=points, q=np.unwrap(q, axis=0), qd=qd, qdd=qdd,
                          seed=None if two_link else seed)


def _numerical_reference(model, xd, ts, t, points, q_rest, seed):
    n, d = model.n, model.structure.task_dim
    z0 = ca.MX.sym("z0", n + d)
    z = _kkt_solver(model.structure)(z0, ca.vertcat(xd, q_rest, model.params()))
    q = z[:n]
    qd = ca.jacobian(q, ts)
    miss = ca.norm_2(kkt_residual(model.structure)(z, xd, q_rest, model.params()))
    ref = ca.Function("ref", [ts, z0], [z, qd, ca.jacobian(qd, ts), miss])

    def fun(tk, guess):  # Newton that stopped short counts as a failure
        zk, qdk, qddk, r = ref(tk, guess)
        if not float(r) <= KKT_TOLERANCE:
            raise RuntimeError("the inverse kinematics did not converge")
        return zk, qdk, qddk

    t_prev, guess = seed if seed is not None else (None, np.r_[q_rest, np.zeros(d)])
    out = np.empty((3, t.size, n))

    def solve(tk, guess, t_prev, depth=0):
        """The solution at tk from the one at t_prev, through midpoints where Newton fails."""
        try:
            return fun(tk, guess)
        except RuntimeError:
            if t_prev is None or depth == CONTINUATION_DEPTH:
                raise
            mid = 0.5 * (t_prev + tk)
            z_mid = np.asarray(solve(mid, guess, t_prev, depth + 1)[0]).ravel()
            return solve(tk, z_mid, mid, depth + 1)

    for k, tk in enumerate(t):  # continuation: each solution seeds the next
        try:
            zk, qdk, qddk = solve(tk, guess, t_prev)
        except RuntimeError:
            raise InputError(None, "trajectory", f"targets the tip of model '{model.name}' can "
                             "reach (the inverse kinematics did not converge)",
                             np.round(points[k], 6).tolist()) from None
        guess, t_prev = np.asarray(zk).ravel(), tk
        out[:, k] = guess[:n], np.asarray(qdk).ravel(), np.asarray(qddk).ravel()
    return out[0], out[1], out[2], (t_prev, guess)
