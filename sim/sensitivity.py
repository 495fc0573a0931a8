"""`fracjoint stability sensitivity`: exact derivatives of the margins.

Per joint, the crossover of the decoupled loop gain is the root u* = ln ω_c of
ln|L_j(j e^u; θ)| = 0, found by a CasADi rootfinder; the phase margin is
180° + arg L_j(jω_c; θ). CasADi differentiates both through the rootfinder (the implicit-
function theorem), giving ∂ω_c/∂θ and ∂PM/∂θ for every model and controller parameter at
once. The distance to the stability boundary along each parameter (the smallest relative
change of that parameter alone that changes the MIMO verdict) is found by scanning and
bisection on the argument principle.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from fracjoint.derive.stability import loop_functions, theta_names

from .scenario import Scenario
from .stability import LinearLoop, argument_principle, boundary_distance, linear_loop, margins


def margin_functions(n: int, joint: int) -> ca.Function:
    """``(u0, theta) -> (crossover_rad_s, phase_margin_deg)`` with a rootfinder inside."""
    L = loop_functions(n)["loop"]
    u, theta = ca.SX.sym("u"), ca.SX.sym("theta", L.size1_in(1))
    re, im = L(ca.exp(u), theta)
    residual = ca.Function("crossover", [u, theta], [0.5 * ca.log(re[joint] ** 2 + im[joint] ** 2)])
    rf = ca.rootfinder("crossover_rf", "newton", residual, {"abstol": 1e-14, "max_iter": 60})
    u0, th = ca.MX.sym("u0"), ca.MX.sym("theta", L.size1_in(1))
    ustar = rf(u0, th)
    re_c, im_c = L(ca.exp(ustar), th)
    pm = 180 + ca.atan2(im_c[joint], re_c[joint]) * 180 / ca.pi
    out = ca.vertcat(ca.exp(ustar), pm)
    return ca.Function("margins", [u0, th], [out, ca.jacobian(out, th)], ["u0", "theta"],
                       ["margins", "jacobian"])


def sensitivity(scenario: Scenario, pose: np.ndarray | None = None) -> dict:
    """Margins, their derivatives and the distances to the boundary (JSON report)."""
    loop = linear_loop(scenario, pose)
    names = theta_names(loop.n)
    joints = []
    for j, m in enumerate(margins(loop)):
        if m["crossover_rad_s"] is None:
            joints.append({"joint": j + 1, "crossover_rad_s": None})
            continue
        value, jac = margin_functions(loop.n, j)(math.log(m["crossover_rad_s"]), loop.theta)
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
    return {"stable": argument_principle(loop)[0].stable, "joints": joints,
            "weakest_joint": None if weakest is None else weakest["joint"], "ranked": ranked}


def boundary_distances(loop: LinearLoop, names: list[str]) -> dict[str, float | None]:
    """Per parameter: the relative change (signed, nearest) that changes the MIMO verdict."""
    return {name: boundary_distance(loop, [i]) if loop.theta[i] != 0 else None
            for i, name in enumerate(names)}


def sensitivity_table(report: dict, rows: int = 15) -> str:
    """The ranked table (weakest joint) as Markdown."""
    lines = [f"Joint {report['weakest_joint']} (smallest phase margin). PM change per relative "
             "change of a parameter, θ ∂PM/∂θ; the relative change of that parameter alone that "
             "reaches the MIMO stability boundary.", "",
             "| parameter | value | ∂PM/∂θ [deg/unit] | θ ∂PM/∂θ [deg] | ∂ω_c/∂θ | to boundary |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in report["ranked"][:rows]:
        dist = "-" if r["boundary_distance"] is None else f"{100 * r['boundary_distance']:+.3g}%"
        lines.append(f"| {r['parameter']} | {r['value']:.4g} | {r['d_phase_margin']:.4g} | "
                     f"{r['pm_per_relative_change']:.4g} | {r['d_crossover']:.4g} | {dist} |")
    return "\n".join(lines) + "\n"
