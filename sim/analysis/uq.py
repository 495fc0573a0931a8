"""Which uncertainty matters and how rare a failure is: Sobol indices, subset simulation and
the randomised-robustness sample count.

Every estimator works in standard-normal coordinates z (one per distribution, mapped to the
sampled value by :meth:`Distribution.from_normal`), and takes the model as a vectorised
function of a batch of points, so the same code serves a closed-form test function and the
fracjoint study, whose batches go through the batch layer (:mod:`fracjoint.sim.core.batch`).

- :func:`sobol_design` / :func:`sobol_indices`: Saltelli's design on a scrambled Sobol
  sequence and the Saltelli–Jansen estimators of the first-order and total indices, with
  bootstrap 95% intervals (SALib, the ``[uq]`` extra).
- :func:`pce_design` / :func:`pce_indices`: a scrambled Sobol design and, per output, a
  least-squares polynomial chaos (Hermite in z, Legendre for uniform inputs) of the total
  degree with the smallest leave-one-out error; the indices from its coefficients (Sudret
  2008), bootstrap 95% intervals by refitting on resampled runs, and Q² = 1 − LOO error.
- :func:`subset_simulation`: Au and Beck's subset simulation (conditional probability 0.1
  per level) with conditional sampling in standard-normal space (Papaioannou et al., 2015),
  its coefficient of variation from the chains' correlation, and the most probable failure
  point found.
- :func:`robustness_samples`: N = ⌈ln(1/δ)/ε⌉, the samples that, all without failure, give
  P(failure) ≤ ε with confidence 1 − δ.

:func:`evaluate_points` gives a sample's outputs: the compiled run's e_max, e_rms, peak
current and peak voltage, and the worst coupled margins (disk, delay) of the digital loop
about the start pose; an unstable loop has margins 0.
"""

from __future__ import annotations

import itertools
import math
import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.special import ndtr, ndtri
from scipy.stats import qmc

from fracjoint.derive.errors import InputError, require

from ..core.runs import run_metrics, run_result, start_pose
from ..core.scenario import Scenario
from .margins import coupled_loop, coupled_margins, worst
from .montecarlo import Distribution, assignments

# output: (what it is, unit); margins are the worst over the loop-at-a-time and all-at-once
OUTPUTS = {"e_max": ("largest tracking error", "rad"),
           "e_rms": ("RMS tracking error", "rad"),
           "i_max": ("peak armature current", "A"),
           "u_max": ("peak applied voltage", "V"),
           "disk_margin": ("coupled disk margin (digital loop, start pose)", ""),
           "delay_margin": ("coupled delay margin (digital loop, start pose)", "s"),
           "unstable": ("coupled digital loop unstable (1) or stable (0)", ""),
           "diverged": ("the run diverged (1) or finished (0)", "")}
SIMULATED = ("e_max", "e_rms", "i_max", "u_max", "diverged")
MARGINS = ("disk_margin", "delay_margin", "unstable")
CONTINUOUS = tuple(k for k in OUTPUTS if k not in ("unstable", "diverged"))
P0 = 0.1  # subset simulation: the conditional probability of each level
MAX_LEVELS = 20
UNSEEDED = 2**32  # SALib draws a seed of 0's bootstrap from NumPy's global generator


# --- events --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Event:
    """A failure: ``output > threshold``, ``output < threshold``, or a flag (``unstable``,
    ``diverged``) being set."""

    output: str
    above: bool = True
    threshold: float = 0.5

    @property
    def text(self) -> str:
        if self.output in ("unstable", "diverged"):
            return self.output
        return f"{self.output}{'>' if self.above else '<'}{self.threshold:g}"

    def severity(self, values: np.ndarray) -> np.ndarray:
        """Signed distance into failure (> 0: failed); NaN (a run without a value) counts as
        failed."""
        v = np.asarray(values, float)
        s = v - self.threshold if self.above else self.threshold - v
        return np.where(np.isnan(s), np.inf, s)


def parse_event(text: str, flag: str, continuous: bool = False) -> Event:
    """``OUTPUT>VALUE``, ``OUTPUT<VALUE``, or ``unstable`` / ``diverged`` (not where the
    estimator needs a continuous output)."""
    text = text.strip()
    names = CONTINUOUS if continuous else tuple(OUTPUTS)
    if text in ("unstable", "diverged") and not continuous:
        return Event(text)
    m = re.fullmatch(r"([a-z_]+)\s*([<>])\s*(\S+)", text)
    expected = ("OUTPUT>VALUE or OUTPUT<VALUE with OUTPUT one of " + ", ".join(CONTINUOUS)
                + (" (a run that diverged fails every event; unstable and diverged, without a "
                   "degree, have no level to simulate)" if continuous else
                   ", or unstable, diverged"))
    if not m or m.group(1) not in CONTINUOUS:
        raise InputError(flag, "event", expected, text)
    try:
        threshold = float(m.group(3))
    except ValueError:
        raise InputError(flag, "event", expected + " (VALUE a finite number)", text) from None
    if not math.isfinite(threshold) or m.group(1) not in names:
        raise InputError(flag, "event", expected, text)
    return Event(m.group(1), m.group(2) == ">", threshold)


# --- evaluating points ---------------------------------------------------------------------

@dataclass(frozen=True)
class Points:
    """What a worker needs to evaluate points given in standard-normal coordinates."""

    scenario: Scenario
    distributions: tuple[Distribution, ...]
    outputs: tuple[str, ...]

    def values(self, z: Sequence[float]) -> tuple[float, ...]:
        return tuple(float(d.from_normal(x)) for d, x in zip(self.distributions, z,
                                                               strict=True))

    def scenario_at(self, z: Sequence[float]) -> Scenario:
        """The validated scenario at ``z``; values the schema rejects are bad input naming
        the values and the key."""
        values = self.values(z)
        try:
            return self.scenario.updated(assignments(self.distributions, values))
        except InputError as exc:
            kinds = "/".join(sorted({f"--{d.kind}" for d in self.distributions}))
            raise InputError(f"{kinds} (values {values})", exc.key, exc.expected,
                             exc.got) from None


def evaluate_points(points: Points, zs: list) -> list[dict[str, float]]:
    """Batch task: the outputs asked for at each point (standard-normal coordinates)."""
    return [evaluate(points.scenario_at(z), points.outputs) for z in zs]


def evaluate(sc: Scenario, outputs: Sequence[str]) -> dict[str, float]:
    """The outputs of one scenario (see :data:`OUTPUTS`); margins without a crossing are
    infinite."""
    row: dict[str, float] = {}
    if any(k in SIMULATED for k in outputs):
        if "i_max" in outputs:  # read from the recording
            r = run_result(full_recording(sc), "compiled")
            m = r.metrics | {"i_max": float(np.max(np.abs(r.signals["i"])))}
        else:  # the metrics alone: one C call
            m = run_metrics(sc, "compiled")
        row |= {k: float(m[k]) for k in SIMULATED if k in m}
    if any(k in MARGINS for k in outputs):
        loop = coupled_loop(sc, start_pose(sc), digital=True)
        unstable = loop.unstable_zeros() != 0
        low = {} if unstable else worst(coupled_margins(loop))
        row |= {"unstable": float(unstable),
                **{key: 0.0 if unstable else math.inf if low[name] is None else low[name]
                   for key, name in (("disk_margin", "disk"), ("delay_margin", "delay_s"))}}
    return {k: row[k] for k in outputs}


def full_recording(sc: Scenario) -> Scenario:
    """``sc`` recording every sample (the peak current is read from the recording)."""
    return sc if sc.table["simulation"]["record_every"] == 1 else \
        sc.updated({"simulation.record_every": 1})


# --- Sobol indices ---------------------------------------------------------------------------

def _problem(names: Sequence[str]) -> dict:
    return {"num_vars": len(names), "names": list(names), "bounds": [[0.0, 1.0]] * len(names)}


def sobol_design(base: int, dims: int, seed: int) -> np.ndarray:
    """Saltelli's design for first-order and total indices: ``base * (dims + 2)`` points in
    standard-normal coordinates (a scrambled Sobol sequence mapped through Φ⁻¹); ``base`` a
    power of two."""
    sobol = require("SALib.sample.sobol", "uq")
    unit = sobol.sample(_problem([f"x{i}" for i in range(dims)]), base,
                        calc_second_order=False, scramble=True, seed=seed)
    return ndtri(np.clip(unit, 1e-12, 1 - 1e-12))


def sobol_indices(y: np.ndarray, names: Sequence[str], seed: int, resamples: int = 1000
                  ) -> dict[str, dict]:
    """First-order and total indices of one output over :func:`sobol_design`'s points, each
    with its bootstrap 95% interval (estimate ± 1.96 bootstrap standard deviations)."""
    analyze = require("SALib.analyze.sobol", "uq")
    res = analyze.analyze(_problem(names), np.asarray(y, float), calc_second_order=False,
                          num_resamples=resamples, conf_level=0.95,
                          seed=seed or UNSEEDED)
    out = {}
    for i, name in enumerate(names):
        s1, c1, st, ct = (float(res[k][i]) for k in ("S1", "S1_conf", "ST", "ST_conf"))
        out[name] = {"S1": s1, "S1_ci95": [s1 - c1, s1 + c1], "ST": st,
                     "ST_ci95": [st - ct, st + ct]}
    return out


# --- Sobol indices from a polynomial chaos expansion ----------------------------------------

PCE_MAX_DEGREE = 10
PCE_RATIO = 3  # at least this many runs per term (a bootstrap resample keeps ~63% distinct)
Q2_FLOOR = 0.9  # below it the surrogate's indices are flagged


def pce_min_runs(dims: int) -> int:
    """The fewest runs :func:`pce_indices` fits (a degree-1 expansion): 3 × (dims + 1)."""
    return PCE_RATIO * (dims + 1)


def pce_design(runs: int, dims: int, seed: int) -> np.ndarray:
    """The first ``runs`` points of a scrambled Sobol sequence in standard-normal coordinates
    (mapped through Φ⁻¹); ``runs`` a power of two keeps the sequence balanced.

    Parameters
    ----------
    runs : int
        Number of points.
    dims : int
        Number of inputs.
    seed : int
        Seed of the scrambling.

    Returns
    -------
    numpy.ndarray
        The points, ``runs × dims``.
    """
    with warnings.catch_warnings():  # balance warning for runs not a power of two
        warnings.simplefilter("ignore", UserWarning)
        unit = qmc.Sobol(dims, scramble=True, seed=seed).random(runs)
    return ndtri(np.clip(unit, 1e-12, 1 - 1e-12))


def total_degree(dims: int, degree: int) -> np.ndarray:
    """The multi-indices of total degree ≤ ``degree`` in ``dims`` variables, by degree (so a
    lower degree's are a prefix), the constant first.

    Parameters
    ----------
    dims : int
        Number of variables.
    degree : int
        Largest total degree.

    Returns
    -------
    numpy.ndarray
        One row per term, ``C(dims + degree, degree) × dims``.
    """
    rows = [np.zeros(dims, int)]
    for deg in range(1, degree + 1):  # compositions of deg into dims parts, as bars in stars
        for bars in itertools.combinations(range(deg + dims - 1), dims - 1):
            rows.append(np.diff((-1, *bars, deg + dims - 1)) - 1)
    return np.array(rows).reshape(-1, dims)


def chaos_basis(z: np.ndarray, alpha: np.ndarray, uniform: Sequence[bool]) -> np.ndarray:
    """The orthonormal chaos ψ_α = Π_i ψ_{α_i}(z_i) at the points ``z`` (E[ψ_α ψ_β] = δ_αβ
    for z standard normal): Hermite He_k(z)/√k! of a normal or lognormal input's z, and
    √(2k + 1) P_k(u) (Legendre) of a uniform input's u = 2Φ(z) − 1, uniform on [-1, 1].

    Parameters
    ----------
    z : numpy.ndarray
        Points in standard-normal coordinates, ``n × dims``.
    alpha : numpy.ndarray
        Multi-indices, ``terms × dims`` (:func:`total_degree`).
    uniform : sequence of bool
        Per input, whether its distribution is uniform (the Legendre family).

    Returns
    -------
    numpy.ndarray
        ``n × terms``.
    """
    z = np.asarray(z, float)
    top = int(alpha.max(initial=0))
    uni = np.asarray(uniform, bool)
    x = np.where(uni, 2 * ndtr(z) - 1, z)
    poly = np.empty((top + 1, *z.shape))
    poly[0] = 1.0
    if top:
        poly[1] = x
    for k in range(1, top):  # Legendre's and Hermite's three-term recurrences
        poly[k + 1] = np.where(uni, ((2 * k + 1) * x * poly[k] - k * poly[k - 1]) / (k + 1),
                               x * poly[k] - k * poly[k - 1])
    k = np.arange(top + 1)[:, None, None]
    poly *= np.where(uni, np.sqrt(2 * k + 1.0),
                     1 / np.sqrt([math.factorial(j) for j in range(top + 1)])[:, None, None])
    out = np.ones((z.shape[0], len(alpha)))
    for i in range(z.shape[1]):
        out *= poly[alpha[:, i], :, i].T
    return out


def _shares(coef: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S1 and ST of the expansion (Sudret 2008), ``coef`` terms × outputs."""
    c2 = coef[1:] ** 2
    var = np.maximum(c2.sum(axis=0), np.finfo(float).tiny)
    has = alpha[1:] > 0
    alone = has & (has.sum(axis=1) == 1)[:, None]
    return (alone.T @ c2) / var, (has.T @ c2) / var


def pce_indices(z: np.ndarray, outputs: dict[str, np.ndarray], names: Sequence[str],
                seed: int, uniform: Sequence[bool] | None = None, resamples: int = 1000,
                max_degree: int = PCE_MAX_DEGREE) -> dict[str, dict]:
    """First-order and total indices of each output from a least-squares polynomial chaos
    (:func:`chaos_basis`: Hermite in z, Legendre for uniform inputs).

    Each output gets the total degree p (1 to ``max_degree``, with at least 3 runs per term)
    of smallest leave-one-out error, computed in closed form from the hat matrix's diagonal
    h: ε_LOO = mean((r_i / (1 − h_i))²) / var(y), Q² = 1 − ε_LOO. The indices are the shares
    of the coefficients' squares (Sudret 2008); their 95% intervals are estimate ± 1.96
    bootstrap standard deviations, refitting the chosen degree on ``resamples`` resamples
    of the runs. The intervals hold the fit's sampling error, not the truncation error: Q²
    says how much of the variance the expansion misses.

    Parameters
    ----------
    z : numpy.ndarray
        The runs' standard-normal coordinates, ``n × len(names)``.
    outputs : dict of str to numpy.ndarray
        Each output's finite values at the runs.
    names : sequence of str
        The inputs' names.
    seed : int
        Seed of the bootstrap.
    uniform : sequence of bool, optional
        Per input, whether it is uniform (default: none is).
    resamples : int
        Bootstrap resamples.
    max_degree : int
        Largest total degree tried.

    Returns
    -------
    dict
        Per output: ``degree``, ``terms``, ``q2``, and ``indices``, per input
        ``{"S1", "S1_ci95", "ST", "ST_ci95"}``.
    """
    z = np.asarray(z, float)
    n, dims = z.shape
    if n < pce_min_runs(dims):
        raise ValueError(f"{n} runs: a chaos over {dims} inputs needs >= {pce_min_runs(dims)}")
    ys = {k: np.asarray(v, float) for k, v in outputs.items()}
    degrees = [p for p in range(1, max_degree + 1)
               if PCE_RATIO * math.comb(dims + p, p) <= n]
    alpha = total_degree(dims, degrees[-1])
    psi = chaos_basis(z, alpha, [False] * dims if uniform is None else uniform)
    fits = {}
    for p in degrees:
        terms = math.comb(dims + p, p)
        q, r = np.linalg.qr(psi[:, :terms])
        lever = 1.0 - np.einsum("ij,ij->i", q, q)
        for key, y in ys.items():
            coef = scipy.linalg.solve_triangular(r, q.T @ y)
            loo = np.mean(((y - psi[:, :terms] @ coef) / lever) ** 2) / max(np.var(y), 1e-300)
            if key not in fits or loo < fits[key][2]:
                fits[key] = (p, coef, loo)
    keys, used = list(ys), sorted({fit[0] for fit in fits.values()})
    groups = [(math.comb(dims + p, p), [j for j, k in enumerate(keys) if fits[k][0] == p])
              for p in used]
    width, y_all = groups[-1][0], np.column_stack([ys[k] for k in keys])
    boot = np.empty((len(keys), resamples, 2, dims))
    rng = np.random.default_rng(seed)
    for b in range(resamples):  # the largest degree's Gram holds the lower ones' (prefixes)
        rows = rng.integers(0, n, n)
        a = psi[rows, :width]
        gram, rhs = a.T @ a, a.T @ y_all[rows]
        for terms, cols in groups:
            s1, st = _shares(_solve(gram[:terms, :terms], rhs[:terms, cols]), alpha[:terms])
            boot[cols, b, 0], boot[cols, b, 1] = s1.T, st.T
    out = {}
    for j, key in enumerate(keys):
        p, coef, loo = fits[key]
        terms = math.comb(dims + p, p)
        s1, st = (v[:, 0] for v in _shares(coef[:, None], alpha[:terms]))
        sd = 1.96 * boot[j].std(axis=0, ddof=1)
        out[key] = {"degree": p, "terms": terms, "q2": float(1 - loo), "indices": {
            name: {"S1": float(s1[i]), "S1_ci95": [float(s1[i] - sd[0, i]),
                                                   float(s1[i] + sd[0, i])],
                   "ST": float(st[i]), "ST_ci95": [float(st[i] - sd[1, i]),
                                                   float(st[i] + sd[1, i])]}
            for i, name in enumerate(names)}}
    return out


def _solve(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The normal equations' solution (least squares where a resample leaves them singular)."""
    try:
        return scipy.linalg.cho_solve(scipy.linalg.cho_factor(gram), rhs)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(gram, rhs, rcond=None)[0]


# --- subset simulation ---------------------------------------------------------------------

@dataclass
class RareResult:
    estimate: float
    cov: float
    runs: int
    levels: list[float]  # the intermediate thresholds of the severity
    design_point: np.ndarray | None  # the failure point nearest the origin (z)


def _gamma(indicators: np.ndarray) -> float:
    """Au and Beck's correlation factor γ of a level's estimate from its chains' failure
    indicators (chains × steps)."""
    steps = indicators.shape[1]
    p = indicators.mean()
    r0 = p * (1 - p)
    if steps < 2 or r0 == 0:
        return 0.0
    gamma = 0.0
    for tau in range(1, steps):
        r = np.mean(indicators[:, :-tau] * indicators[:, tau:]) - p * p
        gamma += 2 * (1 - tau / steps) * r / r0
    return max(gamma, 0.0)


def subset_simulation(severity: Callable[[np.ndarray], np.ndarray], dims: int, samples: int,
                      seed: int, spread: float = 0.6, p0: float = P0,
                      max_levels: int = MAX_LEVELS) -> RareResult:
    """P(severity(z) > 0) for z standard normal in ``dims`` dimensions.

    ``severity`` maps a batch of points (rows) to their severities. Each level keeps the
    ``p0 * samples`` most severe points and grows a chain from each by conditional sampling
    (z' = ρ z + √(1 − ρ²) ξ componentwise, ρ = √(1 − spread²), kept if it stays above the
    level), so the chains stay in the conditional normal distribution. The coefficient of
    variation is √(Σ δ_i²), δ_i² = (1 − p_i)/(p_i N) (1 + γ_i). The last level (the first
    whose most severe ``p0`` share fails, or level ``max_levels``) counts the failures."""
    rng = np.random.default_rng(seed)
    seeds = max(1, round(p0 * samples))
    steps = max(1, samples // seeds)
    z = rng.standard_normal((samples, dims))
    s = np.asarray(severity(z), float)
    runs, chains = samples, None  # chains: the last level's indicators' layout (seeds, steps)
    rho = math.sqrt(1 - spread**2)
    estimate, var, levels = 1.0, 0.0, []
    for _ in range(max_levels + 1):
        order = np.argsort(-s, kind="stable")
        level = 0.5 * (s[order[seeds - 1]] + s[order[seeds]]) if seeds < s.size else s.max()
        final = level >= 0 or len(levels) == max_levels
        hit = s > (0.0 if final else level)
        p = hit.mean() if final else seeds / s.size
        ind = hit.reshape(chains).astype(float) if chains else None
        gamma = _gamma(ind) if ind is not None else 0.0
        if p > 0:
            var += (1 - p) / (p * s.size) * (1 + gamma)
        estimate *= p
        if final:
            failed = np.flatnonzero(s > 0)
            point = z[failed[np.argmin(np.sum(z[failed] ** 2, axis=1))]] if failed.size \
                else None
            cov = math.sqrt(var) if estimate > 0 else math.inf
            return RareResult(float(estimate), cov, runs, levels, point)
        levels.append(float(level))
        cur_z, cur_s = z[order[:seeds]], s[order[:seeds]]
        zs, ss = [cur_z], [cur_s]
        for _ in range(steps - 1):
            cand = rho * cur_z + spread * rng.standard_normal(cur_z.shape)
            cand_s = np.asarray(severity(cand), float)
            runs += seeds
            keep = cand_s > level
            cur_z = np.where(keep[:, None], cand, cur_z)
            cur_s = np.where(keep, cand_s, cur_s)
            zs.append(cur_z)
            ss.append(cur_s)
        z = np.stack(zs, axis=1).reshape(-1, dims)  # chain by chain
        s = np.stack(ss, axis=1).reshape(-1)
        chains = (seeds, steps)
    raise AssertionError("unreachable")


# --- randomised robustness -----------------------------------------------------------------

def robustness_samples(epsilon: float, delta: float) -> int:
    """N = ⌈ln(1/δ)/ε⌉: N samples without failure give P(failure) ≤ ε with confidence
    1 − δ (as (1 − ε)^N ≤ e^{−εN} ≤ δ)."""
    if not (0 < epsilon < 1 and 0 < delta < 1):
        raise ValueError("need 0 < epsilon < 1 and 0 < delta < 1")
    return math.ceil(math.log(1 / delta) / epsilon)


def proven_epsilon(samples: int, delta: float) -> float:
    """The ε that ``samples`` failure-free samples prove at confidence 1 − δ."""
    return math.log(1 / delta) / samples
