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


def preconditioner(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Float factors U, P of a G = U P with G X ≈ I, for each matrix of X (batched): U upper
    triangular, P a unit lower triangular matrix with its columns permuted, both inverses of
    a float LU of X with row pivoting; det G = det P Π diag U = ±Π diag U exactly (the sign
    returned). Any G is sound; where X is singular or not finite, G = I."""
    size, b = X.shape[-1], np.arange(len(X))
    bad = ~np.isfinite(X).all((1, 2))
    A, perm, sign = np.where(bad[:, None, None], np.eye(size), X), np.tile(np.arange(size), (
        len(X), 1)), np.ones(len(X))
    for k in range(size):  # A = L U in place, rows swapped as perm says
        p = k + np.argmax(abs(A[:, k:, k]), axis=1)
        A[b, k], A[b, p], perm[b, k], perm[b, p] = A[b, p], A[b, k], perm[b, p], perm[b, k]
        sign, zero = np.where(p == k, sign, -sign), A[:, k, k] == 0
        A[zero, k, k] = 1.0
        A[:, k + 1:, k] /= A[:, k, k, None]
        A[:, k + 1:, k + 1:] -= A[:, k + 1:, k, None] * A[:, None, k, k + 1:]
    lower = np.tril(np.linalg.inv(np.tril(A, -1) + np.eye(size)), -1) + np.eye(size)
    upper = np.triu(np.linalg.inv(np.triu(A)))
    return upper, np.take_along_axis(lower, np.argsort(perm)[:, None, :], axis=2), sign
