"""The checker's part for digital-loop certificates (``fracjoint-rigorous-digital-1``).

From the file alone, for each parameter cell X and frequency cell W: the loop matrices
(the serialised programs at X's midpoint x_m, over X, and their slopes), A_d and B_d by the
ball exponential of Z = [[A, B], [0, 0]] dt (their slopes: the corner of the exponential of
[[Z, Z'], [0, Z]]), and the matrix, affine in the six coefficients c = (1, q, (1 - dt q)^(d+1),
ab, a, b) on the contour q = (1 - e^{-jω dt})/dt, a = q^λ1, b = q^λ2,

    M = Σ_k c_k C_k = [[A_d q - (A_d - I)/dt, (1 - dt q)^(d+1) B_d/dt],
                       [(Kp_j b + Ki_j)(M0_j a + M1_j) (row j), a b I]].

Over X x W, with G a float inverse of M at the cell's centre and D_v the derivatives of M
over the cell (mean value: v runs over X's coordinates and q, a, b, δ_v their ranges less
the centre), G M = I + F, F = E + Σ_v δ_v G D_v, E = G M_m - I, and

    N = det(G M) ∈ 1 + e_1 + e_2 + R,  e_1 = tr F,  e_2 = ((tr F)² - tr F²)/2,
    |R| <= Σ_(k>=3) e_k(r),

r_i the 2-norm of row i of Σ_v |δ_v| |G D_v| (|E| with weight 1) after a diagonal
similarity by powers of two (Osborne balancing; any similarity keeps det(I + F)): the
principal minors of order k >= 3, each at most its rows' product (Hadamard). Φ̂ = det M =
N / det G is nonzero exactly where N is; a cover cell stores N, a spine cell Φ̂.

The 12 x 12 algebra runs in verified midpoint-radius arithmetic on doubles (:mod:`.disks`);
the scalars, the determinants and the tests are flint's.
Then each enclosure is inside the stored one and in the half-plane of the value at the
cell's start, the margin tests hold on the variants' first-order forms (N/det G with the
terms [1, tr F_v ..., e_2 + R], combined before their balls: :func:`.model.holds`), the
cells cover ω from 0 to π/dt, and the argument increments at x_m count no closed-loop mode
with |z| >= 1.
"""

from __future__ import annotations

import numpy as np
from flint import acb, acb_mat, arb, arb_mat

from .disks import EPS, Disk, ball, disk, grow, invert, lin, mul
from .model import bound, centre, centred, fixed, half, mix, run, span, up, verdict


def loop(cert: dict, parts: list, slopes: list) -> dict:
    """The matrices (lists of balls) from the program's outputs, with each slope's."""
    nx, n = cert["shape"]
    h, size = arb(cert["dt"]), nx + n
    if len(parts) != nx * size + 2 * n * nx + 2 * n + 2:
        raise ValueError("the program's outputs do not match the loop's shape")

    def split(v):
        it = iter(v)
        m = {"A": [[next(it) for _ in range(nx)] for _ in range(nx)],
             "B": [[next(it) for _ in range(n)] for _ in range(nx)]}
        m["M0"] = [[next(it) for _ in range(nx)] for _ in range(n)]
        m["M1"] = [[next(it) for _ in range(nx)] for _ in range(n)]
        m["Kp"], m["Ki"] = [next(it) for _ in range(n)], [next(it) for _ in range(n)]
        m["Z"] = [[x * h for x in m["A"][i] + m["B"][i]] for i in range(nx)] \
            + [[arb(0)] * size for _ in range(n)]
        return m

    out = split(parts)
    E = arb_mat(out["Z"]).exp()
    out["Ad"] = [[E[i, j] for j in range(nx)] for i in range(nx)]
    out["Bd"] = [[E[i, nx + j] for j in range(n)] for i in range(nx)]
    out["d"] = []
    for row in slopes:
        d = split(row)
        E = arb_mat([out["Z"][i] + d["Z"][i] for i in range(size)]
                    + [[arb(0)] * size + out["Z"][i] for i in range(size)]).exp()
        d["Ad"] = [[E[i, size + j] for j in range(nx)] for i in range(nx)]
        d["Bd"] = [[E[i, size + nx + j] for j in range(n)] for i in range(nx)]
        out["d"].append(d)
    return out


def matrices(cert: dict, m: dict, d: dict | None = None) -> list:
    """C_0 ... C_5 of M (module docstring) as lists of balls; with ``d`` (a coordinate's
    slopes, ``m`` the values over the cell) their derivatives."""
    nx, n = cert["shape"]
    h, size = arb(cert["dt"]), nx + n
    C = [[[arb(0)] * size for _ in range(size)] for _ in range(6)]

    def times(x: str, y: str, j: int, k: int):  # (x_j y_jk)', or x_j y_jk
        return m[x][j] * m[y][j][k] if d is None else d[x][j] * m[y][j][k] + \
            m[x][j] * d[y][j][k]

    g = m if d is None else d
    for i in range(nx):
        for j in range(nx):
            C[0][i][j], C[1][i][j] = -(g["Ad"][i][j] - (i == j and d is None)) / h, g["Ad"][i][j]
        for j in range(n):
            C[2][i][nx + j] = g["Bd"][i][j] / h
    for j in range(n):
        for k in range(nx):
            for c, (x, y) in zip((0, 3, 4, 5), (("Ki", "M1"), ("Kp", "M0"), ("Ki", "M0"),
                                                ("Kp", "M1")), strict=True):
                C[c][nx + j][k] = times(x, y, j, k)
        C[3][nx + j][nx + j] = arb(int(d is None))
    return C


def qab(cert: dict, w):
    """(q, q^λ1, q^λ2) for ω in the real ball w ⊂ [0, π/dt]."""
    h = arb(cert["dt"])
    r, phase = 2 * (w * h / 2).sin() / h, arb.pi() / 2 - w * h / 2
    return [(r ** e if r > 0 else arb(0).union(r.upper() ** e)) * acb(0, e * phase).exp()
            for e in (arb(1), *(arb(v) for v in cert["orders"]))]


def coefficients(cert: dict, q, a, b) -> list:
    """c = (1, q, (1 - dt q)^(d+1), ab, a, b) and its derivatives in q, a and b (balls)."""
    h, k = arb(cert["dt"]), cert["delay_steps"]
    one, zero = acb(1), acb(0)
    return [[one, q, (1 - h * q) ** (k + 1), a * b, a, b],
            [zero, one, -(k + 1) * h * (1 - h * q) ** k, zero, zero, zero],
            [zero, zero, zero, b, one, zero], [zero, zero, zero, a, zero, one]]


def enclosure(cert: dict, t: dict, omegas: list) -> list[tuple[list, list, dict]]:
    """N = det(G M) over each [lo, hi] of ``omegas`` x the parameter cell (module docstring),
    all at once, as first-order forms: the terms [1, tr E, tr G D_v ..., e_2 + R] of the
    weights [1, 1, δ_v ..., 1], and what the prover reads: G and each coordinate's share (its
    first- and second-order terms), the cell's coordinates, then q, a and b."""
    centres = [qab(cert, arb(centre(lo, hi) if lo > 0 else hi / 2)) for lo, hi in omegas]
    cells = [qab(cert, span(lo, hi)) for lo, hi in omegas]
    c = disk([coefficients(cert, *x) for x in cells])
    box = [acb(x - xm) for x, xm in zip(t["box"], t["x_mid"], strict=True)]
    deltas = [[acb(1), *box, *(x - m for x, m in zip(cell, centre, strict=True))]
              for cell, centre in zip(cells, centres, strict=True)]
    reach, (n, v) = np.array([[up(abs(x)) for x in row] for row in deltas]), np.shape(deltas)
    M = lin(disk([coefficients(cert, *x)[0] for x in centres]), t["mid"])
    with np.errstate(all="ignore"):
        G = np.array([invert(x) for x in M.m])
        size = G.shape[-1]
        E = mul(Disk(G, np.zeros(G.shape)), M)
        g = Disk(G[:, None], np.zeros(G[:, None].shape))  # G beside each G D_v
        D = [Disk((E.m - np.eye(size))[:, None], grow(E.r + EPS * (abs(E.m) + np.eye(size)))[
            :, None])]
        if t["d"] is not None:
            D.append(mul(g, lin(Disk(c.m[:, 0], c.r[:, 0]), t["d"])))
        D.append(mul(g, lin(Disk(c.m[:, 1:], c.r[:, 1:]), t["over"])))
        F = Disk(*(np.concatenate(x, axis=1) for x in zip(*D, strict=True)))  # E, G D_v ...
        trace = Disk(np.trace(F.m, axis1=2, axis2=3), grow(np.trace(F.r + EPS * abs(F.m),
                                                                    axis1=2, axis2=3)))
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
        finite = np.isfinite(e[:, 3:].sum(1)) & np.isfinite(abs(trace.m) + trace.r).all(1) \
            & np.isfinite(abs(quad.m) + quad.r).all((1, 2))  # else no bound at all
        rest = np.where(finite, grow(e[:, 3:].sum(1)), np.inf)
        one = np.abs(trace.m) + trace.r  # the shares, for the prover's choice alone
        shares = reach * one + reach**2 * (abs(np.einsum("bvv->bv", square.m) - trace.m**2)
                                           + np.einsum("bvv->bv", square.r) + 2 * one * trace.r) / 2
    out = []
    for k, row in enumerate(deltas):
        tr = [ball(m, x) for m, x in zip(trace.m[k], trace.r[k], strict=True)]
        linear = sum((x * y for x, y in zip(row, tr, strict=True)), acb(0))
        rad = arb(0, float(rest[k]))
        out.append(([acb(1), *tr, (linear * linear - ball(quad.m[k, 0, 0], quad.r[k, 0, 0])) / 2
                     + acb(rad, rad)], [acb(1), *row, acb(1)],
                    {"G": G[k], "shares": shares[k, 1:].tolist()}))
    return out


def scale(G: np.ndarray):
    """1/det G (Φ̂ = N/det G), exactly for the float matrix G."""
    return 1 / acb_mat([[acb(z.real, z.imag) for z in row] for row in G]).det()


def point(cert: dict, t: dict, w):
    """Φ̂ at the parameter cell's midpoint, ω = w (a ball)."""
    c = coefficients(cert, *((acb(0),) * 3 if w == 0 else qab(cert, w)))[0]
    return sum((x * acb_mat(C) for x, C in zip(c, t["exact"], strict=True)),
               acb(0) * acb_mat(t["exact"][0])).det()


def terms(model, box: list, variant: int) -> dict:
    """A variant's loop at the cell's midpoint (C_k as disks, and as balls for
    :func:`point`) and over it (C_k and their slopes, stacked on the first axis)."""
    data, c = model.data[variant], model.c
    balls, mid = [span(lo, hi) for lo, hi in box], [(lo + hi) / 2 for lo, hi in box]
    point = [[arb(v) for v in mid], *data]
    at, at_slope = run(c["values"], point)[0], run(c["slopes"], point)[0]
    over, slope, curv = (run(c[k], [balls, *data])[0] for k in ("values", "slopes", "curvature"))
    size, m = len(at), len(box)
    over = [centred(at[k], over[k], slope[k::size], balls, mid) for k in range(size)]
    rows = [[centred(at_slope[k + size * i], slope[k + size * i], curv[k + size * i::size * m],
                     balls, mid) for k in range(size)] for i in range(m)]
    fixed(rows)
    at, over = loop(c, at, []), loop(c, over, rows)
    exact = matrices(c, at)
    slopes = [matrices(c, over, d) for d in over["d"]]
    return {"mid": disk(exact), "exact": exact,
            "over": disk(matrices(c, over)), "box": balls, "x_mid": mid,
            "d": disk([[C[k] for C in slopes] for k in range(6)]) if slopes else None}


def judge(model, variants: list, omegas: list, margins: bool = True) -> list[tuple]:
    """For each [a, b] of ``omegas`` x the cell: N, its weights, what :func:`enclosure` tells
    the prover, the margin tests and (lazily, one list per test) their coefficients' forms of
    Φ̂ = N/det G."""
    tests = model.tests if margins else []
    found = [enclosure(model.c, x, omegas) for x in (variants if tests else variants[:1])]

    def polys(k: int):
        if tests:
            phi = [[scale(f[k][2]["G"]) * x for x in f[k][0]] for f in found]
            yield from ([mix(phi, m) for m in x[2]] for x in tests)

    return [(bound(form, weights), weights, got, tests, polys(k))
            for k, (form, weights, got) in enumerate(found[0])]


def tests(model, variants: list, cells: list, margins: bool = True,
          facing=None) -> list[str | None]:
    """Cells of one parameter cell: each enclosure inside the stored one and free of 0 (with
    ``facing``: Φ̂'s, in the open half-plane Re(z facing) > 0, else N's), and (``margins``)
    every margin test."""
    ok = [c["kind"] == "mid" and 0 <= c["omega"][0] < c["omega"][1] for c in cells]
    if not all(ok):
        return ["untested: a cell beside it is malformed" if good else
                f"a {c['kind']} cell cannot span ω in {c['omega']}" for c, good in zip(
                    cells, ok, strict=True)]
    out = []
    for cell, (value, weights, got, checks, polys) in zip(
            cells, judge(model, variants, [c["omega"] for c in cells], margins), strict=True):
        value = value if facing is None else value * scale(got["G"])
        out.append(verdict(value, cell, facing, "Φ", checks, polys, weights))
    return out


def count(model, cells: list) -> str | None:
    """The spine's closed-loop modes with |z| >= 1: -Δarg Φ̂/π from ω = 0 to π/dt, the
    increments summed over cells that each lie in an open half-plane through 0."""
    cert = model.c
    end = arb.pi() / arb(cert["dt"])
    if not (arb(cert["end"]) >= end and arb(cells[-1]["omega"][0]) < end):
        return "the last frequency cell does not hold π/dt"
    t, winding = terms(model, cells[0]["box"], 0), arb(0)
    values = [point(cert, t, arb(c["omega"][0])) for c in cells] + [point(cert, t, end)]
    for cell, va, vb in zip(cells, values[:-1], values[1:], strict=True):
        r = acb(float(va.real.mid()), -float(va.imag.mid()))
        why = tests(model, [t], [cell], False, r)[0]
        if why:
            return why
        winding += half(vb * r) - half(va * r)
    zeros = (-winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"closed-loop modes with |z| >= 1: {zeros}"
