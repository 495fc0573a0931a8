"""Grünwald–Letnikov fractional operator D^α (fracjoint's reference discretisation).

    D^α f(t_k) ≈ h^(-α) Σ_{j=0..k} w_j f(t_{k-j}),   w_0 = 1,  w_j = w_{j-1} (1 - (1+α)/j)

with the current sample included and zero history before t = 0 (Riemann–Liouville sense);
the controller's fractional integral D^(-λ) is α = -λ. *Full memory* sums over the whole
past; *short memory* (the memory principle) keeps the last ``window`` samples only.

Three ways to evaluate the same sum: :func:`gl_direct` (direct summation, O(N²), the slow
reference implementation), :func:`gl_apply` (one FFT convolution of a whole signal) and,
for a causal loop that learns its input one sample at a time, :class:`BlockConvolution`
(exact, O(N log² N)); :class:`GLStream` is the fixed ring buffer of a short memory.
"""

from __future__ import annotations

import numpy as np

#: Side of the near-diagonal triangles :class:`BlockConvolution` sums directly (a power of 2).
GL_BLOCK = 64


def gl_weights(alpha: float, count: int) -> np.ndarray:
    """The first ``count`` Grünwald–Letnikov weights w_0 .. w_{count-1} of D^α."""
    j = np.arange(1, count)
    return np.concatenate([[1.0], np.cumprod(1.0 - (1.0 + alpha) / j)])


def gl_direct(alpha: float, f: np.ndarray, h: float, window: int | None = None) -> np.ndarray:
    """D^α of the samples ``f`` by direct summation (O(N²)): the slow reference implementation."""
    f = np.asarray(f, dtype=float)
    n = f.shape[0]
    taps = n if window is None else min(window, n)
    c = gl_weights(alpha, taps) * h ** (-alpha)
    out = np.empty_like(f)
    for k in range(n):
        m = min(k + 1, taps)
        out[k] = np.tensordot(c[:m], f[k::-1][:m], axes=1)  # c_j f_{k-j}, j = 0..m-1
    return out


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


def block_levels(samples: int, block: int = GL_BLOCK) -> list[int]:
    """Square sizes S = block, 2 block, ... that :class:`BlockConvolution` uses for a run."""
    sizes, S = [], block
    while S <= samples - 1:
        sizes.append(S)
        S *= 2
    return sizes


def block_memory_reals(samples: int, channels: int, block: int = GL_BLOCK) -> int:
    """Reals of work memory of the C harness's block convolution (``FJ_GL_FULL``).

    The inputs and an accumulator of future history terms (``samples`` per channel), the
    spectra of every level (2S complex each), FFT twiddles (M/2 + M/4 complex, M the largest
    FFT) and scratch (M complex), the first ``block`` + 1 weights reversed, and 40 reals of
    padding after every split array (``FJ_PAD``).
    """
    levels = block_levels(samples, block)
    fft = 2 * levels[-1] if levels else 0
    return 2 * channels * samples + sum(4 * S + 80 for S in levels) + 5 * fft + 201 + block


class BlockConvolution:
    """The causal full-history sum y_k = Σ_{j=0..k} c_j u_{k-j}, exact, in O(N log² N).

    The scheme of Hairer, Lubich & Schlichte (SIAM J. Sci. Stat. Comput. 6, 1985, 532-541):
    the strictly lower-triangular Toeplitz matrix of the past is tiled by squares of doubling
    size S (rows [m, m+S), columns [m-S, m) for m an odd multiple of S), each done by one FFT
    convolution of length 2S as soon as its last input is known, plus triangles of side
    ``block`` near the diagonal summed directly. The square that ends at sample m is added
    into an accumulator of future history terms before the history of sample m is asked
    for, so :meth:`history` (what the past contributes to sample k) is available before u_k,
    as a closed loop needs. Same sum as direct summation, to FFT round-off.
    """

    def __init__(self, coefficients: np.ndarray, samples: int, channels: int = 1,
                 block: int = GL_BLOCK):
        if block < 1 or block & (block - 1):
            raise ValueError("the direct block must be a power of two")
        c = np.asarray(coefficients, dtype=float)
        self.samples, self.block, self.k = int(samples), block, 0
        self.gain = float(c[0])
        levels = block_levels(self.samples, block)
        padded = np.zeros(max(2 * (levels[-1] if levels else 0), block + 1))
        padded[: min(c.size, padded.size)] = c[: padded.size]
        self._reversed = padded[block:0:-1].copy()  # c_block .. c_1
        self._spectra = {S: np.fft.rfft(padded[: 2 * S]) for S in levels}
        self.u = np.zeros((self.samples, channels))
        self.acc = np.zeros((self.samples, channels))

    def history(self) -> np.ndarray:
        """Σ_{j>=1} c_j u_{k-j} for the next sample k (one value per channel)."""
        k = self.k
        base = k - k % self.block
        return self.acc[k] + self._reversed[self.block - (k - base):] @ self.u[base:k]

    def push(self, u) -> None:
        """Take the current sample u_k (one value per channel)."""
        k = self.k
        self.u[k] = u
        m = self.k = k + 1
        S = m & -m  # the square whose last column is sample k, if any
        if S >= self.block and m < self.samples:
            spec = np.fft.rfft(self.u[m - S:m], 2 * S, axis=0) * self._spectra[S][:, None]
            stop = min(m + S, self.samples)
            self.acc[m:stop] += np.fft.irfft(spec, 2 * S, axis=0)[S:S + stop - m]

    def step(self, u) -> np.ndarray:
        """Take the current sample and return the full sum at this instant."""
        y = self.gain * np.asarray(u, dtype=float) + self.history()
        self.push(u)
        return y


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
