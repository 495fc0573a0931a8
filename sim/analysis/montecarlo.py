"""Monte Carlo robustness: scenario keys drawn from distributions, and what each sample does.

A :class:`Distribution` moves one or more scenario keys together: ``uniform`` on [LO, HI],
``normal`` (MEAN, SD) and ``lognormal`` (MEDIAN, SIGMA: the value is MEDIAN·exp(SIGMA·z)).
Sample i draws from its own generator, seeded by :func:`sample_seed` (the study's seed and
i), so a sample is the same whichever worker, chunk or order computes it, and a study can be
resumed or extended sample by sample.

For each sample (:func:`evaluate`): the linear verdict about the start pose (the MIMO
argument principle on the refined grid, as ``stability check``, and the smallest phase
margin of the decoupled joint loops), and the compiled nonlinear run's metrics. Both use the
same caches across the samples of a process (:mod:`fracjoint.sim.core.runs`); Δ(jω) and the
loop gains are evaluated by compiled C (the same expressions through CasADi's code
generator) where a compiler exists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.special import ndtr
from scipy.stats import beta

from fracjoint.derive.errors import InputError

from ..core.compiled import process_library
from ..core.runs import loop_for, run_metrics, start_pose
from ..core.scenario import Scenario
from .stability import LinearLoop, evaluators, frequency_grid, linear_loop, mapped, winding

KINDS = ("uniform", "normal", "lognormal")
SPEC = {"uniform": "LO:HI", "normal": "MEAN:SD", "lognormal": "MEDIAN:SIGMA"}
SIM_COLUMNS = ("e_max", "e_rms", "u_max", "t_end", "diverged")
LINEAR_COLUMNS = ("mimo_stable", "unstable_roots", "min_phase_margin_deg")
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


@dataclass(frozen=True)
class Distribution:
    """A distribution of one value that sets every key in ``keys``."""

    kind: str
    keys: tuple[str, ...]
    a: float  # LO, MEAN or MEDIAN
    b: float  # HI, SD or SIGMA

    @property
    def label(self) -> str:
        return "+".join(self.keys)

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        z = float(rng.standard_normal())
        return self.a + self.b * z if self.kind == "normal" else self.a * math.exp(self.b * z)

    def from_normal(self, z: np.ndarray) -> np.ndarray:
        """The values at standard-normal coordinates ``z`` (the iso-probabilistic map that
        the sensitivity and rare-event estimators work through)."""
        z = np.asarray(z, float)
        if self.kind == "uniform":
            return self.a + (self.b - self.a) * ndtr(z)
        return self.a + self.b * z if self.kind == "normal" else self.a * np.exp(self.b * z)

    def to_json(self) -> dict:
        names = SPEC[self.kind].lower().split(":")
        return {"kind": self.kind, "keys": list(self.keys), names[0]: self.a, names[1]: self.b}


def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a study seeded ``seed`` (64 bits, from SeedSequence).

    Parameters
    ----------
    seed : int
        The study's seed.
    index : int
        The sample.

    Returns
    -------
    int
        The sample's own seed.
    """
    words = np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(2, np.uint32)
    return int(words[0]) | (int(words[1]) << 32)


def draw(dists: Sequence[Distribution], seed: int) -> tuple[float, ...]:
    """One value per distribution, from the sample's own seed.

    Parameters
    ----------
    dists : sequence of Distribution
        The distributions.
    seed : int
        The sample's seed (:func:`sample_seed`).

    Returns
    -------
    tuple of float
        The values, in the order of ``dists``.
    """
    rng = np.random.default_rng(seed)
    return tuple(d.draw(rng) for d in dists)


def assignments(dists: Sequence[Distribution], values: Sequence[float]) -> dict[str, float]:
    """The scenario keys that drawn values set.

    Parameters
    ----------
    dists : sequence of Distribution
        The distributions.
    values : sequence of float
        One value per distribution (:func:`draw`).

    Returns
    -------
    dict of str to float
        Every key of every distribution, at its distribution's value.
    """
    return {k: v for d, v in zip(dists, values, strict=True) for k in d.keys}


@dataclass(frozen=True)
class Study:
    """What a worker needs to evaluate samples by index."""

    scenario: Scenario
    distributions: tuple[Distribution, ...]
    seed: int
    linear_only: bool = False

    def sample(self, index: int) -> tuple[int, tuple[float, ...], Scenario]:
        """(seed, values, validated scenario) of sample ``index``; a value the scenario
        rejects is bad input naming the sample (``sample I, seed S``), the key and the value."""
        s = sample_seed(self.seed, index)
        values = draw(self.distributions, s)
        try:
            return s, values, self.scenario.updated(assignments(self.distributions, values))
        except InputError as exc:
            raise InputError(f"sample {index}, seed {s}", exc.key, exc.expected,
                             exc.got) from None


def validate_chunk(study: Study, indices: list[int]) -> list[None]:
    """Batch task: build every sample's scenario (raises on the first bad one).

    Parameters
    ----------
    study : Study
        The study.
    indices : list of int
        The samples.

    Returns
    -------
    list of None
        One per sample.
    """
    for i in indices:
        study.sample(i)
    return [None] * len(indices)


def evaluate_chunk(study: Study, indices: list[int]) -> list[dict]:
    """Batch task: one result row per sample index.

    Parameters
    ----------
    study : Study
        The study.
    indices : list of int
        The samples.

    Returns
    -------
    list of dict
        The rows of :func:`evaluate`.
    """
    return [evaluate(study, i) for i in indices]


def warm(study: Study) -> None:
    """Build this process's kept pieces (loop, library, Δ functions) for the study's
    structure, so forked workers start with them.

    Parameters
    ----------
    study : Study
        The study.
    """
    _, _, sc = study.sample(0)
    evaluators(sc.model.structure)
    if not study.linear_only:
        loop_for(sc)
        process_library(sc.model.structure)


def evaluate(study: Study, index: int) -> dict:
    """Sample ``index``: its seed and values, the linear verdict and the run's metrics.

    Parameters
    ----------
    study : Study
        The study.
    index : int
        The sample.

    Returns
    -------
    dict
        ``index``, ``seed``, one value per distribution label, :func:`linear_verdict`'s
        columns and (unless the study is linear only) the run's e_max, e_rms, u_max, t_end
        and diverged.
    """
    seed, values, sc = study.sample(index)
    row: dict = {"index": index, "seed": seed}
    row |= {d.label: v for d, v in zip(study.distributions, values, strict=True)}
    row |= linear_verdict(linear_loop(sc, start_pose(sc)))
    if not study.linear_only:
        m = run_metrics(sc, "compiled")
        row |= {k: m[k] for k in SIM_COLUMNS}
    return row


# --- the linear verdict -------------------------------------------------------------------

def _complex(re, im) -> np.ndarray:
    return np.asarray(re) + 1j * np.asarray(im)


def _refined_delta(loop: LinearLoop, w: np.ndarray, values: np.ndarray, passes: int = 6
                   ) -> np.ndarray:
    """Δ(jω) refined where the phase moves more than π/4 between points (the refinement of
    :func:`fracjoint.sim.analysis.stability.refined_response`), from its values on ``w``."""
    for _ in range(passes):
        rough = np.flatnonzero(np.abs(np.diff(np.unwrap(np.angle(values)))) > np.pi / 4)
        if rough.size == 0:
            break
        extra = np.concatenate([np.geomspace(w[k], w[k + 1], 18)[1:-1] for k in rough])
        w_new = np.concatenate([w, extra])
        order = np.argsort(w_new)
        more = _complex(*mapped(loop.structure, "delta", extra.size)(extra[None, :], loop.theta))
        values = np.concatenate([values, more.ravel()])[order]
        w = w_new[order]
    return values


def _min_phase_margin(loop: LinearLoop, w: np.ndarray, L: np.ndarray) -> float | None:
    """The smallest phase margin over the joints' crossovers (``stability check``'s
    per-joint margins, minimised), from L_j on ``w``; None when no |L_j| crosses 1."""
    scalar = evaluators(loop.structure)["loop"]

    def at(x: float, j: int) -> complex:
        re, im = scalar(x, loop.theta)
        return complex(float(re[j]), float(im[j]))

    best = None
    for j in range(loop.n):
        with np.errstate(divide="ignore"):
            logmag = np.log(np.abs(L[j]))
        for c in np.flatnonzero(np.sign(logmag[:-1]) != np.sign(logmag[1:])):
            wc = brentq(lambda x, j=j: math.log(abs(at(x, j))), w[c], w[c + 1], xtol=1e-14,
                        rtol=1e-14)
            pm = (180.0 + math.degrees(np.angle(at(wc, j))) + 180.0) % 360.0 - 180.0
            best = pm if best is None else min(best, pm)
    return best


def linear_verdict(loop: LinearLoop) -> dict:
    """MIMO verdict (zeros of Δ in Re s >= 0) and the smallest phase margin (NaN: none).

    Parameters
    ----------
    loop : LinearLoop
        The linearised loop about a pose.

    Returns
    -------
    dict
        ``mimo_stable``, ``unstable_roots`` and ``min_phase_margin_deg``.
    """
    lam1, lam2 = loop.lambdas
    w = frequency_grid()
    d_re, d_im, l_re, l_im = mapped(loop.structure, "both", w.size)(w[None, :], loop.theta)
    delta = _complex(d_re, d_im).ravel()
    roots = round(float(winding(_refined_delta(loop, w, delta), loop.n * (5 + lam1 + lam2))))
    pm = _min_phase_margin(loop, w, _complex(l_re, l_im))
    return {"mimo_stable": roots == 0, "unstable_roots": int(roots),
            "min_phase_margin_deg": math.nan if pm is None else float(pm)}


# --- statistics ---------------------------------------------------------------------------

def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper–Pearson) interval of a binomial proportion.

    Parameters
    ----------
    k : int
        Successes.
    n : int
        Trials (> 0).
    confidence : float
        The interval's confidence level.

    Returns
    -------
    tuple of float
        (low, high).
    """
    if n <= 0 or not 0 <= k <= n:
        raise ValueError("need 0 <= k <= n and n > 0")
    a = (1 - confidence) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def proportion(k: int, n: int) -> dict:
    """A proportion with its 95% Clopper–Pearson interval.

    Parameters
    ----------
    k : int
        Successes.
    n : int
        Trials (> 0).

    Returns
    -------
    dict
        ``estimate`` (k/n), ``ci95`` ([low, high]) and ``count`` (k).
    """
    lo, hi = clopper_pearson(k, n)
    return {"estimate": k / n, "ci95": [lo, hi], "count": int(k)}


def summarize(columns: dict[str, np.ndarray], linear_only: bool) -> dict:
    """``summary.json``'s statistics from the sample table's columns.

    Parameters
    ----------
    columns : dict of str to ndarray
        The sample table by column (the rows of :func:`evaluate`).
    linear_only : bool
        The study ran no simulations (no divergence, quantiles or agreement).

    Returns
    -------
    dict
        ``samples``, ``p_unstable``, the phase margin's quantiles and, with simulations,
        ``p_diverged``, the e_max and e_rms quantiles and the agreement of verdict and run.
    """
    n = int(columns["index"].size)
    unstable = ~np.asarray(columns["mimo_stable"], bool)
    pm = np.asarray(columns["min_phase_margin_deg"], float)
    out: dict = {"samples": n, "p_unstable": proportion(int(unstable.sum()), n),
                 "min_phase_margin_deg": _quantiles(pm[np.isfinite(pm)])}
    if linear_only:
        return out | {"p_diverged": None, "quantiles": None, "agreement": None}
    diverged = np.asarray(columns["diverged"], bool)
    agree = unstable == diverged
    out |= {"p_diverged": proportion(int(diverged.sum()), n),
            "quantiles": {k: _quantiles(np.asarray(columns[k], float)) for k in ("e_max", "e_rms")},
            "agreement": {"rate": float(agree.mean()), **proportion(int(agree.sum()), n),
                          "stable_and_finished": int((~unstable & ~diverged).sum()),
                          "unstable_and_diverged": int((unstable & diverged).sum()),
                          "stable_but_diverged": int((~unstable & diverged).sum()),
                          "unstable_but_finished": int((unstable & ~diverged).sum())}}
    return out


def _quantiles(x: np.ndarray) -> dict | None:
    if x.size == 0:
        return None
    q = np.quantile(x, QUANTILES)
    return {"min": float(x.min()), **{f"q{round(100 * p):02d}": float(v)
                                      for p, v in zip(QUANTILES, q, strict=True)},
            "max": float(x.max()), "mean": float(x.mean())}
