"""The linearised closed loop in the frequency domain, as CasADi expressions in real arithmetic.

About an operating pose q* held at static equilibrium (rates zero, θ* = q* + K⁻¹ g(q*),
i* = km⁻¹ g(q*)), with the fractional integrals as exact s^-λ on the principal sheet and no
saturation, the loop is linear in the deviations (δq, δθ, δi). Per joint (diagonal
matrices), with P(s) = Jm s² + Bm s + K, P̂(s) = Ĵm s² + B̂m s + K̂, C(s) = Kp + Ki s^-λ2:

    (D s² + G + K) δq - K δθ = 0                  (G = ∂g/∂q at q*, the gravity gradient)
    -K δq + P δθ - km δi = 0
    (C K̂ K1 s^-λ1 / k̂m) δq + (kb s + C P̂ / k̂m) δθ + (L s + R - C) δi = 0

Its characteristic function, with each joint's third row multiplied by s^(λ1+λ2) so that it
is finite at s = 0, is Δ(s) = det(Q(s)) Π_j f_j(s) (θ and i eliminated joint by joint,
f_j the determinant of the joint's θ-i block). Every model and controller parameter is a
symbolic input; complex numbers are (re, im) pairs and (jω)^a = ω^a (cos aπ/2 + j sin aπ/2).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca

from .dynamics import derive_plant
from .layout import Structure, as_structure, loop_params


@dataclass(frozen=True)
class Cx:
    """A complex CasADi expression as a real and an imaginary part."""

    re: ca.SX
    im: ca.SX

    def __add__(self, o):
        o = _cx(o)
        return Cx(self.re + o.re, self.im + o.im)

    __radd__ = __add__

    def __sub__(self, o):
        o = _cx(o)
        return Cx(self.re - o.re, self.im - o.im)

    def __rsub__(self, o):
        return _cx(o) - self

    def __neg__(self):
        return Cx(-self.re, -self.im)

    def __mul__(self, o):
        o = _cx(o)
        return Cx(self.re * o.re - self.im * o.im, self.re * o.im + self.im * o.re)

    __rmul__ = __mul__

    def __truediv__(self, o):
        o = _cx(o)
        d = o.re**2 + o.im**2
        return Cx((self.re * o.re + self.im * o.im) / d, (self.im * o.re - self.re * o.im) / d)

    def __rtruediv__(self, o):
        return _cx(o) / self


def _cx(v) -> Cx:
    return v if isinstance(v, Cx) else Cx(v, ca.SX(0))


def jw_power(w: ca.SX, a) -> Cx:
    """(jω)^a on the principal branch, ω > 0."""
    mag = w**a
    return Cx(mag * ca.cos(a * ca.pi / 2), mag * ca.sin(a * ca.pi / 2))


def det(M: list[list]) -> object:
    """Determinant of a square matrix of ring elements (:class:`Cx`, polynomials, numbers).

    Laplace expansion along the rows with every minor computed once: a minor is fixed by
    its first row and its column set, so an n x n determinant costs n 2^(n-1) products
    (448 for seven joints) and no division, which keeps it exact for polynomials and
    finite for symbolic entries (no pivots to vanish).
    """
    n = len(M)
    minors: dict[tuple[int, ...], object] = {}

    def minor(cols: tuple[int, ...]) -> object:
        row = n - len(cols)
        if len(cols) == 1:
            return M[row][cols[0]]
        if cols not in minors:
            total = None
            for k, c in enumerate(cols):
                term = M[row][c] * minor(cols[:k] + cols[k + 1:])
                total = term if total is None else total + term if k % 2 == 0 else total - term
            minors[cols] = total
        return minors[cols]

    return minor(tuple(range(n)))


@lru_cache(maxsize=8)
def loop_functions(structure: Structure | int) -> dict[str, ca.Function]:
    """Frequency-domain Functions of ``(w, theta)`` for a chain structure.

    ``delta``: (re, im) of the MIMO Δ(jω) (full inertia matrix and gravity gradient),
    divided by (1 + ω²)^(n (5 + λ1 + λ2) / 2) (a positive scale: same zeros and phase);
    ``delta_joint``: (re, im) of each joint's decoupled Δ_j(jω) (its own D_jj and G_jj),
    n-vectors; ``loop``: (re, im) of each joint's decoupled loop gain L_j(jω), broken at
    the voltage (1 + L_j = 0 on the stability boundary), n-vectors.
    """
    layout = loop_params(structure)
    n = as_structure(structure).n
    w, theta = ca.SX.sym("w"), ca.SX.sym("theta", layout.size)
    th = layout.split(theta)
    plant = derive_plant(structure)
    p, k, lam1, lam2, q = th["p"], th["k"], th["lambda1"], th["lambda2"], th["q"]
    blk, g = layout.block("p").inner.split(p), layout.block("k").inner.split(k)
    D = plant.mass(q, p)
    G = ca.jacobian(plant.gravity(q, p), q)
    s = Cx(ca.SX(0), w)
    s2 = s * s

    def joint_terms(j):
        P, f, num = _joint_rows(s, jw_power(w, lam1), jw_power(w, lam2), blk, g, j)
        return f, num / (P * f)                              # K P⁻¹ (K - km F)

    terms = [joint_terms(j) for j in range(n)]
    Q = [[Cx(D[r, c], ca.SX(0)) * s2 + Cx(G[r, c] + (blk["K"][r] if r == c else 0), ca.SX(0))
          for c in range(n)] for r in range(n)]
    for j, (_, corr) in enumerate(terms):
        Q[j][j] = Q[j][j] - corr
    joint = [(Q[j][j]) * terms[j][0] for j in range(n)]
    # Δ on the axis divided by (1 + ω²)^(d/2), d = n (5 + λ1 + λ2) the degree of its leading
    # term, factor by factor (each row of Q by 1 + ω², each f_j by its own degree): a
    # positive real scale, so zeros and phase are Δ's, and seven joints stay far from
    # overflow at ω = 1e7 (|Δ| grows as ω^49 there).
    one_w2 = 1 + w**2
    Q = [[entry / one_w2 for entry in row] for row in Q]
    delta = det(Q)
    for f, _ in terms:
        delta = delta * (f / one_w2 ** ((3 + lam1 + lam2) / 2))
    loops = [_loop_gain(w, lam1, lam2, blk, g, D, G, j, s, s2) for j in range(n)]
    out = {}
    for name, values in (("delta_joint", joint), ("loop", loops)):
        out[name] = ca.Function(name, [w, theta], [ca.vertcat(*(v.re for v in values)),
                                                      ca.vertcat(*(v.im for v in values))],
                                ["w", "theta"], ["re", "im"], {"cse": True})
    out["delta"] = ca.Function("delta", [w, theta], [delta.re, delta.im], ["w", "theta"],
                               ["re", "im"], {"cse": True})
    return out


def _joint_rows(s, sl1, sl2, blk: dict, g: dict, j: int) -> tuple:
    """Joint j's motor polynomial P, its θ-i determinant f and the numerator of its
    correction K P⁻¹ (K - km F) = num / (P f), from s, s^λ1 and s^λ2 (:class:`Cx`)."""
    K, Jm, Bm, km = blk["K"][j], blk["Jm"][j], blk["Bm"][j], blk["km"][j]
    s2 = s * s
    P = Jm * s2 + Bm * s + K
    P_hat = g["Jm_hat"][j] * s2 + g["Bm_hat"][j] * s + g["K_hat"][j]
    C_scaled = g["Kp"][j] * sl2 + g["Ki"][j]                 # C s^λ2
    a3 = C_scaled * (g["K_hat"][j] * g["K1"][j] / g["km_hat"][j])  # (C K̂K1 s^-λ1/k̂m) s^(λ1+λ2)
    b3 = blk["kb"][j] * s * sl1 * sl2 + C_scaled * sl1 * P_hat / g["km_hat"][j]
    e3 = (blk["L"][j] * s + blk["R"][j]) * sl1 * sl2 - C_scaled * sl1
    f = P * e3 + km * b3                                     # det of the θ-i block
    return P, f, K * (K * f - km * (a3 * P + b3 * K))


def _loop_gain(w, lam1, lam2, blk, g, D, G, j, s, s2) -> Cx:
    """L_j = -C G_ie for joint j alone: u -> i -> θ -> q -> i_e, then i_e -> u through C."""
    K, Jm, Bm, km = blk["K"][j], blk["Jm"][j], blk["Bm"][j], blk["km"][j]
    H = K / (D[j, j] * s2 + G[j, j] + K)                      # δq / δθ
    W = km / (Jm * s2 + Bm * s + K - K * H)                   # δθ / δi
    P_hat = g["Jm_hat"][j] * s2 + g["Bm_hat"][j] * s + g["K_hat"][j]
    outer = g["K_hat"][j] * g["K1"][j] / jw_power(w, lam1) * H
    G_ie = (1 - W * (P_hat + outer) / g["km_hat"][j]) / (blk["L"][j] * s + blk["R"][j]
                                                        + blk["kb"][j] * s * W)
    C = g["Kp"][j] + g["Ki"][j] / jw_power(w, lam2)
    return -(C * G_ie)
