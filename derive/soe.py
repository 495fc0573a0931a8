"""Sums of exponentials for the tail of the Grünwald–Letnikov weights (the ``gl-soe`` operator).

For -1 < α < 1, α ≠ 0 and j ≥ 1 the weights w_j = Γ(j-α) / (Γ(-α) Γ(j+1)) are a Laplace
transform (the Beta integral of Γ(j-α)/Γ(j+1), with t = e^(-s)):

    w_j = (sin(-πα)/π) ∫_0^∞ e^(-s j) φ(s) ds,   φ(s) = e^(α s) (1 - e^(-s))^α.

The trapezoidal rule in x = ln s with step Δ converges exponentially for such integrands
(W. McLean, *Exponential sum approximations for t^(-β)*, Contemporary Computational
Mathematics, 2018; G. Beylkin and L. Monzón, *Approximation by exponential sums
revisited*, Appl. Comput. Harmon. Anal. 28, 2010) and gives w_j ≈ Σ_m a_m e^(-s_m j).
Nodes above s = τ/W hardly touch the weights j ≥ W; the nodes below s = σ/N act as one slow
mode over a horizon of N samples and are lumped into a single exponential with their mass
and first moment. Δ, σ and τ are searched for the fewest exponentials whose l1 error over
the horizon,

    E = Σ_{j=W..N-1} |w_j - ŵ_j|   (W exact weights first, N samples of horizon),

is at most half the tolerance times Σ_{j=0..N-1} |w_j|: then for any input the output
differs from full-memory GL by at most tolerance · Σ|w_j| · max|u| (times h^(-α)) at every
sample within the horizon. E is summed exactly for j < 4096 and as an integral of the
smooth error on a fine geometric grid beyond; the factor of two covers that estimate.
α = -1 (all weights 1) is exact with one exponential of rate 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .gl import gl_weights

EXACT_UP_TO = 4096  # the error is summed term by term below this lag
SAFETY = 0.5  # the fit aims at this fraction of the tolerance
_STEPS = np.round(np.arange(1.2, 0.099, -0.05), 2)  # trapezoid steps Δ tried, coarse first
_SIGMAS = (1.0, 0.3, 0.1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6)  # lower cut s = σ/N
_TAUS = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0)  # upper cut s = τ/W


@dataclass(frozen=True)
class ExpSum:
    """ŵ_j = Σ_m amplitudes_m exp(-rates_m j) for window <= j < horizon."""

    alpha: float
    window: int  # W: weights w_0 .. w_{W-1} are kept exactly
    horizon: int  # N: samples the bound holds for (lags up to N - 1)
    tolerance: float
    rates: np.ndarray  # s_m >= 0
    amplitudes: np.ndarray  # a_m
    bound: float  # E / Σ_{j<N} |w_j| as estimated (<= tolerance / 2)

    @property
    def terms(self) -> int:
        return int(self.rates.size)

    def weights(self, j: np.ndarray) -> np.ndarray:
        """ŵ_j at the lags ``j`` (j >= window)."""
        return np.exp(-np.outer(np.asarray(j, float), self.rates)) @ self.amplitudes


def tail_weights(alpha: float, j: np.ndarray) -> np.ndarray:
    """w_j = Γ(j-α) / (Γ(-α) Γ(j+1)) for lags j >= 1000, to about 1e-15 relative.

    The log of Γ(j-α)/Γ(j+1) from Stirling's series, with the large terms cancelled by hand
    (log1p), so that no precision is lost to lgamma's large values.
    """
    from scipy.special import gamma  # here, not at import (a third of a second)

    j = np.asarray(j, dtype=float)
    a, z1, z2 = 1.0 + alpha, j - alpha, j + 1.0
    log_ratio = (-a * np.log(z2) + (z1 - 0.5) * np.log1p(-a / z2) + a
                 + (1 / z1 - 1 / z2) / 12 - (1 / z1**3 - 1 / z2**3) / 360)
    return np.exp(log_ratio) / gamma(-alpha)


def weight_l1(alpha: float, samples: int) -> float:
    """Σ_{j=0..samples-1} |w_j| in closed form.

    The partial sums of the weights of order α are the weights of order α - 1.
    """
    m = samples - 1
    partial = float(tail_weights(alpha - 1, m) if m >= 1000 else gl_weights(alpha - 1, m + 1)[m])
    return partial if alpha < 0 else 2.0 - partial  # α > 0: w_0 = 1, the rest negative


def _grid(window: int, horizon: int, ratio: float, exact: int) -> tuple[np.ndarray, np.ndarray]:
    """Lags and weights such that Σ weights f(lags) ≈ Σ_{j=window..horizon-1} f(j)."""
    lags = np.arange(window, min(horizon, exact), dtype=float)
    weights = np.ones(lags.size)
    if horizon > exact:
        count = int(np.ceil(np.log((horizon - 1) / exact) / np.log(ratio))) + 2
        far = np.unique(np.round(np.geomspace(exact, horizon - 1, count)))
        d = np.diff(far)
        w = np.empty(far.size)
        w[0], w[-1] = 0.5 + d[0] / 2, 0.5 + d[-1] / 2
        w[1:-1] = (d[:-1] + d[1:]) / 2
        lags, weights = np.concatenate([lags, far]), np.concatenate([weights, w])
    return lags, weights


def _weights_at(alpha: float, lags: np.ndarray, exact: int) -> np.ndarray:
    small = lags < exact
    out = np.empty(lags.size)
    out[small] = gl_weights(alpha, exact)[lags[small].astype(int)]
    out[~small] = tail_weights(alpha, lags[~small])
    return out


def _nodes(alpha: float, step: float, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Trapezoid nodes x = m Δ in [ln lo, ln hi] plus the lump of every node below."""
    scale = np.sin(-np.pi * alpha) / np.pi
    m = np.arange(np.ceil(np.log(lo) / step), np.floor(np.log(hi) / step) + 1)
    s = np.exp(m * step)
    a = scale * step * s * np.exp(alpha * s) * (-np.expm1(-s)) ** alpha
    # the nodes below: s_i = s_0 e^(-iΔ), mass and first moment (s φ(s) -> s^(1+α) as s -> 0)
    s_low = np.exp((m[0] - np.arange(1, 2000)) * step)
    keep = s_low > 1e-9
    sl = s_low[keep]
    al = scale * step * sl * np.exp(alpha * sl) * (-np.expm1(-sl)) ** alpha
    mass, moment = al.sum(), (al * sl).sum()
    last = sl[-1] if sl.size else s[0]
    q1, q2 = np.exp(-step * (1 + alpha)), np.exp(-step * (2 + alpha))
    mass += scale * step * last ** (1 + alpha) * q1 / (1 - q1)
    moment += scale * step * last ** (2 + alpha) * q2 / (1 - q2)
    return np.concatenate([[moment / mass], s]), np.concatenate([[mass], a])


@lru_cache(maxsize=64)
def fit_tail(alpha: float, window: int, horizon: int, tolerance: float) -> ExpSum:
    """The fewest exponentials for w_j, window <= j < horizon, within ``tolerance`` (see above)."""
    if not (-1 <= alpha < 1 and alpha != 0):
        raise ValueError("gl-soe needs an order -1 <= alpha < 1, alpha != 0")
    if window < 2:
        raise ValueError("gl-soe keeps at least two exact weights")
    empty = np.zeros(0)
    if horizon <= window:
        return ExpSum(alpha, window, horizon, tolerance, empty, empty, 0.0)
    if alpha == -1:  # every weight is 1: one exponential of rate 0, exact
        return ExpSum(alpha, window, horizon, tolerance, np.zeros(1), np.ones(1), 0.0)
    total = weight_l1(alpha, horizon)
    target = SAFETY * tolerance * total
    coarse = _grid(window, horizon, 1.01, 512)
    fine = _grid(window, horizon, 1.002, EXACT_UP_TO)
    w_coarse = _weights_at(alpha, coarse[0], 512)
    w_fine = _weights_at(alpha, fine[0], EXACT_UP_TO)

    candidates, best = [], np.inf
    for step in _STEPS:
        for sigma in _SIGMAS:
            for tau in _TAUS:  # more terms with every larger cut: stop at the first that works
                s, a = _nodes(alpha, step, sigma / horizon, tau / window)
                if s.size > best + 2:
                    break
                err = np.exp(-np.outer(coarse[0], s)) @ a - w_coarse
                if coarse[1] @ np.abs(err) <= 0.9 * target:
                    candidates.append((s.size, -step, -sigma, tau, s, a))
                    best = min(best, s.size)
                    break
    for *_, s, a in sorted(candidates, key=lambda c: c[:4]):
        err = fine[1] @ np.abs(np.exp(-np.outer(fine[0], s)) @ a - w_fine)
        if err <= target:
            return ExpSum(alpha, window, horizon, tolerance, s, a, float(err / total))
    raise ValueError(f"no sum of exponentials reaches tolerance {tolerance:g} "
                     f"(alpha = {alpha:g}, horizon {horizon} samples)")
