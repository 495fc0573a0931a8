"""Grünwald–Letnikov fractional operator D^α (fracjoint's reference discretisation).

    D^α f(t_k) ≈ h^(-α) Σ_{j=0..k} w_j f(t_{k-j}),   w_0 = 1,  w_j = w_{j-1} (1 - (1+α)/j)

with the current sample included and zero history before t = 0 (Riemann–Liouville sense);
the controller's fractional integral D^(-λ) is α = -λ. *Full memory* sums over the whole
past; *short memory* (the memory principle) keeps the last ``window`` samples only.
"""

from __future__ import annotations

import numpy as np


def gl_weights(alpha: float, count: int) -> np.ndarray:
    """The first ``count`` Grünwald–Letnikov weights w_0 .. w_{count-1} of D^α."""
    j = np.arange(1, count)
    return np.concatenate([[1.0], np.cumprod(1.0 - (1.0 + alpha) / j)])


def gl_apply(alpha: float, f: np.ndarray, h: float, window: int | None = None) -> np.ndarray:
    """D^α of the samples ``f`` (axis 0 is time, step ``h``); ``window`` samples of memory.

    ``window=None`` is full memory. The sum is a causal convolution, done by FFT.
    """
    f = np.asarray(f, dtype=float)
    n = f.shape[0]
    taps = n if window is None else min(window, n)
    w = gl_weights(alpha, taps) * h ** (-alpha)
    size = 1 << int(np.ceil(np.log2(n + taps)))
    spec = np.fft.rfft(f, size, axis=0) * np.fft.rfft(w, size).reshape((-1,) + (1,) * (f.ndim - 1))
    return np.fft.irfft(spec, size, axis=0)[:n]


class GLStream:
    """Streaming D^α with a fixed ring buffer of the last ``window`` samples (no growth).

    ``step(u)`` takes the current sample (one value per channel) and returns D^α at that
    instant. Full memory is a window at least as long as the run.
    """

    def __init__(self, alpha: float, h: float, window: int, channels: int = 1):
        if window < 1:
            raise ValueError("the memory window needs at least one sample")
        self.coeffs = gl_weights(alpha, window) * h ** (-alpha)
        self.buffer = np.zeros((window, channels))
        self.head = 0  # index of the most recent sample

    def memory_term(self) -> np.ndarray:
        """What the stored past contributes to the next output: Σ_{j>=1} c_j u_{k+1-j}."""
        L = self.coeffs.size
        past = (self.head - np.arange(L - 1)) % L  # newest first
        return self.coeffs[1:] @ self.buffer[past]

    def step(self, u) -> np.ndarray:
        """Take the current sample and return D^α at this instant."""
        y = self.coeffs[0] * np.asarray(u, dtype=float) + self.memory_term()
        self.head = (self.head + 1) % self.coeffs.size
        self.buffer[self.head] = u
        return y
