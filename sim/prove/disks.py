"""Verified midpoint-radius arithmetic on IEEE doubles, for the checker's matrix algebra.

A :class:`Disk` holds complex midpoints and radii: every exact value lies within r of m.
A product's rounding, for inner sizes below 2^10, is at most EPS |A||B| (the error of a
float dot product of length n is at most about n u |a||b|, u = 2^-53, in any order of
summation, as BLAS may choose); each radius computed in floats is raised by GROW and TINY
above the exact one (its own rounding, and underflow); every flint ball is widened to a
disk that holds it (after Rump's verification methods). Part of the certificate checker:
numpy, python-flint and the standard library only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from flint import acb, arb

EPS = 2.0**-40  # a float product's rounding, relative to |A||B| (inner sizes below 2^10)
GROW = 1 + 2.0**-40  # raises a radius computed in floats above the exact one
TINY = 2.0**-1000  # ... and above underflow


class Disk(NamedTuple):
    """Complex midpoints m and radii r >= 0 (arrays of one shape): each entry within r of m."""

    m: np.ndarray
    r: np.ndarray


def grow(r: np.ndarray) -> np.ndarray:
    return r * GROW + TINY


def disk(balls) -> Disk:
    """flint balls (arb or acb; an array of them as nested lists) as disks that hold them."""
    flat = np.array(balls, dtype=object)
    m = np.array([complex(b) for b in flat.flat]).reshape(flat.shape)
    r = np.array([float(b.rad()) for b in flat.flat]).reshape(flat.shape)
    return Disk(m, grow(r + 2**-52 * abs(m)))


def ball(m: complex, r: float):
    """A disk's entry as an acb ball (its square)."""
    return acb(arb(m.real, r), arb(m.imag, r))


def lin(c: Disk, C: Disk) -> Disk:
    """Σ_k c_k C_k over the first axis of ``C`` (``c``: (..., K) disks)."""
    shape, (cm, Cm) = C.m.shape[1:], (abs(c.m), abs(C.m))
    Cr, Cw = (x.reshape(len(x), -1) for x in (C.r, Cm + C.r))
    r = cm @ Cr + c.r @ Cw + EPS * (cm @ Cm.reshape(len(Cm), -1))
    return Disk((c.m @ C.m.reshape(len(Cm), -1)).reshape(*c.m.shape[:-1], *shape),
                grow(r).reshape(*c.m.shape[:-1], *shape))


def mul(A: Disk, B: Disk) -> Disk:
    """The matrix product (batched as numpy's @)."""
    am, bm = abs(A.m), abs(B.m)
    return Disk(A.m @ B.m, grow(am @ B.r + A.r @ (bm + B.r) + EPS * (am @ bm)))


def invert(X: np.ndarray) -> np.ndarray:
    """A float inverse (any matrix does: NaN where X is singular)."""
    try:
        return np.linalg.inv(X)
    except np.linalg.LinAlgError:
        return np.full(X.shape, np.nan)
