"""Stability of the linearised fractional loop: argument principle, Matignon, margins.

Built on :mod:`fracjoint.derive.stability` (Δ(jω) and the loop gains as CasADi Functions):

- the argument principle on the principal sheet counts the zeros of Δ in Re s >= 0 from the
  winding of Δ(jω), for any real orders: Z = d/2 - Δarg/π, with d = n (5 + λ1 + λ2) the
  degree of Δ's leading term (positive real coefficient det(D) Π Jm L) and Δarg the change of
  arg Δ(jω) from ω = 0 to ∞;
- Matignon's condition for commensurate orders λ = p/m: with w = s^(1/m), Δ(s) Π P_j(s) is
  a polynomial in w, stable iff all its roots have |arg w| > π/(2m) (the extra factors P_j
  are the stable motor polynomials, so the count is unchanged);
- per joint, the decoupled loop gain L_j(jω): crossover where |L_j| = 1, phase margin
  180° + arg L_j there (the smallest over all crossovers).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from fractions import Fraction

import casadi as ca
import numpy as np
from numpy.polynomial import Polynomial

from fracjoint.codegen.build import compile_functions
from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant
from fracjoint.derive.errors import EnvironmentFailure
from fracjoint.derive.stability import det, loop_functions

from ..core.scenario import Scenario
from .margins import coupled_loop, coupled_margins, loop_theta, scenario_floors, slowest_rate

W_MIN, W_MAX, POINTS = 1e-6, 1e7, 1500
WINDING_POINTS = 500  # the winding's first grid: refinement adds points where the phase turns


@dataclass(frozen=True)
class LinearLoop:
    """The numbers θ of a scenario's linearised loop (layout :func:`layout.loop_params`)."""

    structure: layout.Structure
    theta: np.ndarray

    @property
    def n(self) -> int:
        return self.structure.n

    @property
    def parts(self) -> dict:
        """Named views into θ: ``p``, ``k``, ``lambda1``, ``lambda2``, ``q``."""
        return layout.loop_params(self.structure).split(self.theta)

    @property
    def pose(self) -> np.ndarray:
        """The operating pose q*."""
        return self.parts["q"]

    @property
    def lambdas(self) -> tuple[float, float]:
        parts = self.parts
        return float(parts["lambda1"]), float(parts["lambda2"])


def linear_loop(scenario: Scenario, pose: np.ndarray | None = None) -> LinearLoop:
    """θ for a scenario about ``pose`` (default: the trajectory's start pose).

    Parameters
    ----------
    scenario : Scenario
        The model, the controller's parameters and its orders.
    pose : ndarray or None
        The link angles q* (rad, length n) of the operating point; None: the reference at
        t = 0.

    Returns
    -------
    LinearLoop
        The structure and θ.
    """
    theta = loop_theta(scenario, pose)
    return LinearLoop(scenario.model.structure, theta)


_evaluators: dict[layout.Structure, dict] = {}
_lock = threading.Lock()


def evaluators(structure: layout.Structure) -> dict[str, ca.Function]:
    """``delta``, ``delta_joint``, ``loop`` and ``both`` (Δ and the loop gains in one pass
    over their shared terms) of a structure, as Functions of (w, θ): compiled C where a
    compiler exists (the CasADi expressions through its code generator, content-hashed in
    the build cache), else the CasADi virtual machine; made once per process.

    Parameters
    ----------
    structure : Structure
        The chain (:class:`fracjoint.derive.layout.Structure`).

    Returns
    -------
    dict of str to casadi.Function
        The four Functions by name, each returning (re, im).
    """
    with _lock:
        if structure not in _evaluators:
            fs = dict(loop_functions(structure))
            w, theta = ca.SX.sym("w"), ca.SX.sym("theta", fs["delta"].size1_in(1))
            fs["both"] = ca.Function("delta_and_loop", [w, theta],
                                     [*fs["delta"](w, theta), *fs["loop"](w, theta)],
                                     {"cse": True})
            try:
                name = f"fj_linear_loop_{structure.kind}_{structure.n}"
                lib = str(compile_functions(list(fs.values()), name))
                fs = {key: ca.external(f.name(), lib) for key, f in fs.items()}
            except EnvironmentFailure:
                pass
            _evaluators[structure] = {"scalar": fs, "mapped": {}}
        return _evaluators[structure]["scalar"]


def mapped(structure: layout.Structure, name: str, size: int) -> ca.Function:
    """:func:`evaluators` ``[name]`` mapped over ``size`` frequencies (kept per size).

    Parameters
    ----------
    structure : Structure
        The chain.
    name : str
        ``"delta"``, ``"delta_joint"``, ``"loop"`` or ``"both"``.
    size : int
        The number of frequencies per call.

    Returns
    -------
    casadi.Function
        The Function of (w as a 1 x size row, θ).
    """
    evaluators(structure)
    kept = _evaluators[structure]["mapped"]
    f = kept.get((name, size))
    if f is None:
        f = _evaluators[structure]["scalar"][name].map(size)
        if len(kept) < 64:  # refinement passes bring a few sizes each
            kept[(name, size)] = f
    return f


def frequency_response(loop: LinearLoop, name: str, w: np.ndarray) -> np.ndarray:
    """Complex values of ``delta`` (shape (N,)) or ``delta_joint``/``loop`` (shape (n, N)).

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    name : str
        ``"delta"``, ``"delta_joint"`` or ``"loop"``.
    w : ndarray
        The frequencies ω (rad/s), one-dimensional.

    Returns
    -------
    ndarray
        Complex, shape (N,) for ``delta`` (scaled by (1 + ω²)^(-d/2): same zeros and phase),
        else (n, N).
    """
    f = mapped(loop.structure, name, w.size)
    re, im = f(w[None, :], loop.theta)
    out = np.asarray(re) + 1j * np.asarray(im)
    return out.ravel() if name == "delta" else out


@dataclass(frozen=True)
class Winding:
    """Zeros of Δ in the closed right half-plane from the argument principle."""

    unstable_roots: int
    raw: float  # the count before rounding (an integer up to numerical error)

    @property
    def stable(self) -> bool:
        return self.unstable_roots == 0


def frequency_grid(points: int = POINTS) -> np.ndarray:
    """Log-spaced frequencies from W_MIN to W_MAX.

    Parameters
    ----------
    points : int
        The number of frequencies.

    Returns
    -------
    ndarray
        ω (rad/s), increasing.
    """
    return np.logspace(math.log10(W_MIN), math.log10(W_MAX), points)


def winding(values: np.ndarray, degree: float) -> np.ndarray:
    """Z = d/2 - Δarg/π from Δ(jω) from W_MIN to W_MAX (frequencies along the last axis).

    Parameters
    ----------
    values : ndarray
        Δ(jω) on an increasing grid from W_MIN to W_MAX, frequencies along the last axis.
    degree : float
        d, the degree of Δ's leading term (n (5 + λ1 + λ2) for the MIMO Δ).

    Returns
    -------
    ndarray
        Z (an integer up to numerical error), one per leading index of ``values``.
    """
    phase = np.unwrap(np.angle(values), axis=-1)
    # beyond the grid the leading term takes over: arg -> degree π/2 (mod 2π)
    tail = np.angle(np.exp(1j * (degree * np.pi / 2 - phase[..., -1])))
    head = np.angle(values[..., 0])  # Δ(0) is real: the phase at ω -> 0 is 0 or π
    start = np.where(np.abs(head) < np.pi / 2, 0.0, np.pi * np.sign(head))
    change = phase[..., -1] + tail - (phase[..., 0] - head + start)
    return degree / 2 - change / np.pi


def count(raw: float) -> Winding:
    """The winding count ``raw`` rounded to a number of zeros.

    Parameters
    ----------
    raw : float
        Z before rounding (:func:`winding`).

    Returns
    -------
    Winding
        The rounded count, with ``raw`` kept.
    """
    return Winding(unstable_roots=round(float(raw)), raw=float(raw))


def refined_response(loop: LinearLoop, name: str, passes: int = 6
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Δ(jω) on a grid refined wherever the phase moves more than π/4 between points.

    Near the stability boundary a zero sits close to the axis and the phase turns by almost
    π within a narrow band; unrefined, the unwrap could take the turn the wrong way.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    name : str
        ``"delta"`` or ``"delta_joint"`` (:func:`frequency_response`).
    passes : int
        The most refinement passes.

    Returns
    -------
    tuple of ndarray
        (ω in rad/s, increasing; the values along the last axis).
    """
    w = frequency_grid(WINDING_POINTS)
    values = frequency_response(loop, name, w)
    for _ in range(passes):
        step = np.abs(np.diff(np.unwrap(np.angle(values), axis=-1), axis=-1))
        rough = np.flatnonzero(np.max(step.reshape(-1, step.shape[-1]), axis=0) > np.pi / 4)
        if rough.size == 0:
            break
        extra = np.concatenate([np.geomspace(w[k], w[k + 1], 18)[1:-1] for k in rough])
        w_new = np.concatenate([w, extra])
        order = np.argsort(w_new)
        values = np.concatenate([values, frequency_response(loop, name, extra)],
                                axis=-1)[..., order]
        w = w_new[order]
    return w, values


def mimo_zeros(loop: LinearLoop) -> Winding:
    """The MIMO Δ's zero count in Re s >= 0, on an adaptively refined grid.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.

    Returns
    -------
    Winding
        The zeros of the MIMO Δ in Re s >= 0.
    """
    lam1, lam2 = loop.lambdas
    return count(winding(refined_response(loop, "delta")[1], loop.n * (5 + lam1 + lam2)))


def argument_principle(loop: LinearLoop) -> tuple[Winding, list[Winding]]:
    """(MIMO, [per joint]) zero counts in Re s >= 0, on adaptively refined grids.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.

    Returns
    -------
    tuple of (Winding, list of Winding)
        The MIMO count and one count per joint's decoupled Δ_j.
    """
    lam1, lam2 = loop.lambdas
    joints = winding(refined_response(loop, "delta_joint")[1], 5 + lam1 + lam2)
    return mimo_zeros(loop), [count(z) for z in joints]


def margins(loop: LinearLoop) -> list[dict]:
    """Per joint: crossover frequency and phase margin of the decoupled loop gain.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.

    Returns
    -------
    list of dict
        One per joint: ``phase_margin_deg`` (degrees, wrapped to [-180, 180)) and
        ``crossover_rad_s`` at the crossover with the smallest margin (None without a
        crossover on the grid), and ``crossovers``, their number.
    """
    from scipy.optimize import brentq  # SciPy loads in a second: only where it is needed

    w = frequency_grid()
    L = frequency_response(loop, "loop", w)
    out = []
    for j in range(loop.n):
        with np.errstate(divide="ignore"):
            logmag = np.log(np.abs(L[j]))
        crossings = np.flatnonzero(np.sign(logmag[:-1]) != np.sign(logmag[1:]))
        best = None
        for c in crossings:
            wc = brentq(lambda x, j=j: np.log(abs(_loop_at(loop, x)[j])), w[c], w[c + 1],
                        xtol=1e-14, rtol=1e-14)
            pm = 180.0 + math.degrees(np.angle(_loop_at(loop, wc)[j]))
            pm = (pm + 180.0) % 360.0 - 180.0
            if best is None or pm < best[0]:
                best = (pm, wc)
        out.append({"phase_margin_deg": None if best is None else best[0],
                    "crossover_rad_s": None if best is None else best[1],
                    "crossovers": int(crossings.size)})
    return out


def _loop_at(loop: LinearLoop, w: float) -> np.ndarray:
    re, im = evaluators(loop.structure)["loop"](w, loop.theta)
    return np.asarray(re).ravel() + 1j * np.asarray(im).ravel()


def commensurate(lam1: float, lam2: float, max_den: int = 20) -> int | None:
    """The common denominator m of the orders, if both are p/m with small m.

    Parameters
    ----------
    lam1 : float
        The outer order λ1.
    lam2 : float
        The inner order λ2.
    max_den : int
        The largest denominator tried for each order.

    Returns
    -------
    int or None
        The least common multiple of the two denominators, None when an order is not p/m
        with m <= ``max_den`` (to 1e-12).
    """
    fracs = [Fraction(x).limit_denominator(max_den) for x in (lam1, lam2)]
    if any(abs(float(f) - x) > 1e-12 for f, x in zip(fracs, (lam1, lam2), strict=True)):
        return None
    return math.lcm(*(f.denominator for f in fracs))


def matignon(loop: LinearLoop, mimo: bool = True, max_degree: int = 200) -> dict | None:
    """Matignon's condition for commensurate orders, or None when they are not.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    mimo : bool
        Test the MIMO polynomial (else one polynomial per joint's decoupled Δ_j).
    max_degree : int
        Polynomials of higher degree in w are skipped.

    Returns
    -------
    dict or None
        ``m`` and ``results``: per polynomial its ``degree`` and either ``skipped`` or ``m``,
        ``unstable_roots``, ``min_abs_arg_w``, ``bound`` (π/(2m)) and ``stable``; None when
        the orders are not commensurate (:func:`commensurate`).
    """
    lam1, lam2 = loop.lambdas
    m = commensurate(lam1, lam2)
    if m is None:
        return None
    polys = _w_polynomials(loop, m)
    out = []
    for poly in ([polys["mimo"]] if mimo else polys["joints"]):
        if poly.degree() > max_degree:
            out.append({"degree": poly.degree(), "skipped": "degree too high"})
            continue
        roots = poly.roots()
        args = np.abs(np.angle(roots))
        bound = np.pi / (2 * m)
        out.append({"degree": poly.degree(), "m": m, "unstable_roots": int(np.sum(args <= bound)),
                    "min_abs_arg_w": float(args.min()), "bound": bound,
                    "stable": bool(np.all(args > bound))})
    return {"m": m, "results": out}


def _w_polynomials(loop: LinearLoop, m: int) -> dict:
    """Δ Π P_j (MIMO) and Δ_j P_j (per joint) as polynomials in w = s^(1/m)."""
    n, parts = loop.n, loop.parts
    p = parts["p"]
    lam1, lam2 = loop.lambdas
    p1, p2 = round(lam1 * m), round(lam2 * m)
    blk = layout.plant_params(loop.structure).split(p)
    g = layout.controller_params(n).split(parts["k"])
    plant = derive_plant(loop.structure)
    D = np.asarray(plant.mass(loop.pose, p))
    q = ca.SX.sym("q", n)
    G = np.asarray(ca.Function("G", [q], [ca.jacobian(plant.gravity(q, p), q)])(loop.pose))

    def mono(power: int, coef: float = 1.0) -> Polynomial:
        c = np.zeros(power + 1)
        c[power] = coef
        return Polynomial(c)

    s, s2 = mono(m), mono(2 * m)
    rows, joints = [], []
    for j in range(n):
        K, km = blk["K"][j], blk["km"][j]
        P = blk["Jm"][j] * s2 + blk["Bm"][j] * s + K
        P_hat = g["Jm_hat"][j] * s2 + g["Bm_hat"][j] * s + g["K_hat"][j]
        Cs = mono(p2, g["Kp"][j]) + g["Ki"][j]
        a3 = Cs * (g["K_hat"][j] * g["K1"][j] / g["km_hat"][j])
        b3 = blk["kb"][j] * s * mono(p1 + p2) + Cs * mono(p1) * P_hat / g["km_hat"][j]
        e3 = (blk["L"][j] * s + blk["R"][j]) * mono(p1 + p2) - Cs * mono(p1)
        f = P * e3 + km * b3
        corr = K * (K * f - km * (a3 * P + b3 * K))  # times 1/P in Q; here Q row j times P f
        row = [P * f * (D[j, c] * s2 + (G[j, c] + (K if c == j else 0))) - (corr if c == j else 0)
               for c in range(n)]
        rows.append(row)
        joints.append(P * f * (D[j, j] * s2 + G[j, j] + K) - corr)
    return {"mimo": det(rows), "joints": joints}


SCAN = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)  # relative changes tried before bisecting


def roots_after_scaling(loop: LinearLoop, indices: list[int], t: float) -> int:
    """Zeros of the MIMO Δ in Re s >= 0 with θ[indices] scaled by (1 + t).

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    indices : list of int
        Positions in θ to scale.
    t : float
        The relative change (t = 0.1: 10% more).

    Returns
    -------
    int
        The zero count of the scaled loop's MIMO Δ.
    """
    th = loop.theta.copy()
    th[indices] *= 1 + t
    return mimo_zeros(LinearLoop(loop.structure, th)).unstable_roots


def boundary_distance(loop: LinearLoop, indices: list[int]) -> float | None:
    """The smallest relative change of θ[indices] (together) that changes the MIMO verdict.

    Signed (the nearer direction wins); None when no change within -99% .. +1000% does.
    Found by scanning :data:`SCAN` each way and bisecting to 1e-9.

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop.
    indices : list of int
        Positions in θ scaled together (:func:`voltage_gain_indices`: the voltage gain).

    Returns
    -------
    float or None
        The relative change t (θ[indices] times 1 + t), or None.
    """
    base = roots_after_scaling(loop, indices, 0.0)
    best = None
    for sign in (1.0, -1.0):
        prev = 0.0
        for step in SCAN:
            t = max(sign * step, -0.99)
            if roots_after_scaling(loop, indices, t) != base:
                lo, hi = prev, t
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    if roots_after_scaling(loop, indices, mid) != base:
                        hi = mid
                    else:
                        lo = mid
                if best is None or abs(hi) < abs(best):
                    best = hi
                break
            if t == -0.99:
                break
            prev = t
    return best


def check(scenario: Scenario, pose: np.ndarray | None = None, digital: bool = False,
          floors=None) -> dict:
    """The JSON report of ``fracjoint stability check``.

    ``margins`` are the coupled loop's, broken at the motor voltages (:mod:`.margins`), of
    the continuous loop or, with ``digital``, of the loop as it runs (sample ``dt``, zero-order
    hold, ``delay_steps``, the scenario's operator), where ``stable`` is the digital verdict
    and ``slowest_rate_hz`` the lowest controller rate that keeps the ``floors``.
    ``decoupled`` holds each joint's loop taken alone (its own inertia, the others frozen).

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    pose : ndarray or None
        The operating pose q* (rad, length n); None: the reference at t = 0.
    digital : bool
        Judge the digital loop as it runs (else the continuous one).
    floors : Floors or None
        The margin floors; None: the scenario's ``[robust]`` table
        (:func:`~.margins.scenario_floors`).

    Returns
    -------
    dict
        ``stable``, ``unstable_zeros``, ``pose``, ``orders``, ``analysis``, ``mimo``,
        ``margins`` (None when unstable), ``floors``, ``shortfalls``, ``decoupled``,
        ``paper_lemma``; with ``digital`` also ``slowest_rate_hz``; ``matignon`` where the
        orders are commensurate.
    """
    loop = linear_loop(scenario, pose)
    mimo, joints = argument_principle(loop)
    marg = margins(loop)
    lam1, lam2 = loop.lambdas
    coupled = coupled_loop(scenario, loop.pose, digital)
    zeros = mimo.unstable_roots if not digital else coupled.unstable_zeros()
    stable = zeros == 0
    floors = floors or scenario_floors(scenario)
    cm = coupled_margins(coupled) if stable else None  # an unstable loop has no margins
    report = {
        "stable": stable,
        "method": "argument principle on the principal sheet (winding of Delta(jw))"
                  + ("; digital loop: winding of det(I + L(z)) det(I - A_d/z)" if digital
                     else ""),
        "unstable_zeros": zeros,
        "pose": loop.pose.tolist(),
        "orders": [lam1, lam2],
        "analysis": {"digital": digital, "dt": scenario.dt if digital else None,
                     "delay_steps": scenario.delay_steps if digital else 0},
        "mimo": {"stable": mimo.stable, "unstable_roots": mimo.unstable_roots,
                 "winding_raw": mimo.raw,
                 "margins": {"voltage_gain_change_to_boundary": boundary_distance(
                     loop, voltage_gain_indices(loop.structure))}},
        "margins": cm,
        "floors": floors.to_json(),
        "shortfalls": floors.shortfalls(cm) if stable else [],
        "decoupled": [{"joint": j + 1, "stable": z.stable, "unstable_roots": z.unstable_roots,
                       **marg[j]} for j, z in enumerate(joints)],
        "paper_lemma": paper_lemma(scenario),
    }
    if digital:
        report["slowest_rate_hz"] = slowest_rate(scenario, loop.pose, floors) if stable \
            else None
    mat = matignon(loop)
    if mat is not None:
        report["matignon"] = {"m": mat["m"], **mat["results"][0]}
    return report


def voltage_gain_indices(structure: layout.Structure | int) -> list[int]:
    """Where Kp and Ki of every joint sit in θ (scaling them together scales C(s)).

    Parameters
    ----------
    structure : Structure or int
        The chain, or its number of links (planar).

    Returns
    -------
    list of int
        The positions in θ: Kp of joints 1..n, then Ki of joints 1..n.
    """
    s = layout.as_structure(structure)
    start, k = layout.loop_params(s).offset("k"), layout.controller_params(s.n)
    return [start + k.index(name, j) for name in ("Kp", "Ki") for j in range(s.n)]


def paper_lemma(scenario: Scenario) -> dict:
    """What the printed lemma (29)/(32), -arg(-1/K1) > λπ/2, would say (for comparison only).

    For K1 > 0, arg(-1/K1) = π, so it reads -π > λπ/2: false for every positive gain and
    order; the printed condition cannot certify any design (docs/design.md).

    Parameters
    ----------
    scenario : Scenario
        Its λ1 and the smallest K1.

    Returns
    -------
    dict
        ``condition``, ``lhs``, ``rhs``, ``satisfied`` and ``note``.
    """
    ctrl = scenario.controller
    lam1 = ctrl.orders[0]
    K1 = float(np.min(ctrl.K1))
    lhs = -math.atan2(0.0, -1.0 / K1)
    return {"condition": "-arg(-1/K1) > lambda1*pi/2", "lhs": lhs, "rhs": lam1 * math.pi / 2,
            "satisfied": bool(lhs > lam1 * math.pi / 2), "note": "printed lemma, not a valid test"}
