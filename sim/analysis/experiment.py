"""Identification experiments: an open-loop voltage excitation simulated on the plant.

The drive holds each row's voltage for one step (one fixed RK4 step of
:func:`~fracjoint.derive.dynamics.rk4_step`, as ``simulate`` does). A planar arm starts at
rest hanging down (q_1 = -pi/2, the others 0: the stable gravity equilibrium, so an open
loop stays bounded); a spatial one at rest at q = 0. The log's columns are those of
``result.csv``: ``t``, the measured subset of ``q_j, qdot_j, theta_j, thetadot_j, i_j``
(with Gaussian noise) and ``u_j``, the applied voltage.

Which excitation identifies what: every actuator parameter needs the motor's mechanical
and electrical modes excited, so content up to about the joint resonance
sqrt(K (1/Jm + 1/J_link)) and above the electrical corner R/L. ``chirp`` (0.2 to 50 Hz) and
``multisine`` (log-spaced tones in the same band) reach both; ``prbs`` (a 5 ms hold) has
the most power at high frequency. Without a current measurement, km, R and L of
a joint scale together with no trace in the outputs (i -> i/c; km, R, L -> c km, c R, c L):
that combination is not identifiable from any excitation; kb still is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.errors import InputError

EXCITATIONS = ("chirp", "prbs", "multisine")
SIGNALS = layout.STATE_BLOCKS  # q, qdot, theta, thetadot, i: what a log may measure
BAND_HZ = (0.2, 50.0)
PRBS_HOLD_S = 5e-3
#: Measurement noise SDs without --noise: encoders (rad), tachometers (rad/s), current (A).
DEFAULT_NOISE = {"q": 1e-4, "qdot": 1e-2, "theta": 1e-4, "thetadot": 1e-2, "i": 1e-2}


@dataclass(frozen=True)
class Experiment:
    """An excitation of every joint (amplitude in V; 0 means 10% of the smallest v_max)."""

    excitation: str = "chirp"
    amplitude: float = 0.0
    T: float = 10.0
    dt: float = 1e-3
    measure: tuple[str, ...] = ("q", "theta", "i")
    noise: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_NOISE))  # signal: SD
    seed: int = 0


def check(exp: Experiment, model) -> float:
    """Check an experiment against a model.

    Parameters
    ----------
    exp : Experiment
        The excitation, its length and sampling, the signals measured and their noise.
    model : Model or SpatialModel
        The plant (its voltage limits).

    Returns
    -------
    float
        The amplitude used (default 10% of the smallest v_max). A bad field is an InputError
        naming it: ``excitation``, ``amplitude``, ``T, dt``, ``noise``, ``measure`` or a
        signal.
    """
    amp = exp.amplitude or 0.1 * min(model.v_max)
    if exp.excitation not in EXCITATIONS:
        raise InputError("experiment", "excitation", f"one of {', '.join(EXCITATIONS)}",
                         exp.excitation)
    if not 0 < amp <= min(model.v_max):
        raise InputError("experiment", "amplitude", f"a voltage in (0, {min(model.v_max)}] "
                         "(the model's v_max)", exp.amplitude)
    if not (0 < exp.dt <= 0.01 and exp.dt * 10 <= exp.T <= 3600):
        raise InputError("experiment", "T, dt", "0 < dt <= 0.01 s and 10 dt <= T <= 3600 s",
                         (exp.T, exp.dt))
    for name in [*exp.measure, *exp.noise]:
        if name not in SIGNALS:
            raise InputError("experiment", name, f"a signal among {', '.join(SIGNALS)}")
    if any(not np.isfinite(sd) or sd < 0 for sd in exp.noise.values()):
        raise InputError("experiment", "noise", "SD >= 0", exp.noise)
    if not exp.measure:
        raise InputError("experiment", "measure", "at least one signal")
    return amp


def voltages(exp: Experiment, n: int, amplitude: float) -> np.ndarray:
    """The excitation voltages.

    Parameters
    ----------
    exp : Experiment
        Its kind, length, sampling and seed.
    n : int
        Joints.
    amplitude : float
        The peak voltage.

    Returns
    -------
    numpy.ndarray
        One row per sample, a column per joint, |u| <= amplitude.
    """
    t = np.arange(round(exp.T / exp.dt) + 1) * exp.dt
    rng = np.random.default_rng(exp.seed)
    f0, f1 = BAND_HZ
    u = np.empty((t.size, n))
    for j in range(n):
        if exp.excitation == "chirp":  # log sweep; joints start at different phases
            rate = np.log(f1 / f0) / exp.T
            u[:, j] = np.sin(2 * np.pi * f0 * np.expm1(rate * t) / rate + np.pi * j / n)
        elif exp.excitation == "prbs":
            hold = max(1, round(PRBS_HOLD_S / exp.dt))
            bits = rng.choice([-1.0, 1.0], size=t.size // hold + 1)
            u[:, j] = np.repeat(bits, hold)[: t.size]
        else:
            f = np.geomspace(f0, f1, 24)
            phase = rng.uniform(0, 2 * np.pi, f.size)
            s = np.sin(2 * np.pi * np.outer(t, f) + phase).sum(axis=1)
            u[:, j] = s / np.abs(s).max()
    return amplitude * u


def initial_state(model) -> np.ndarray:
    """Where an experiment starts.

    Parameters
    ----------
    model : Model or SpatialModel
        The plant.

    Returns
    -------
    numpy.ndarray
        The state at rest: a planar arm hanging down (the stable gravity equilibrium),
        a spatial one at q = 0.
    """
    x0 = np.zeros(layout.state(model.n).size)
    if model.structure.kind == "planar" and model.gravity > 0:
        lay = layout.state(model.n)
        x0[lay.index("q", 0)] = x0[lay.index("theta", 0)] = -np.pi / 2
    return x0


def simulate_log(model, u: np.ndarray, dt: float, x0: np.ndarray) -> np.ndarray:
    """The plant's open-loop response, one RK4 step per row.

    Parameters
    ----------
    model : Model or SpatialModel
        The plant.
    u : numpy.ndarray
        Voltages, one row per sample; row k is held over [t_k, t_k+1).
    dt : float
        The row period and step.
    x0 : numpy.ndarray
        The first row's state.

    Returns
    -------
    numpy.ndarray
        The state at every row.
    """
    step = rk4_step(derive_plant(model.structure).ode)
    run = step.mapaccum(u.shape[0] - 1)
    zeros = np.zeros(model.n)
    xs = np.array(run(x0, u[:-1].T, model.params(), zeros, dt))
    return np.column_stack([x0, xs]).T


def run_experiment(exp: Experiment, model) -> dict[str, np.ndarray]:
    """Simulate an experiment and measure it.

    Parameters
    ----------
    exp : Experiment
        What to excite and measure, with which noise.
    model : Model or SpatialModel
        The plant (the "true" robot).

    Returns
    -------
    dict
        The log's columns by ``result.csv`` name: ``t``, the measured signals with noise,
        ``u_j``.
    """
    amp = check(exp, model)
    u = voltages(exp, model.n, amp)
    x = simulate_log(model, u, exp.dt, initial_state(model))
    if not np.all(np.isfinite(x)):
        raise InputError("experiment", "amplitude", "an excitation the open loop survives "
                         "(the simulation diverged; lower it)", amp)
    rng = np.random.default_rng(exp.seed + 1)
    lay = layout.state(model.n)
    cols = {"t": np.arange(u.shape[0]) * exp.dt}
    for name in SIGNALS:
        if name in exp.measure:
            sig = x[:, lay.slice(name)]
            sig = sig + exp.noise.get(name, 0.0) * rng.standard_normal(sig.shape)
            cols |= {f"{name}_{j + 1}": sig[:, j] for j in range(model.n)}
    cols |= {f"u_{j + 1}": u[:, j] for j in range(model.n)}
    return cols
