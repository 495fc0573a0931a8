"""Margins of the coupled loop, broken at the motor voltages, as it runs or in continuous time.

About a frozen pose held at static equilibrium the plant is linear, ẋ = A x + B u (5n states,
n motor voltages; the CasADi plant differentiated exactly). The controller reads the plant
state and returns the voltages, u = K_c x, with

    K_c,j = C_j · [e_i - (Ĵm θ''_j + B̂m θ'_j + K̂ θ_j + K̂ K1 G1 q_j) / k̂m],   C_j = Kp + Ki G2

(the paper's law with q_d = 0; θ'' measured from the state, or filtered from θ'). The loop
broken at the plant input is the n x n matrix

    continuous:  L(s) = -K_c(s) (sI - A)⁻¹ B,            G = s^-λ exactly
    digital:     L(z) = -z^-d K_c(z) (zI - A_d)⁻¹ B_d,   z = e^{s dt}

where the digital loop samples the state every dt, holds the voltage (zero-order hold:
A_d = e^{A dt}, B_d = ∫ e^{A t} dt B), applies it d = ``simulation.delay_steps`` samples
late, and runs the operators G as the scenario discretises them (full or short GL, SOE,
Tustin or ZOH filters) at z. The closed loop with factors F = diag(f_j) in the voltage
channels is stable iff Φ_F = det(I + F L) · det(sI - A)/(s + 1)^{5n} (digital: det(I - A_d/z))
has no zero right of the contour s = σ + jω (σ = 1e-6 rad/s, just right of the operators'
branch point at s = 0, z = 1): with Φ_F → 1 at infinity and real on the real axis, the
count is Z = -Δarg Φ_F / π from ω = 0 to ∞ (digital: to π/dt).

Margins (Seiler, Packard and Gahinet, *An introduction to disk margins*, IEEE Control
Systems 40(5), 2020): the loop reaches its boundary at a factor f exactly when
det(I + f L(jω)) = 0 for some ω, that is at f = -1/μ for an eigenvalue μ of the loop seen by
the factor. Loop at a time (channel j, the other loops closed) that loop is the scalar
ℓ_j = T_jj / (1 - T_jj), T = L (I + L)⁻¹; all at once (the same f in every channel) it is
L itself. From μ(ω): the symmetric disk margin α = min 2|1 + μ|/|1 - μ| (the loop is stable
for every f = (1 + δ/2)/(1 - δ/2), |δ| < α), the gain margins where μ crosses the negative
real axis, the phase margin where |μ| = 1 and the delay margin τ = ((arg μ + π) mod 2π)/ω
there. For the digital loop τ is a continuous delay in front of the sampled response (as
in MATLAB's ``allmargin``): exact for whole samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant

from ..core.closed_loop import controller_parameters, operators, rest_state
from ..core.scenario import Scenario

SIGMA = 1e-6  # rad/s: the contour's distance right of the imaginary axis
W_LO, W_HI, POINTS = 1e-8, 1e6, 1400  # frequency grid (rad/s; from σ/100)
MARGIN_W_LO, MARGIN_POINTS = 1e-4, 800  # the margins' grid (below: the integral action's)
REFINE = 24  # points per bracket and refinement round
COND_MAX = 1e6  # the plant's modes are used where its eigenvector matrix is this well conditioned
ROUNDS = 3


def loop_theta(scenario: Scenario, pose: np.ndarray | None = None) -> np.ndarray:
    """θ = [p, k, λ1, λ2, q*]: everything the linearised loop depends on.

    Parameters
    ----------
    scenario : Scenario
        The model, the controller's parameters and its orders.
    pose : ndarray or None
        The link angles q* (rad, length n) of the operating point; None: the reference at
        t = 0.

    Returns
    -------
    ndarray
        θ in the layout of :func:`fracjoint.derive.layout.loop_params`.
    """
    model, ctrl = scenario.model, scenario.controller
    if pose is None:
        pose = scenario.reference([0.0]).q[0]
    lam1, lam2 = ctrl.orders
    return layout.loop_params(model.structure).pack({
        "p": model.params(), "k": controller_parameters(scenario), "lambda1": lam1,
        "lambda2": lam2, "q": pose})


@lru_cache(maxsize=8)
def loop_matrices(structure: layout.Structure, exact: bool = True) -> ca.Function:
    """``θ -> (A, B, M0, M1, M2)``: the plant's exact Jacobians at rest about the pose and the
    controller's rows (module docstring), one SX Function of θ (:func:`loop_theta`). The
    analysis evaluates it in floats, the rigorous proof on balls. ``exact``: θ'' read from
    the plant state (else filtered from θ', M2)."""
    plant = derive_plant(structure)
    n, lay, st = plant.n, layout.loop_params(structure), layout.state(plant.n)
    theta = ca.SX.sym("theta", lay.size)
    blocks = lay.split(theta)
    p, q = blocks["p"], blocks["q"]
    k = layout.controller_params(n).split(blocks["k"])
    x0 = rest_state(structure)(q, p)
    u0 = layout.plant_params(structure).split(p)["R"] * st.split(x0)["i"]
    x, u = ca.SX.sym("x", plant.nx), ca.SX.sym("u", n)
    f = plant.ode(x, u, p, ca.SX.zeros(n))
    A, B = (ca.substitute(ca.jacobian(f, v), ca.vertcat(x, u), ca.vertcat(x0, u0))
            for v in (x, u))

    def sel(block: str) -> ca.DM:
        E = np.zeros((n, st.size))
        E[np.arange(n), np.arange(st.slice(block).start, st.slice(block).stop)] = 1.0
        return ca.DM(E)

    km = k["km_hat"]
    accel_rows = A[st.slice("thetadot"), :] if exact else ca.SX.zeros(n, st.size)
    M0 = sel("i") - (ca.diag(k["Jm_hat"]) @ accel_rows + ca.diag(k["Bm_hat"]) @ sel("thetadot")
                     + ca.diag(k["K_hat"]) @ sel("theta")) / ca.repmat(km, 1, st.size)
    M1 = -ca.diag(k["K_hat"] * k["K1"] / km) @ sel("q")
    M2 = ca.SX.zeros(n, st.size) if exact else -ca.diag(k["Jm_hat"] / km) @ sel("thetadot")
    return ca.Function("loop_matrices", [theta], [A, B, M0, M1, M2], ["theta"],
                       ["A", "B", "M0", "M1", "M2"], {"cse": True})


def _continuous_operator(order: float):
    """s -> s^-λ on the principal branch."""
    return lambda s: np.exp(-order * np.log(s))


@dataclass(frozen=True)
class CoupledLoop:
    """The linearised loop of a scenario about a pose, continuous or digital (``dt`` set)."""

    A: np.ndarray
    B: np.ndarray
    M0: np.ndarray  # (n, 5n) the controller's memoryless rows before C_j
    M1: np.ndarray  # (n, 5n) what multiplies G1 (the outer integral of the link angle)
    M2: np.ndarray  # (n, 5n) what multiplies the filtered derivative (zero when exact)
    Kp: np.ndarray
    Ki: np.ndarray
    G1: object  # s -> response of the outer operator
    G2: object  # s -> response of the inner operator
    accel_tau: float | None  # the filtered derivative's time constant (None: exact θ'')
    dt: float | None = None  # sample step of the digital loop (None: continuous)
    delay_steps: int = 0
    Ad: np.ndarray | None = None  # e^{A dt} and ∫ e^{At} dt B: the zero-order-hold plant
    Bd: np.ndarray | None = None
    poles: np.ndarray | None = None  # eig A
    modes: tuple[np.ndarray, np.ndarray] | None = None  # (V, V⁻¹B) when V is well conditioned

    @property
    def n(self) -> int:
        return self.B.shape[1]

    @property
    def digital(self) -> bool:
        return self.dt is not None

    @property
    def w_max(self) -> float:
        """The end of the contour: ∞ (continuous; W_HI stands for it) or the Nyquist rate."""
        return math.pi / self.dt if self.digital else W_HI

    def grid(self, points: int = POINTS) -> np.ndarray:
        """ω from 0 to the end of the contour, log-spaced above W_LO."""
        return np.concatenate([[0.0], np.geomspace(W_LO, self.w_max, points)])

    def _modal_weights(self, s: np.ndarray) -> np.ndarray:
        """r (N, 5n) with (sI - A)⁻¹B = V diag(r) V⁻¹B in the plant's modes A = V Λ V⁻¹;
        digital z^-d (zI - A_d)⁻¹B_d with A_d = V e^{Λ dt} V⁻¹, B_d = V diag((e^{λ dt} -
        1)/λ) V⁻¹B."""
        lam = self.poles
        if not self.digital:
            return 1 / (s[:, None] - lam[None, :])
        z = np.exp(s * self.dt)
        hold = np.where(np.abs(lam * self.dt) < 1e-12, self.dt,
                        np.expm1(lam * self.dt) / np.where(lam == 0, 1, lam))
        return hold[None, :] / (z[:, None] - np.exp(lam * self.dt)[None, :]) \
            * z[:, None] ** -self.delay_steps

    def _resolvent(self, s: np.ndarray) -> np.ndarray:
        """(sI - A)⁻¹B, digital z^-d (zI - A_d)⁻¹B_d: (N, 5n, n), by solving at each
        frequency (where the plant's modes are ill conditioned)."""
        eye = np.eye(self.A.shape[0])
        if self.digital:
            z = np.exp(s * self.dt)
            return np.linalg.solve(z[:, None, None] * eye - self.Ad, self.Bd) \
                * z[:, None, None] ** -self.delay_steps
        return np.linalg.solve(s[:, None, None] * eye - self.A, self.B)

    def matrix(self, w: np.ndarray) -> np.ndarray:
        """L at s = σ + jω for each ω: shape (N, n, n). In the plant's modes the controller's
        n rows meet V first, so each frequency costs n x 5n, not 5n x 5n."""
        s = SIGMA + 1j * np.asarray(w, float)
        if self.accel_tau is None:
            deriv = None
        elif self.digital:
            e = np.expm1(s * self.dt)
            deriv = e / (self.accel_tau * (e + 1 - math.exp(-self.dt / self.accel_tau)))
        else:
            deriv = s / (self.accel_tau * s + 1)
        V, W = self.modes if self.modes is not None else (None, None)
        M0, M1, M2 = (self.M0, self.M1, self.M2) if V is None else \
            (self.M0 @ V, self.M1 @ V, self.M2 @ V)
        rows = M0[None] + self.G1(s)[:, None, None] * M1[None]
        if deriv is not None:
            rows = rows + deriv[:, None, None] * M2[None]
        rest = rows @ self._resolvent(s) if V is None else \
            (rows * self._modal_weights(s)[:, None, :]) @ W
        C = self.Kp[None, :] + self.Ki[None, :] * self.G2(s)[:, None]
        return -C[:, :, None] * rest

    def open_loop(self, w: np.ndarray) -> np.ndarray:
        """det(sI - A)/(s + 1)^{5n}, digital det(I - A_d/z): the plant's poles, → 1 at ∞."""
        s = SIGMA + 1j * np.asarray(w, float)
        eig = self.poles
        if self.digital:
            z = np.exp(s * self.dt)
            return np.prod(1 - np.exp(eig * self.dt)[None, :] / z[:, None], axis=1)
        return np.prod((s[:, None] - eig[None, :]) / (s[:, None] + 1), axis=1)

    def characteristic(self, w: np.ndarray, factors=None) -> np.ndarray:
        """Φ_F on the contour; ``factors(s)`` gives the (N, n) channel factors (default 1)."""
        L = self.matrix(w)
        if factors is not None:
            L = factors(SIGMA + 1j * np.asarray(w, float))[:, :, None] * L
        return np.linalg.det(np.eye(self.n)[None] + L) * self.open_loop(w)

    def unstable_zeros(self, factors=None) -> int:
        """Zeros of Φ_F right of the contour (0: the loop with those factors is stable)."""
        w = self.grid()
        values = self.characteristic(w, factors)
        for _ in range(8):  # refine wherever the phase turns fast, so the unwrap is right
            step = np.abs(np.diff(np.unwrap(np.angle(values))))
            rough = np.flatnonzero(step > np.pi / 6)
            if rough.size == 0:
                break
            extra = np.concatenate([np.linspace(w[k], w[k + 1], 10)[1:-1] for k in rough])
            w_all = np.concatenate([w, extra])
            order = np.argsort(w_all)
            values = np.concatenate([values, self.characteristic(extra, factors)])[order]
            w = w_all[order]
        phase = np.unwrap(np.angle(values))
        end = 0.0 if not self.digital else (0.0 if values[-1].real > 0 else np.pi)
        # the end value: Φ → 1 beyond W_HI; real at the Nyquist rate
        change = phase[-1] + np.angle(np.exp(1j * (end - phase[-1]))) - phase[0]
        return round(-change / np.pi)

    def loops(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """The loops the factors see: ``"loop"`` (N, n) scalars ℓ_j, ``"all"`` (N, n) eig L."""
        L = self.matrix(w)
        eye = np.eye(self.n)[None]
        T = np.linalg.solve(np.swapaxes(eye + L, 1, 2), np.swapaxes(L, 1, 2))
        T = np.swapaxes(T, 1, 2)  # L (I + L)^-1
        t = np.diagonal(T, axis1=1, axis2=2)
        with np.errstate(divide="ignore", invalid="ignore"):  # t -> 1 where |L| -> inf
            return {"loop": t / (1 - t), "all": eigenvalues(L)}


def eigenvalues(L: np.ndarray) -> np.ndarray:
    """Eigenvalues of a stack of square matrices (N, n, n); two by two in closed form.

    Parameters
    ----------
    L : ndarray
        A stack of square (complex) matrices, shape (N, n, n).

    Returns
    -------
    ndarray
        Their eigenvalues, shape (N, n), unsorted.
    """
    if L.shape[1] != 2:
        return np.linalg.eigvals(L)
    half = 0.5 * (L[:, 0, 0] + L[:, 1, 1])
    root = np.sqrt(half**2 - (L[:, 0, 0] * L[:, 1, 1] - L[:, 0, 1] * L[:, 1, 0]))
    return np.stack([half + root, half - root], axis=1)


def coupled_loop(scenario: Scenario, pose: np.ndarray | None = None,
                 digital: bool = False) -> CoupledLoop:
    """The loop of a scenario about ``pose`` (default: the trajectory's start), continuous or
    as the digital controller runs it (sample ``simulation.dt``, ``simulation.delay_steps``,
    the scenario's operator).

    Parameters
    ----------
    scenario : Scenario
        The model, the controller and, for the digital loop, ``simulation.dt``,
        ``simulation.delay_steps`` and the operators' discretisation.
    pose : ndarray or None
        The link angles q (rad, length n) held at static equilibrium; None: the reference at
        t = 0.
    digital : bool
        The loop as the digital controller runs it (sampled, zero-order hold, delayed) instead
        of the continuous loop with G = s^-λ exactly.

    Returns
    -------
    CoupledLoop
        The linearised loop broken at the motor voltages.
    """
    model, ctrl = scenario.model, scenario.controller
    exact = ctrl.accel == "exact"
    theta = loop_theta(scenario, pose)
    A, B, M0, M1, M2 = (np.asarray(m) for m in loop_matrices(model.structure, exact)(theta))
    k = layout.controller_params(model.n).split(
        layout.loop_params(model.structure).split(theta)["k"])
    if digital:
        outer, inner = operators(scenario)

        def G1(s, op=outer):
            return op.freqresp(s / 1j)

        def G2(s, op=inner):
            return op.freqresp(s / 1j)
    else:
        lam1, lam2 = ctrl.orders
        G1, G2 = _continuous_operator(lam1), _continuous_operator(lam2)
    poles, V = np.linalg.eig(A)
    modes = (V, np.linalg.solve(V, B)) if np.linalg.cond(V) < COND_MAX else None
    Ad = Bd = None
    if digital and modes is None:  # the zero-order hold: e^{[[A, B], [0, 0]] dt}
        from scipy.linalg import expm  # SciPy loads in a second: only where it is needed

        nx, n = B.shape
        big = np.zeros((nx + n, nx + n))
        big[:nx, :nx], big[:nx, nx:] = A, B
        e = expm(big * scenario.dt)
        Ad, Bd = e[:nx, :nx], e[:nx, nx:]
    return CoupledLoop(A=A, B=B, M0=M0, M1=M1, M2=M2, Kp=k["Kp"], Ki=k["Ki"], G1=G1, G2=G2,
                       accel_tau=None if exact else float(ctrl.accel_tau),
                       dt=scenario.dt if digital else None,
                       delay_steps=scenario.delay_steps if digital else 0, Ad=Ad, Bd=Bd,
                       poles=poles, modes=modes)


# ---------------------------------------------------------------------------------------
# margins from the loop values μ(ω)

def disk_of(mu: np.ndarray) -> np.ndarray:
    """|δ| at which f = -1/μ lies on the symmetric disk: 2|1 + μ|/|1 - μ|, along ω.

    Parameters
    ----------
    mu : ndarray
        Loop values μ (any shape).

    Returns
    -------
    ndarray
        2|1 + μ|/|1 - μ| elementwise, inf where that is not finite.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 2 * np.abs(1 + mu) / np.abs(1 - mu)
    return np.where(np.isfinite(d), d, np.inf)  # |L| beyond floating point at low ω


# What each margin watches along ω, as an integer count of a set of loop values μ (its
# changes bracket a crossing), and which member of the set crosses there.
COUNTS = {
    "phase": (lambda m: np.sum(np.abs(m) > 1, axis=-1),
              lambda v: int(np.argmin(np.abs(np.log(np.abs(v)))))),
    "real": (lambda m: np.sum(m.imag > 0, axis=-1),
             lambda v: int(np.argmin(np.abs(v.imag) / np.abs(v)))),
}


def _curves(loops: dict, n: int) -> list[np.ndarray]:
    """μ(ω) of each channel: every joint's loop (one value), then all at once (n values)."""
    return [loops["loop"][:, [j]] for j in range(n)] + [loops["all"]]


def coupled_margins(loop: CoupledLoop) -> dict:
    """``{"loop": [per joint], "all": {...}}``: disk, gain_upper, gain_lower, phase_deg,
    delay_s (None where no crossing exists), with the frequencies of the disk and phase
    margins. Crossings are bracketed on the grid and refined in :data:`ROUNDS` batched
    rounds of :data:`REFINE` points per bracket; the disk minimum likewise.

    Parameters
    ----------
    loop : CoupledLoop
        The loop (:func:`coupled_loop`), continuous or digital.

    Returns
    -------
    dict
        ``"loop"``: a list of one dict per joint (with ``"joint"``, numbered from 1), and
        ``"all"``: one dict, each with ``disk``, ``disk_rad_s``, ``gain_upper``,
        ``gain_lower``, ``phase_deg`` (degrees), ``delay_s`` (s) and ``crossover_rad_s``
        (the phase margin's frequency); frequencies in rad/s.
    """
    w = np.geomspace(MARGIN_W_LO, loop.w_max, MARGIN_POINTS)
    curves = _curves(loop.loops(w), loop.n)
    brackets = []  # (curve, what, lo, hi); what = "disk", "phase" or "real"
    for c, mu in enumerate(curves):
        k = int(np.argmin(np.min(disk_of(mu), axis=1)))
        brackets.append((c, "disk", w[max(k - 1, 0)], w[min(k + 1, w.size - 1)]))
        for what, (count, _) in COUNTS.items():
            cnt = count(mu)
            brackets += [(c, what, w[i], w[i + 1]) for i in np.flatnonzero(cnt[:-1] != cnt[1:])]
    lo = np.array([b[2] for b in brackets])
    hi = np.array([b[3] for b in brackets])
    groups: dict[tuple[int, str], list[int]] = {}  # brackets of one curve and kind together
    for i, (c, what, _, _) in enumerate(brackets):
        groups.setdefault((c, what), []).append(i)
    t = np.linspace(0.0, 1.0, REFINE + 2)
    for _ in range(ROUNDS):
        grid = lo[:, None] + (hi - lo)[:, None] * t[None, :]
        values = _curves(loop.loops(grid.ravel()), loop.n)
        for (c, what), idx in groups.items():
            mu = values[c].reshape(len(brackets), t.size, -1)[idx]
            g, rows = grid[idx], np.arange(len(idx))
            if what == "disk":
                k = np.argmin(np.min(disk_of(mu), axis=-1), axis=1)
                lo[idx], hi[idx] = g[rows, np.maximum(k - 1, 0)], g[rows, np.minimum(k + 1,
                                                                                    t.size - 1)]
            else:
                cnt = COUNTS[what][0](mu)
                change = cnt[:, :-1] != cnt[:, 1:]
                first, found = np.argmax(change, axis=1), change.any(axis=1)
                lo[idx] = np.where(found, g[rows, first], lo[idx])
                hi[idx] = np.where(found, g[rows, first + 1], hi[idx])
    centres = 0.5 * (lo + hi)
    at = _curves(loop.loops(centres), loop.n)
    rows = [{"disk": math.inf, "disk_rad_s": None, "phases": [], "delays": [], "gains": []}
            for _ in curves]
    for i, (c, what, _, _) in enumerate(brackets):
        mu, row, wc = at[c][i], rows[c], centres[i]
        if what == "disk":
            row["disk"], row["disk_rad_s"] = float(np.min(disk_of(mu[None]))), float(wc)
            continue
        m = mu[COUNTS[what][1](mu)]
        if what == "phase":
            row["phases"].append((float(wc), (math.degrees(np.angle(m)) + 360.0) % 360.0 - 180.0))
            row["delays"].append(float(((np.angle(m) + np.pi) % (2 * np.pi)) / wc))
        elif m.real < 0:
            row["gains"].append(float(-1.0 / m.real))
    if loop.digital:  # at the Nyquist rate μ is real: a crossing may sit on the end point
        for c, mu in enumerate(curves):
            rows[c]["gains"] += [float(-1.0 / m.real) for m in mu[-1]
                                 if m.real < 0 and abs(m.imag) < 1e-9 * abs(m)]
    out = [_summary(row) for row in rows]
    return {"loop": [{"joint": j + 1, **out[j]} for j in range(loop.n)], "all": out[-1]}


def _summary(row: dict) -> dict:
    upper = [g for g in row["gains"] if g > 1]
    lower = [g for g in row["gains"] if 0 < g < 1]
    phase = min(row["phases"], key=lambda p: abs(p[1])) if row["phases"] else None
    return {"disk": row["disk"], "disk_rad_s": row["disk_rad_s"],
            "gain_upper": min(upper) if upper else None,
            "gain_lower": max(lower) if lower else None,
            "phase_deg": None if phase is None else abs(phase[1]),
            "delay_s": min(row["delays"]) if row["delays"] else None,
            "crossover_rad_s": None if phase is None else phase[0]}


def worst(margins: dict) -> dict:
    """The smallest of each margin over the loop-at-a-time and all-at-once figures.

    Parameters
    ----------
    margins : dict
        A result of :func:`coupled_margins`.

    Returns
    -------
    dict
        ``disk``, ``gain_upper``, ``gain_lower``, ``phase_deg`` and ``delay_s``, the worst
        of each (:func:`combine`).
    """
    return combine([*margins["loop"], margins["all"]])


def combine(lows: list[dict]) -> dict:
    """The worst of each margin over several results (None: no crossing in any of them):
    the smallest disk, upper gain, phase and delay margin, the largest lower gain margin.

    Parameters
    ----------
    lows : list of dict
        Margins with the keys ``disk``, ``gain_upper``, ``gain_lower``, ``phase_deg`` and
        ``delay_s`` (a number or None each).

    Returns
    -------
    dict
        Those five keys, each the worst value over ``lows`` (None where all are None).
    """
    out = {}
    for key in ("disk", "gain_upper", "phase_deg", "delay_s"):
        v = [low[key] for low in lows if low[key] is not None]
        out[key] = min(v) if v else None
    v = [low["gain_lower"] for low in lows if low["gain_lower"] is not None]
    out["gain_lower"] = max(v) if v else None
    return out


@dataclass(frozen=True)
class Floors:
    """Floors on the coupled margins; each applies to the loop-at-a-time figure of every
    joint and to the all-at-once figure (None: no floor). A margin without a crossing is
    infinite and meets its floor."""

    disk: float | None = None
    delay_s: float | None = None
    gain: float | None = None  # gain_upper >= gain and gain_lower <= 1/gain
    phase_deg: float | None = None

    def to_json(self) -> dict:
        return {"disk": self.disk, "delay_s": self.delay_s, "gain": self.gain,
                "phase_deg": self.phase_deg}

    def raised(self, headroom: float) -> Floors:
        """Every floor (1 + headroom) times as demanding (a gain floor's excess over 1)."""
        def up(v):
            return None if v is None else v * (1 + headroom)

        return Floors(disk=up(self.disk), delay_s=up(self.delay_s),
                      gain=None if self.gain is None else 1 + (self.gain - 1) * (1 + headroom),
                      phase_deg=up(self.phase_deg))

    def shortfalls(self, margins: dict) -> list[dict]:
        """The floors the margins miss: ``{"margin", "floor", "value"}`` each."""
        return self.misses(worst(margins))

    def slack(self, low: dict) -> float:
        """The smallest relative distance of the worst margins ``low`` above their floors
        (negative where one is missed; inf where no floor applies)."""
        terms = [low[key] / floor - 1 for key, floor in (("disk", self.disk),
                                                          ("delay_s", self.delay_s),
                                                          ("phase_deg", self.phase_deg))
                 if floor and low[key] is not None]
        if self.gain is not None and self.gain > 1:
            if low["gain_upper"] is not None:
                terms.append(low["gain_upper"] / self.gain - 1)
            if low["gain_lower"] is not None:
                terms.append(1 / (self.gain * low["gain_lower"]) - 1)
        return min(terms, default=math.inf)

    def misses(self, low: dict) -> list[dict]:
        """The floors that the worst margins ``low`` (:func:`worst`) miss."""
        out = []

        def miss(name, floor, value, below=True):
            if floor is not None and value is not None and (value < floor if below
                                                              else value > floor):
                out.append({"margin": name, "floor": floor, "value": value})

        miss("disk", self.disk, low["disk"])
        miss("delay_s", self.delay_s, low["delay_s"])
        miss("phase_deg", self.phase_deg, low["phase_deg"])
        if self.gain is not None:
            miss("gain_upper", self.gain, low["gain_upper"])
            miss("gain_lower", 1 / self.gain, low["gain_lower"], below=False)
        return out


def scenario_floors(scenario: Scenario) -> Floors:
    """The floors of a scenario's ``[robust]`` table.

    Parameters
    ----------
    scenario : Scenario
        Its ``robust.disk_margin``, ``robust.delay_margin`` (s), ``robust.gain_margin`` and
        ``robust.phase_margin`` (degrees); an unset key gives no floor.

    Returns
    -------
    Floors
        The floors.
    """
    return Floors(disk=scenario.value("robust.disk_margin"),
                  delay_s=scenario.value("robust.delay_margin"),
                  gain=scenario.value("robust.gain_margin"),
                  phase_deg=scenario.value("robust.phase_margin"))


def slowest_rate(scenario: Scenario, pose: np.ndarray | None, floors: Floors,
                 factor: float = 2 ** 0.25, limit: int = 40) -> float | None:
    """The lowest controller rate (Hz), on a grid of ``factor`` steps down from 1/dt, at
    which the digital loop is stable and keeps the floors (None: not even at 1/dt).

    Parameters
    ----------
    scenario : Scenario
        The scenario; its ``simulation.dt`` gives the fastest rate tried.
    pose : ndarray or None
        The pose of the linearisation (as :func:`coupled_loop`).
    floors : Floors
        The floors the digital loop must keep at each rate.
    factor : float
        The ratio of one sample step to the one before (> 1).
    limit : int
        The most rates tried.

    Returns
    -------
    float or None
        The rate (Hz) of the last step before the first that fails (or of the ``limit``-th),
        None when 1/dt already fails.
    """
    rate = None
    dt = scenario.dt
    for _ in range(limit):
        loop = coupled_loop(scenario.updated({"simulation.dt": dt}), pose, digital=True)
        if loop.unstable_zeros() != 0 or floors.shortfalls(coupled_margins(loop)):
            break
        rate = 1.0 / dt
        dt *= factor
    return rate


def _arc_distance(mu: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from -1 to the arcs {μ e^{jψ}: lo <= ψ <= hi} (ψ in radians, hi - lo >= 0)."""
    r, phi = np.abs(mu), np.angle(mu)
    full = (hi - lo) >= 2 * np.pi
    # does the direction π lie within [phi + lo, phi + hi] (mod 2π)?
    inside = full | (np.mod(np.pi - (phi + lo), 2 * np.pi) <= (hi - lo))
    ends = np.minimum(np.abs(mu * np.exp(1j * lo) + 1), np.abs(mu * np.exp(1j * hi) + 1))
    return np.where(inside, np.abs(r - 1), ends)


def floor_slack(loop: CoupledLoop, floors: Floors, w: np.ndarray) -> np.ndarray:
    """At each ω, how far every perturbation the floors allow keeps the loop from its
    boundary: the smallest distance of the critical point from the perturbed loop values,
    normalised to [-1, 1]-ish by 1 + |μ|, over every joint's loop and all at once.

    Positive at every ω (with a stable loop) means: every floor holds there, and, since a
    disk of any radius contains f = 1, the loop's own zero count cannot change (the
    zero-exclusion function of the certificate's segments).

    Parameters
    ----------
    loop : CoupledLoop
        The loop (:func:`coupled_loop`).
    floors : Floors
        The perturbations allowed: the disk, delay, phase and gain floors (unset ones are
        skipped; the disk term is kept with radius 0).
    w : ndarray
        The frequencies ω (rad/s).

    Returns
    -------
    ndarray
        The smallest normalised distance at each ω, shape of ``w`` (inf where no term is
        finite).
    """
    loops = loop.loops(w)
    curves = [loops["loop"][:, [j]] for j in range(loop.n)] + [loops["all"]]
    alpha = floors.disk or 0.0
    out = np.full(w.size, np.inf)
    with np.errstate(invalid="ignore"):
        for mu in curves:
            scale = 1 + np.abs(mu)
            terms = [(2 * np.abs(1 + mu) - alpha * np.abs(1 - mu)) / (np.abs(1 + mu)
                                                                      + np.abs(1 - mu))]
            if floors.delay_s:
                psi = (w * floors.delay_s)[:, None] * np.ones(mu.shape[1])
                terms.append(_arc_distance(mu, -psi, np.zeros_like(psi)) / scale)
            if floors.phase_deg:
                psi = np.full(mu.shape, math.radians(floors.phase_deg))
                terms.append(_arc_distance(mu, -psi, psi) / scale)
            if floors.gain and floors.gain > 1:
                unit = mu / np.abs(mu)
                t = np.clip(-unit.real, np.abs(mu) / floors.gain, np.abs(mu) * floors.gain)
                terms.append(np.abs(t * unit + 1) / scale)
            for m in terms:
                m = np.where(np.isfinite(m), m, np.inf)  # |L| beyond floating point
                out = np.minimum(out, np.min(m, axis=1))
    return out
