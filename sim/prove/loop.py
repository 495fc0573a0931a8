"""The loop matrix of a certificate on balls, and the enclosure of its determinant.

M = Σ_k c_k C_k: the C_k from the file's programs (cell midpoint, over the cell, slopes),
the c_k polynomials in three frequency variables v (:func:`variables`). Digital (dt):
v = (q, q^λ1, q^λ2), q = (1 - e^{-jωdt})/dt; continuous: v = (σ, α, β) = 1/(1 + (s, s^λ1,
s^λ2)), s = jω, which keeps M bounded up to ω = ∞. Part of the checker (:mod:`.check`).
"""

from __future__ import annotations

import math

import numpy as np
from flint import acb, arb, arb_mat

from .balls import derivatives, run, span, up
from .disks import EPS, Disk, ball, disk, grow, lin, mul, preconditioner


class Model:
    """The certificate with its program inputs (θ_0, the directions, the ranges' ends) and
    its margin tests (:func:`margin_tests`)."""

    def __init__(self, cert: dict):
        self.c, ranges = cert, cert["ranges"]
        self.tests = margin_tests(cert["shape"][1], cert["disk"], cert["delay"])
        self.data = [[arb(v) for v in cert["theta"]], [arb(x) for r in ranges
                                                        for x in r["direction"]],
                     [arb(r["lo"]) for r in ranges], [arb(r["hi"]) for r in ranges]]


def margin_tests(n: int, disk: float | None, delay: float | None) -> list[tuple]:
    """The floors' tests (region, α or τ, channels): channel j alone, then all at once (two
    joints), disk before delay. Scaling the gains of the channels by f makes Φ_f/Φ =
    det(I - (1 - f) T) over them (:mod:`.check`), so the disk floor α (f = (2 + αx)/(2 - αx),
    |x| <= 1) asks det(2I + αx(2T - I)) ≠ 0 and the delay floor τ (f = e^(-jφ), 0 <= φ <= ωτ)
    det(I - yT) ≠ 0, y = 1 - f."""
    floors = [(region, x) for region, x in (("disk", disk), ("arc", delay)) if x]
    return [(*f, [j]) for f in floors for j in range(n)] + [(*f, [0, 1]) for f in floors
                                                            if n == 2]


def variables(cert: dict, w, top: bool = False) -> list:
    """The frequency variables v for ω in the real ball w (``top``: w holds 1/ω instead)."""
    dt = cert["dt"]
    r, phase = (2 * (w * dt / 2).sin() / dt, arb.pi() / 2 - w * dt / 2) if dt else (
        w, arb.pi() / (-2 if top else 2))  # (jω)^e, or 1/(jω)^e from 1/ω
    z = [(r ** e if r > 0 else arb(0).union(r.upper() ** e)) * acb(0, e * phase).exp()
         for e in (arb(1), *map(arb, cert["orders"]))]
    return z if dt else [x / (x + 1) if top else 1 / (1 + x) for x in z]


def coefficients(cert: dict, x, y, z) -> list:
    """The c_k at v = (x, y, z) and their derivatives in x, y and z: rows of seven."""
    one, o = acb(1), acb(0)
    if cert["dt"] is not None:
        h, k = arb(cert["dt"]), cert["delay_steps"]
        return [[one, x, (1 - h * x) ** (k + 1), y * z, y, z, one],
                [o, one, -(k + 1) * h * (1 - h * x) ** k, o, o, o, o],
                [o, o, o, z, one, o, o], [o, o, o, y, o, one, o]]
    return [[one, x, x, (1 - y) * (1 - z), (1 - y) * z, y * (1 - z), y * z],
            [o, one, one, o, o, o, o], [o, o, o, z - 1, -z, 1 - z, z],
            [o, o, o, y - 1, 1 - y, -y, y]]


def blocks(cert: dict, out: list) -> tuple[list, list]:
    """A program's outputs as the state blocks (digital: [A, B] dt; continuous: X, Y, Z)
    and the controller rows Kp_j M0_j, Ki_j M0_j, Kp_j M1_j, Ki_j M1_j."""
    (nx, n), it = cert["shape"], iter(out)

    def take(rows: int, cols: int) -> list:
        return [[next(it) for _ in range(cols)] for _ in range(rows)]

    state = take(nx, nx + n) if cert["dt"] is not None else [take(nx, nx), take(nx, nx),
                                                             take(nx, n)]
    rows = [take(n, nx) for _ in range(4)]
    if next(it, None) is not None:
        raise ValueError("the program's outputs do not match the loop's shape")
    return state, rows


def matrices(cert: dict, out: list, slope: list | None = None) -> list:
    """C_0 ... C_6: the state rows [X, 0], [Y, 0], [0, Z] (digital: -(A_d - I)/dt, A_d,
    B_d/dt from the exponential of [[A, B], [0, 0]] dt), the controller rows [Kp_j M0_j, I],
    Ki_j M0_j, Kp_j M1_j, Ki_j M1_j; with a coordinate's ``slope`` (``out`` over the cell)
    their derivatives in it (digital: the corner of the exponential of [[Z, Z'], [0, Z]])."""
    (nx, n), o = cert["shape"], int(slope is None)
    size, zero = nx + n, [[arb(0)] * (nx + n)] * n
    state, rows = blocks(cert, out if o else slope)
    if cert["dt"] is not None:
        h, Z = arb(cert["dt"]), blocks(cert, out)[0] + zero
        E = arb_mat(Z if o else [a + b for a, b in zip(Z, state + zero, strict=True)]
                    + [[arb(0)] * size + z for z in Z]).exp()
        c = (1 - o) * size
        Ad = [[E[i, c + j] for j in range(nx)] for i in range(nx)]
        state = [[[-(x - o * (i == j)) / h for j, x in enumerate(r)] for i, r in enumerate(Ad)],
                 Ad, [[E[i, c + nx + j] / h for j in range(n)] for i in range(nx)]]
    C = [[[arb(0)] * size for _ in range(size)] for _ in range(7)]
    for k, S in enumerate(state):
        for i, row in enumerate(S):
            C[k][i][nx * (k == 2):nx * (k == 2) + len(row)] = row
    for k, R in enumerate(rows):
        for j, row in enumerate(R):
            C[3 + k][nx + j][:nx] = row
            C[3][nx + j][nx + j] = arb(o)
    return C


def centred(at, whole, rates: list, box: list, mid: list):
    """The mean-value form at + Σ_i rates_i (x_i - m_i) over the cell, within the direct
    enclosure ``whole`` where they meet."""
    v = at + sum((r * (x - m) for r, x, m in zip(rates, box, mid, strict=True)), arb(0))
    return v.intersection(whole) if v.overlaps(whole) else v


def terms(model: Model, box: list) -> dict:
    """The C_k at the parameter cell's midpoint and over it, and their slopes in each
    coordinate (disks, stacked on the first axis)."""
    c, m = model.c, len(box)
    balls, mid = [span(lo, hi) for lo, hi in box], [(lo + hi) / 2 for lo, hi in box]
    at = [derivatives(x, m) for x in run(c["values"], [[arb(v) for v in mid], *model.data], 1)]
    over = [derivatives(x, m) for x in run(c["values"], [balls, *model.data], 2)]
    values = [centred(a[0], o[0], o[1], balls, mid) for a, o in zip(at, over, strict=True)]
    slopes = [matrices(c, values, [centred(a[1][i], o[1][i], o[2][i], balls, mid)
                                   for a, o in zip(at, over, strict=True)]) for i in range(m)]
    return {"offsets": [acb(x - xm) for x, xm in zip(balls, mid, strict=True)],
            "mid": disk(matrices(c, [a[0] for a in at])),
            "over": disk(matrices(c, values)),
            "d": disk([[C[k] for C in slopes] for k in range(7)]) if box else None}


def frequencies(cert: dict, lo, hi) -> tuple[list, list]:
    """v over ω in [lo, hi] (hi None: ∞) and at a point of it: √(lo hi), hi/2 from 0, 2 lo
    to ∞; lo = hi: that point, a float or a ball (None: ∞)."""
    if lo is hi:
        at = variables(cert, arb(0 if lo is None else lo), lo is None)
        return at, at
    centre = 2 * lo if hi is None else hi / 2 if lo == 0 else \
        min(max(math.sqrt(lo) * math.sqrt(hi), lo), hi)
    over = variables(cert, span(0, up(1 / arb(lo))), True) if hi is None else \
        variables(cert, span(lo, hi))
    return over, variables(cert, arb(centre))


def enclosure(cert: dict, groups: list, margins: bool = False) -> list[tuple[acb, dict]]:
    """For each parameter cell's terms t and each [lo, hi] of its intervals (``groups``:
    pairs of them, enclosed together): N = det(G M) = 1 + tr F + e_2 + R as a ball
    (:mod:`.check`; tr F = Σ_v δ_v tr G D_v, δ_0 = 1, D_0 = E), and det G (its sign and
    diag U), with ``margins`` T (:func:`transfer`), and each coordinate's share of the
    width (for the prover)."""
    found = [frequencies(cert, lo, hi) for _, omegas in groups for lo, hi in omegas]
    c = disk([coefficients(cert, *over) for over, _ in found])
    deltas = [[acb(1), *t["offsets"], *(x - m for x, m in zip(over, at, strict=True))]
              for t, (over, at) in zip([t for t, w in groups for _ in w], found, strict=True)]
    reach, (n, v) = np.array([[up(abs(x)) for x in row] for row in deltas]), np.shape(deltas)
    cuts = np.cumsum([len(omegas) for _, omegas in groups])[:-1]

    def each(c: Disk, key: str) -> Disk:
        """:func:`.disks.lin` of c's rows with their own cell's C_k (t[key])."""
        parts = [lin(Disk(m, r), t[key]) for (t, _), m, r in zip(
            groups, np.split(c.m, cuts), np.split(c.r, cuts), strict=True)]
        return Disk(*(np.concatenate(x) for x in zip(*parts, strict=True)))

    M = each(disk([coefficients(cert, *at)[0] for _, at in found]), "mid")
    with np.errstate(all="ignore"):
        U, P, sign = preconditioner(M.m)
        G = Disk(U @ P, grow(EPS * (abs(U) @ abs(P))))  # holds the exact G = U P
        size, g = U.shape[-1], Disk(G.m[:, None], G.r[:, None])
        E = mul(G, M)
        D = [Disk((E.m - np.eye(size))[:, None],
                  grow(E.r + EPS * (abs(E.m) + np.eye(size)))[:, None])]
        if groups[0][0]["d"] is not None:
            D.append(mul(g, each(Disk(c.m[:, 0], c.r[:, 0]), "d")))
        D.append(mul(g, each(Disk(c.m[:, 1:], c.r[:, 1:]), "over")))
        F = Disk(*(np.concatenate(x, axis=1) for x in zip(*D, strict=True)))  # E, G D_v ...
        trace = Disk(np.trace(F.m, axis1=2, axis2=3),
                     grow(np.trace(F.r + EPS * abs(F.m), axis1=2, axis2=3)))
        turned = [x.transpose(0, 1, 3, 2).reshape(n, v, -1).transpose(0, 2, 1) for x in F]
        square = mul(Disk(F.m.reshape(n, v, -1), F.r.reshape(n, v, -1)), Disk(*turned))
        B = grow(np.einsum("bv,bvij->bij", reach, abs(F.m) + F.r))  # >= Σ_v |δ_v| |G D_v|
        s, off = np.ones((n, size)), B * (1 - np.eye(size))
        for _ in range(8):  # balance the off-diagonal row and column sums (Osborne)
            rows = s * np.einsum("bij,bj->bi", off, 1 / s)
            cols = np.einsum("bj,bji->bi", s, off) / s
            s = s * 2.0 ** np.round(0.5 * np.log2(np.where((rows > 0) & (cols > 0),
                                                           cols / rows, 1)))
        r = grow(np.sqrt(((B * s[:, :, None] / s[:, None, :]) ** 2).sum(2))) + 2.0**-500
        e = np.zeros((n, size + 1))
        e[:, 0] = 1
        for x in r.T:  # e_k(r), every term >= 0
            e[:, 1:] = e[:, 1:] + x[:, None] * e[:, :-1]
        d = disk(deltas)
        quad = mul(Disk(d.m[:, None], d.r[:, None]), mul(square, Disk(d.m[..., None],
                                                                      d.r[..., None])))
        rest = grow(e[:, 3:].sum(1))  # not finite: a ball of every number (flint), no bound
        if margins:
            T, tshares = transfer(cert, G, F, B, s, d, Disk(c.m[:, 0, 3], c.r[:, 0, 3]))
        one = np.abs(trace.m) + trace.r
        shares = reach * one + reach**2 * (abs(np.einsum("bvv->bv", square.m) - trace.m**2)
                                           + np.einsum("bvv->bv", square.r) + 2 * one * trace.r) / 2
    out = []
    for k, row in enumerate(deltas):
        tr = [ball(m, x) for m, x in zip(trace.m[k], trace.r[k], strict=True)]
        linear = sum((x * y for x, y in zip(row, tr, strict=True)), acb(0))
        rad = arb(0, float(rest[k]))
        got = {"det": (sign[k], np.diagonal(U[k])), "shares": shares[k, 1:].tolist()}
        if margins:
            got["T"], got["margin shares"] = [[ball(m, x) for m, x in zip(*row, strict=True)]
                                              for row in zip(T.m[k], T.r[k], strict=True)], \
                tshares[k].tolist()
        out.append((1 + linear + (linear * linear - ball(quad.m[k, 0, 0], quad.r[k, 0, 0])) / 2
                    + acb(rad, rad), got))
    return out


def transfer(cert: dict, G: Disk, F: Disk, B: np.ndarray, s: np.ndarray, d: Disk,
             c3: Disk) -> tuple[Disk, np.ndarray]:
    """T = I - c_3 S over each cell (and each coordinate's share of its width, for the
    prover), S = (M^-1)_RR the block of the controller rows and the
    input columns R, c_3 their identity block's coefficient: the loop's complementary
    sensitivity broken at the voltages. M^-1 = (I + F)^-1 G = G - F G + F (I + F)^-1 F G,
    so with Γ = G E_R and Y = F Γ (|Y| <= Σ_v |δ_v| |F_v Γ| =: Y+), S ∈ Γ_R - Σ_v δ_v (F_v Γ)_R
    + Q, |Q| <= B W, W_kj = Y+_kj + ρ_k/s_k 1/(1 - β) max_i s_i Y+_ij >= |(I + F)^-1 Y|
    (ρ_k = Σ_i s_k B_ki/s_i >= row k's sum of |F| after the similarity s, β = max ρ < 1)."""
    nx = cert["shape"][0]
    gm, gr = G.m[..., nx:], G.r[..., nx:]
    X = mul(F, Disk(gm[:, None], gr[:, None]))
    xm, xr, am = X.m[:, :, nx:], X.r[:, :, nx:], abs(d.m)
    rows = grow((B * s[:, :, None] / s[:, None, :]).sum(2))
    beta = rows.max(1)
    q = np.where(beta < 1, grow(1 / (1 - beta)), np.inf)
    Y = grow(np.einsum("bv,bvij->bij", am + d.r, abs(X.m) + X.r))
    W = grow(Y + grow(rows / s)[:, :, None] * q[:, None, None]
             * grow((s[:, :, None] * Y).max(1))[:, None, :])
    rad = grow(gr[:, nx:] + np.einsum("bv,bvij->bij", am, xr) + np.einsum(
        "bv,bvij->bij", d.r, abs(xm) + xr) + EPS * (abs(gm[:, nx:]) + np.einsum(
            "bv,bvij->bij", am, abs(xm)))) + grow(B @ W)[:, nx:]
    S, (cm, cr) = Disk(gm[:, nx:] - np.einsum("bv,bvij->bij", d.m, xm), rad), (
        c3.m[:, None, None], c3.r[:, None, None])
    return Disk(np.eye(gm.shape[-1]) - cm * S.m, grow(
        abs(cm) * S.r + cr * (abs(S.m) + S.r) + EPS * (abs(cm * S.m) + 1))), (
            abs(cm) * (am + d.r)[:, 1:, None] * (abs(xm) + xr)[:, 1:].max(3)).max(2)


def scale(det: tuple) -> acb:
    """1/det G (Φ = N/det G), exactly for the float factors of G: ±Π diag U."""
    return 1 / math.prod((acb(z.real, z.imag) for z in det[1]), start=acb(det[0]))
