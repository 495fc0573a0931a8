"""Rational (integer-order) approximations of s^α over a frequency band [ωb, ωh].

- ``oustaloup``: Oustaloup's recursive filter, 2N+1 real pole/zero pairs,
  ω'_k = ωb (ωh/ωb)^((k+N+(1-α)/2)/(2N+1)),  ω_k = ωb (ωh/ωb)^((k+N+(1+α)/2)/(2N+1)),
  gain ωh^α, k = -N..N.
- ``oustaloup-refined``: Xue's modified filter (Xue, Zhao and Chen 2006, b = 10, d = 9),
  K (d s² + b ωh s)/(d(1-α) s² + b ωh s + d α) Π (s+ω'_k)/(s+ω_k) with
  ω'_k = (d ωb/b)^((α-2k)/(2N+1)), ω_k = (b ωh/d)^((α+2k)/(2N+1)) (a band symmetric about
  1 rad/s). The product is Oustaloup's over the widened band [d ωb/b, b ωh/d], so K is
  (b ωh/d)^α; the often-printed (d ωh/b)^α leaves a constant in-band gain error of
  (d/b)^(2α) (-0.9 dB at α = 0.5). The filter holds for 0 < α < 1, so an integral
  -1 < α < 0 uses s^(α+1)/s, whose zero at the origin cancels the 1/s exactly and leaves a
  stable filter.
- ``matsuda``: Matsuda's continued-fraction interpolation of s^α at 4N+3 logarithmically
  spaced real points of the band (computed in extended precision with mpmath), degree 2N+1.

All are stable, biproper or proper, with real poles; in continuous time they are realised as
a cascade of first-order sections (well conditioned over wide bands). The sampled filter
is their modal (diagonal) form, discretised by ZOH or by Tustin with prewarping at the
band centre: one first-order state per pole, x_i <- x_i + (δ_i x_i + b_i u), y = Σ c_i x_i +
d u, O(N) per sample. The poles are distinct and real and the residues share their sign
(poles and zeros interlace), so the partial fractions add without cancellation; δ_i =
λ_i - 1 keeps a slow pole's distance from 1 to full relative precision (in single precision
too, where λ_i itself would round to within 6e-8 of 1).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import mpmath
import numpy as np

DISCRETIZATIONS = ("tustin", "zoh")
_B, _D = 10.0, 9.0  # Xue's refined-filter constants


@dataclass(frozen=True)
class StateSpace:
    """Real state space x' = A x + B u, y = C x + D u (or the discrete x+ = A x + B u)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    @property
    def order(self) -> int:
        return self.A.shape[0]


@dataclass(frozen=True)
class Modal:
    """A sampled filter in modal form: x_i <- x_i + (delta_i x_i + b_i u), y = c . x + d u."""

    delta: np.ndarray  # lambda_i - 1, lambda_i the discrete pole
    b: np.ndarray
    c: np.ndarray
    d: float

    @property
    def order(self) -> int:
        return self.delta.size

    def state_space(self) -> StateSpace:
        """The same filter as dense matrices (A = I + diag(delta))."""
        r = self.order
        return StateSpace(np.eye(r) + np.diag(self.delta), self.b.reshape(r, 1),
                          self.c.reshape(1, r), np.array([[self.d]]))


def residues(zeros, poles, gain):
    """Partial fractions of gain Π (s - z_j) / Π (s - p_k) with distinct poles and at most
    as many zeros as poles: (r_k, D) with H = D + Σ r_k / (s - p_k), in product form (the
    entries may be numbers or CasADi expressions)."""
    out = []
    for k, p in enumerate(poles):
        num = gain
        for z in zeros:
            num = num * (p - z)
        den = 1.0
        for i, q in enumerate(poles):
            if i != k:
                den = den * (p - q)
        out.append(num / den)
    return out, (gain if len(zeros) == len(poles) else 0.0)


def tustin_step(band: tuple[float, float], h: float) -> float:
    """Tustin's step, prewarped at the band centre sqrt(ωb ωh) when that is below Nyquist."""
    wc = math.sqrt(band[0] * band[1])
    return 2 * math.tan(wc * h / 2) / wc if wc * h < math.pi * 0.9 else h


def modal_tustin(zeros, poles, gain, hw):
    """(delta, b, c, d) of the Tustin discretisation (step ``hw``) of the modal form: for a
    mode a/(s - p), m = 1 - hw p/2, delta = hw p/m, b = hw/m, c = a/m, d = D + Σ a hw/(2m)
    (the bilinear transform of each state; entries may be CasADi expressions)."""
    r, D = residues(zeros, poles, gain)
    delta, b, c = [], [], []
    d = D
    for a, p in zip(r, poles, strict=True):
        m = 1 - 0.5 * hw * p
        delta.append(hw * p / m)
        b.append(hw / m)
        c.append(a / m)
        d = d + 0.5 * a * (hw / m)
    return delta, b, c, d


@dataclass(frozen=True)
class RationalApprox:
    """A rational approximation H(s) = gain Π (s - zeros) / Π (s - poles) of s^α."""

    method: str
    alpha: float
    band: tuple[float, float]
    order: int
    zeros: np.ndarray
    poles: np.ndarray
    gain: float

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """H(jω) evaluated in product form (no polynomial coefficients)."""
        s = 1j * np.asarray(w, dtype=float)[..., None]
        return self.gain * np.prod(s - self.zeros, axis=-1) / np.prod(s - self.poles, axis=-1)

    def state_space(self) -> StateSpace:
        """A real cascade realisation: one first-order section per pole."""
        zeros = sorted(self.zeros.real, reverse=True)
        poles = sorted(self.poles.real, reverse=True)
        sections = []
        for k, p in enumerate(poles):  # (s - z)/(s - p) = 1 + (p - z)/(s - p); lone pole 1/(s - p)
            if k < len(zeros):
                sections.append((p, 1.0, p - zeros[k], 1.0))
            else:
                sections.append((p, 1.0, 1.0, 0.0))
        A = np.zeros((0, 0))
        B = np.zeros((0, 1))
        C = np.zeros((1, 0))
        D = np.array([[self.gain]])
        for a, b, c, d in sections:  # series connection: previous output feeds this section
            n = A.shape[0]
            A = np.block([[A, np.zeros((n, 1))], [b * C, np.array([[a]])]])
            B = np.vstack([B, b * D])
            C = np.hstack([d * C, np.array([[c]])])
            D = d * D
        return StateSpace(A, B, C, D)

    def discretize(self, h: float, method: str = "tustin") -> StateSpace:
        """The cascade of :meth:`state_space` sampled with step ``h`` as dense matrices:
        ``zoh`` (exact for held inputs) or ``tustin`` (prewarped at the band centre when
        that is below Nyquist). The sampled operator uses :meth:`modal` instead, the same
        filter at O(N) per sample; this is the reference it is checked against."""
        from scipy.signal import cont2discrete  # here, not at import: it costs a second

        ss = self.state_space()
        if method == "zoh":
            Ad, Bd, Cd, Dd, _ = cont2discrete((ss.A, ss.B, ss.C, ss.D), h, method="zoh")
        elif method == "tustin":
            hw = tustin_step(self.band, h)
            Ad, Bd, Cd, Dd, _ = cont2discrete((ss.A, ss.B, ss.C, ss.D), hw, method="bilinear")
        else:
            raise ValueError(f"discretisation must be one of {DISCRETIZATIONS}")
        return StateSpace(Ad, Bd, Cd, Dd)

    def modal(self, h: float, method: str = "tustin") -> Modal:
        """The sampled filter in modal form: ``tustin`` (prewarped as :meth:`discretize`) or
        ``zoh`` (exact for held inputs: delta = expm1(p h), b = delta/p, c = a, d = D)."""
        zeros, poles = [float(z) for z in self.zeros], [float(p) for p in self.poles]
        if method == "tustin":
            delta, b, c, d = modal_tustin(zeros, poles, self.gain, tustin_step(self.band, h))
        elif method == "zoh":
            r, d = residues(zeros, poles, self.gain)
            delta = [math.expm1(p * h) for p in poles]
            b = [e / p for e, p in zip(delta, poles, strict=True)]
            c = r
        else:
            raise ValueError(f"discretisation must be one of {DISCRETIZATIONS}")
        return Modal(np.array(delta, float), np.array(b, float), np.array(c, float), float(d))


#: A rational approximation's design: (alpha, wb, wh, N) -> (zeros, poles, gain) of the filter.
FilterDesign = Callable[[float, float, float, int], tuple[np.ndarray, np.ndarray, float]]


def approximate(name: str, design: FilterDesign, alpha: float, band: tuple[float, float],
                order: int) -> RationalApprox:
    """The approximation ``design`` of s^α (|α| < 1, α ≠ 0) with parameter N = ``order``,
    named ``name`` (the registry's method, :mod:`fracjoint.derive.methods`)."""
    wb, wh = float(band[0]), float(band[1])
    if not (0 < wb < wh) or not 0 < abs(alpha) < 1 or order < 1:
        raise ValueError("need 0 < wb < wh, 0 < |alpha| < 1 and order >= 1")
    zeros, poles, gain = design(alpha, wb, wh, order)
    if np.any(np.abs(np.imag(poles)) > 0) or np.any(np.real(poles) >= 0):
        raise ValueError(f"{name} gave a filter that is not stable with real poles")
    return RationalApprox(name, float(alpha), (wb, wh), int(order), np.real(zeros),
                          np.real(poles), float(gain))


def oustaloup(alpha, wb, wh, N):
    """Oustaloup's recursive filter (see the module)."""
    k = np.arange(-N, N + 1)
    ratio = wh / wb
    wz = wb * ratio ** ((k + N + (1 - alpha) / 2) / (2 * N + 1))
    wp = wb * ratio ** ((k + N + (1 + alpha) / 2) / (2 * N + 1))
    return -wz, -wp, wh**alpha


def oustaloup_refined(alpha, wb, wh, N):
    """Xue's refined Oustaloup filter (see the module)."""
    if alpha < 0:  # s^alpha = s^(alpha+1) / s: drop the zero at the origin
        zeros, poles, gain = oustaloup_refined(alpha + 1, wb, wh, N)
        origin = np.argmin(np.abs(zeros))
        return np.delete(zeros, origin), poles, gain
    k = np.arange(-N, N + 1)
    wz = (_D * wb / _B) ** ((alpha - 2 * k) / (2 * N + 1))
    wp = (_B * wh / _D) ** ((alpha + 2 * k) / (2 * N + 1))
    quad_zeros = np.array([0.0, -_B * wh / _D])
    quad_poles = np.roots([_D * (1 - alpha), _B * wh, _D * alpha])
    gain = (_B * wh / _D) ** alpha / (1 - alpha)  # times d / (d (1 - alpha)): factors made monic
    return np.r_[quad_zeros, -wz], np.r_[quad_poles, -wp], gain


def matsuda(alpha, wb, wh, N):
    """Matsuda's continued-fraction interpolation (see the module)."""
    with mpmath.workdps(60):
        m = 4 * N + 2
        pts = [mpmath.mpf(wb) * (mpmath.mpf(wh) / wb) ** (mpmath.mpf(j) / m) for j in range(m + 1)]
        # Inverse differences: d_0 = f, d_{k+1}(s) = (s - s_k) / (d_k(s) - d_k(s_k)).
        vals = [p**alpha for p in pts]
        coef = []
        for k in range(m + 1):
            coef.append(vals[k])
            vals = [None] * (k + 1) + [(pts[j] - pts[k]) / (vals[j] - vals[k])
                                       for j in range(k + 1, m + 1)]
        # Fold the continued fraction a_0 + (s - s_0)/(a_1 + (s - s_1)/(...)) into num/den.
        num, den = [coef[m]], [mpmath.mpf(1)]
        for k in range(m - 1, -1, -1):
            shifted = _polymul(den, [mpmath.mpf(1), -pts[k]])
            num, den = _polyadd(_polyscale(num, coef[k]), shifted), num
        zeros = mpmath.polyroots(_trim(num), maxsteps=500, extraprec=200)
        poles = mpmath.polyroots(_trim(den), maxsteps=500, extraprec=200)
        gain = _trim(num)[0] / _trim(den)[0]
        as_array = lambda roots: np.array([complex(r) for r in roots])  # noqa: E731
        return as_array(zeros), as_array(poles), float(gain)


def _polymul(a, b):
    out = [mpmath.mpf(0)] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _polyadd(a, b):
    n = max(len(a), len(b))
    a, b = [0] * (n - len(a)) + list(a), [0] * (n - len(b)) + list(b)
    return [x + y for x, y in zip(a, b, strict=True)]


def _polyscale(a, c):
    return [x * c for x in a]


def _trim(a):
    k = 0
    while k < len(a) - 1 and abs(a[k]) < mpmath.mpf(10) ** -40 * max(abs(x) for x in a):
        k += 1
    return a[k:]


def oustaloup_coefficients(alpha, band: tuple[float, float], order: int, h: float):
    """The sampled Oustaloup filter's coefficients [delta, b, c, d] (the modal form of
    ``FilterOperator``) as CasADi expressions of the order ``alpha`` (SX or MX), so that the
    order can be a decision variable with exact derivatives.

    Same filter and the same arithmetic as ``FilterOperator.rational`` of :func:`oustaloup`
    (the registry's ``REFERENCE_RATIONAL``) at step ``h``: poles -ω_k and zeros -ω'_k of
    the filter, their partial fractions, each mode discretised by Tustin prewarped
    at the band centre. At α = ±1 it is still a filter (the band-limited integrator or
    differentiator: every zero but one cancels a pole, whose residue is then zero), which
    lets a tuner reach the integer law continuously.
    """
    wb, wh = float(band[0]), float(band[1])
    M = 2 * order + 1
    ratio = wh / wb
    ks = range(-order, order + 1)
    zeros = [-(wb * ratio ** ((k + order + (1 - alpha) / 2) / M)) for k in ks]
    poles = [-(wb * ratio ** ((k + order + (1 + alpha) / 2) / M)) for k in ks]
    delta, b, c, d = modal_tustin(zeros, poles, wh**alpha, tustin_step((wb, wh), h))
    return ca.vertcat(*delta, *b, *c, d)
