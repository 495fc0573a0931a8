"""`fracjoint stability sensitivity`: exact derivatives of the margins.

Per joint, the crossover of the decoupled loop gain is the root u* = ln ω_c of
ln|L_j(j e^u; θ)| = 0, found by a CasADi rootfinder; the phase margin is
180° + arg L_j(jω_c; θ). CasADi differentiates both through the rootfinder (the implicit-
function theorem), giving ∂ω_c/∂θ and ∂PM/∂θ for every model and controller parameter at
once. The distance to the stability boundary along each parameter (the smallest relative
change of that parameter alone that changes the MIMO verdict) is found by scanning and
bisection on the argument principle, then made exact by Newton on Δ(jω) = 0, which also
gives its derivatives with respect to every parameter (implicit-function theorem).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.layout import Structure
from fracjoint.derive.stability import loop_functions

from ..core.scenario import Scenario
from .stability import (
    LinearLoop,
    boundary_distance,
    frequency_grid,
    frequency_response,
    linear_loop,
    margins,
    mimo_zeros,
)


@lru_cache(maxsize=16)
def crossover_margin(structure: Structure | int, joint: int) -> ca.Function:
    """``(u0, theta) -> [crossover_rad_s, phase_margin_deg]``: Newton on ln|L_j(j e^u)| = 0
    from u0, then PM = arg(-L_j) in (-180°, 180°]; differentiable through the rootfinder.

    Parameters
    ----------
    structure : Structure or int
        The chain, or its number of links (planar).
    joint : int
        The joint, from 0.

    Returns
    -------
    casadi.Function
        ``(u0, theta) -> margins``: the crossover ω_c (rad/s) and the phase margin (degrees).
    """
    L = loop_functions(structure)["loop"]
    u, theta = ca.SX.sym("u"), ca.SX.sym("theta", L.size1_in(1))
    re, im = L(ca.exp(u), theta)
    residual = ca.Function("crossover", [u, theta], [0.5 * ca.log(re[joint] ** 2 + im[joint] ** 2)])
    rf = ca.rootfinder("crossover_rf", "newton", residual, {"abstol": 1e-14, "max_iter": 60})
    u0, th = ca.MX.sym("u0"), ca.MX.sym("theta", L.size1_in(1))
    ustar = rf(u0, th)
    re_c, im_c = L(ca.exp(ustar), th)
    pm = ca.atan2(-im_c[joint], -re_c[joint]) * 180 / ca.pi
    return ca.Function("crossover_margin", [u0, th], [ca.vertcat(ca.exp(ustar), pm)],
                       ["u0", "theta"], ["margins"])


def margin_functions(structure: Structure | int, joint: int) -> ca.Function:
    """``(u0, theta) -> (margins, jacobian)``: :func:`crossover_margin` and its derivative
    with respect to every entry of θ.

    Parameters
    ----------
    structure : Structure or int
        The chain, or its number of links (planar).
    joint : int
        The joint, from 0.

    Returns
    -------
    casadi.Function
        ``(u0, theta) -> (margins, jacobian)``: [ω_c (rad/s), PM (degrees)] and their 2 x len θ
        Jacobian.
    """
    u0, th = ca.MX.sym("u0"), ca.MX.sym("theta", crossover_margin(structure, joint).size1_in(1))
    out = crossover_margin(structure, joint)(u0, th)
    return ca.Function("margins", [u0, th], [out, ca.jacobian(out, th)], ["u0", "theta"],
                       ["margins", "jacobian"])


def sensitivity(scenario: Scenario, pose: np.ndarray | None = None) -> dict:
    """Margins, their derivatives and the distances to the boundary (JSON report).

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    pose : ndarray or None
        The operating pose q* (rad, length n); None: the reference at t = 0.

    Returns
    -------
    dict
        ``stable`` (the MIMO verdict), ``joints`` (per joint ``crossover_rad_s``,
        ``phase_margin_deg``, ``d_crossover`` and ``d_phase_margin`` by parameter name; only
        ``crossover_rad_s`` = None without a crossover), ``weakest_joint`` (from 1, None
        without a crossover), ``ranked`` (the weakest joint's parameters by
        |θ ∂PM/∂θ|, with their ``boundary_distance``) and ``boundary`` (per parameter whose
        distance Newton made exact: ``omega_rad_s`` and ``d_distance``).
    """
    loop = linear_loop(scenario, pose)
    names = layout.loop_params(loop.structure).names()
    joints = []
    for j, m in enumerate(margins(loop)):
        if m["crossover_rad_s"] is None:
            joints.append({"joint": j + 1, "crossover_rad_s": None})
            continue
        value, jac = margin_functions(loop.structure, j)(math.log(m["crossover_rad_s"]), loop.theta)
        value, jac = np.asarray(value).ravel(), np.asarray(jac)
        joints.append({
            "joint": j + 1, "crossover_rad_s": float(value[0]),
            "phase_margin_deg": (float(value[1]) + 180.0) % 360.0 - 180.0,
            "d_crossover": dict(zip(names, jac[0].tolist(), strict=True)),
            "d_phase_margin": dict(zip(names, jac[1].tolist(), strict=True)),
        })
    weakest = min((j for j in joints if j.get("phase_margin_deg") is not None),
                  key=lambda j: j["phase_margin_deg"], default=None)
    distances = boundary_distances(loop, names)
    gradients = {}
    for i, name in enumerate(names):
        if distances[name] is not None:
            exact = refine_boundary(loop, i, distances[name])
            if exact is not None:
                distances[name] = exact["t"]
                gradients[name] = {"omega_rad_s": exact["omega"],
                                   "d_distance": dict(zip(names, exact["gradient"].tolist(),
                                                          strict=True))}
    ranked = []
    if weakest is not None:
        for i, name in enumerate(names):
            v = loop.theta[i]
            ranked.append({"parameter": name, "value": float(v),
                           "d_phase_margin": weakest["d_phase_margin"][name],
                           "pm_per_relative_change": weakest["d_phase_margin"][name] * v,
                           "d_crossover": weakest["d_crossover"][name],
                           "boundary_distance": distances[name]})
        ranked.sort(key=lambda r: -abs(r["pm_per_relative_change"]))
    return {"stable": mimo_zeros(loop).stable, "joints": joints,
            "weakest_joint": None if weakest is None else weakest["joint"], "ranked": ranked,
            "boundary": gradients}


def boundary_distances(loop: LinearLoop, names: list[str]) -> dict[str, float | None]:
    """Per parameter: the relative change (signed, nearest) that changes the MIMO verdict.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    names : list of str
        The names of θ's entries, in order (:func:`fracjoint.derive.layout.loop_params`).

    Returns
    -------
    dict of str to float or None
        Per name the signed relative change (:func:`~.stability.boundary_distance`); None
        where the parameter is zero or no change within -99% .. +1000% reaches the boundary.
    """
    return {name: boundary_distance(loop, [i]) if loop.theta[i] != 0 else None
            for i, name in enumerate(names)}


def boundary_function(structure: Structure | int, i: int, crossing_at_zero: bool) -> ca.Function:
    """``(z0, theta) -> (t, omega, dt/dtheta)`` on the MIMO boundary along θ_i.

    Scaling θ_i by (1 + t) moves a zero of Δ onto the imaginary axis at ω: Δ(jω) = 0, two
    real equations in z = (ln ω, t) solved by Newton, or for a real zero crossing at s = 0
    one equation Re Δ(0) = 0 in t. The implicit-function theorem (CasADi differentiating
    through the rootfinder) gives the derivative of the distance t with respect to every
    parameter.

    Parameters
    ----------
    structure : Structure or int
        The chain, or its number of links (planar).
    i : int
        The position of the parameter in θ.
    crossing_at_zero : bool
        Solve for a real zero crossing at s = 0 (one unknown, t) instead of a pair crossing
        at jω (two unknowns, ln ω and t).

    Returns
    -------
    casadi.Function
        ``(z0, theta) -> (t, omega, dt_dtheta)``: z0 the initial guess ([t] or [ln ω, t]);
        the distance t, ω (rad/s; 0 at s = 0) and the 1 x len θ gradient of t.
    """
    delta = loop_functions(structure)["delta"]
    size = delta.size1_in(1)
    th = ca.SX.sym("theta", size)
    scale = ca.SX.ones(size)
    if crossing_at_zero:
        t = ca.SX.sym("t")
        scale[i] = 1 + t
        re, _ = delta(1e-9, th * scale)
        z, residual, omega = t, re, ca.SX(0)
    else:
        z = ca.SX.sym("z", 2)
        scale[i] = 1 + z[1]
        re, im = delta(ca.exp(z[0]), th * scale)
        residual, omega = ca.vertcat(re, im), ca.exp(z[0])
    # an iterate that leaves the domain (a parameter scaled below zero) evaluates to NaN:
    # Newton then fails and the bisection value stands (refine_boundary), so CasADi's
    # warning about it is not shown
    rf = ca.rootfinder("boundary", "newton", ca.Function("r", [z, th], [residual]),
                       {"abstol": 1e-10, "max_iter": 80, "show_eval_warnings": False})
    z0, thm = ca.MX.sym("z0", z.numel()), ca.MX.sym("theta", size)
    zs = rf(z0, thm)
    t_star = zs[-1]
    w_star = ca.Function("w", [z, th], [omega])(zs, thm)
    return ca.Function("boundary", [z0, thm], [t_star, w_star, ca.jacobian(t_star, thm)],
                       ["z0", "theta"], ["t", "omega", "dt_dtheta"])


def refine_boundary(loop: LinearLoop, i: int, t_guess: float) -> dict | None:
    """Exact boundary distance along θ_i near ``t_guess``, with its gradient.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    i : int
        The position of the parameter in θ.
    t_guess : float
        The relative change found by bisection (:func:`boundary_distances`).

    Returns
    -------
    dict or None
        ``t``, ``omega`` (rad/s) and ``gradient`` (ndarray, ∂t/∂θ); None when Newton fails or
        lands more than 0.1% (relative) from ``t_guess``.
    """
    th_b = loop.theta.copy()
    th_b[i] *= 1 + t_guess
    th_off = loop.theta.copy()
    th_off[i] *= 1 + 1.05 * t_guess
    w = frequency_grid()
    on = np.abs(frequency_response(LinearLoop(loop.structure, th_b), "delta", w))
    off = np.abs(frequency_response(LinearLoop(loop.structure, th_off), "delta", w))
    k = int(np.argmin(on / off))  # the zero on the axis shows as a deep dip
    at_zero = k == 0
    f = boundary_function(loop.structure, i, at_zero)
    z0 = [t_guess] if at_zero else [math.log(w[k]), t_guess]
    try:
        t, omega, grad = f(z0, loop.theta)
    except RuntimeError:
        return None
    t = float(t)
    if abs(t - t_guess) > 1e-3 * abs(t_guess):
        return None  # Newton found another boundary point: keep the bisection value only
    return {"t": t, "omega": float(omega), "gradient": np.asarray(grad).ravel()}


def sensitivity_table(report: dict, rows: int = 15) -> str:
    """The ranked table (weakest joint) as Markdown.

    Parameters
    ----------
    report : dict
        A result of :func:`sensitivity`.
    rows : int
        The most parameters shown.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    lines = [f"Joint {report['weakest_joint']} (smallest decoupled phase margin: the joint's "
             "loop taken alone). PM change per relative change of a parameter, θ ∂PM/∂θ; the "
             "relative change of that parameter alone that reaches the MIMO stability "
             "boundary.", "",
             "| parameter | value | ∂PM/∂θ [deg/unit] | θ ∂PM/∂θ [deg] | ∂ω_c/∂θ | to boundary |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in report["ranked"][:rows]:
        dist = "-" if r["boundary_distance"] is None else f"{100 * r['boundary_distance']:+.3g}%"
        lines.append(f"| {r['parameter']} | {r['value']:.4g} | {r['d_phase_margin']:.4g} | "
                     f"{r['pm_per_relative_change']:.4g} | {r['d_crossover']:.4g} | {dist} |")
    return "\n".join(lines) + "\n"
