"""The checker's part for digital-loop certificates (``fracjoint-rigorous-digital-1``).

From the file alone, for each parameter cell X and frequency cell W: the loop matrices
(the serialised programs at X's midpoint x_m, over X, and their slopes), A_d and B_d by the
ball exponential of Z = [[A, B], [0, 0]] dt (their slopes: the corner of the exponential of
[[Z, Z'], [0, Z]]), the matrix

    M(x, q, a, b) = [[A_d q - (A_d - I)/dt, (1 - dt q)^(d+1) B_d/dt],
                     [(Kp_j b + Ki_j)(M0_j a + M1_j) (row j), a b I]],   a = q^λ1, b = q^λ2,

on the contour q = (1 - e^{-jω dt})/dt, and the enclosure of Φ̂ = det M over X x W:
det M_m (1 + e_1 + e_2 + R), G = M_m⁻¹ at the cell's centre, F = Σ_v δ_v G D_v with D_v the
derivatives over the cell, e_1 = tr F, e_2 = ((tr F)² - tr F²)/2, and |R| <= Π(1 + r_i) - 1 -
e_1(r) - e_2(r) with r_i the rows' 2-norms of Σ_v |δ_v| |G D_v| after a diagonal similarity.
Then each enclosure is inside the stored one and in the half-plane of the value at the
cell's start, the margin tests hold on the variants' first-order forms
det M_m + Σ_v det M_m tr(G D_v) δ_v + det M_m (e_2 + R), combined before their balls are
taken (:func:`.model.holds`), the cells cover ω from 0 to π/dt, and the argument
increments at x_m count no closed-loop mode with |z| >= 1.
"""

from __future__ import annotations

import itertools
import math

from flint import acb, acb_mat, arb, arb_mat

from .model import bound, centred, fixed, half, mix, run, span, up, verdict


def loop(cert: dict, parts: list, slopes: list) -> dict:
    """The matrices (lists of balls) from the program's outputs, with each slope's."""
    nx, n = cert["shape"]
    h = arb(cert["dt"])
    if len(parts) != nx * (nx + n) + 2 * n * nx + 2 * n + 2:
        raise ValueError("the program's outputs do not match the loop's shape")

    def split(v):
        it = iter(v)
        m = {"A": [[next(it) for _ in range(nx)] for _ in range(nx)],
             "B": [[next(it) for _ in range(n)] for _ in range(nx)]}
        m["M0"] = [[next(it) for _ in range(nx)] for _ in range(n)]
        m["M1"] = [[next(it) for _ in range(nx)] for _ in range(n)]
        m["Kp"], m["Ki"] = [next(it) for _ in range(n)], [next(it) for _ in range(n)]
        m["Z"] = [[x * h for x in m["A"][i] + m["B"][i]] for i in range(nx)] \
            + [[arb(0)] * (nx + n) for _ in range(n)]
        return m

    out = split(parts)
    E = arb_mat(out["Z"]).exp()
    out["Ad"] = [[E[i, j] for j in range(nx)] for i in range(nx)]
    out["Bd"] = [[E[i, nx + j] for j in range(n)] for i in range(nx)]
    out["d"] = []
    size = nx + n
    for row in slopes:
        d = split(row)
        E = arb_mat([out["Z"][i] + d["Z"][i] for i in range(size)]
                    + [[arb(0)] * size + out["Z"][i] for i in range(size)]).exp()
        d["Ad"] = [[E[i, size + j] for j in range(nx)] for i in range(nx)]
        d["Bd"] = [[E[i, size + nx + j] for j in range(n)] for i in range(nx)]
        out["d"].append(d)
    return out


def matrix(cert: dict, m: dict, q, a, b, part: str, d: dict | None = None):
    """M, or its derivative in q, a, b or (with ``d``) a cell coordinate ("x")."""
    nx, n = cert["shape"]
    h, k = arb(cert["dt"]), cert["delay_steps"]
    hold = (1 - h * q) ** (k + 1)
    rows = []
    for i in range(nx):
        Ad, Bd = m["Ad"][i], m["Bd"][i]
        if part == "M":
            rows.append([Ad[j] * q - (Ad[j] - (i == j)) / h for j in range(nx)]
                        + [hold * Bd[j] / h for j in range(n)])
        elif part == "q":
            rows.append([acb(x) for x in Ad] + [-(k + 1) * (1 - h * q) ** k * x for x in Bd])
        elif part == "x":
            rows.append([x * (q - 1 / h) for x in d["Ad"][i]] + [hold * x / h for x in d["Bd"][i]])
        else:
            rows.append([acb(0)] * (nx + n))
    for j in range(n):
        g, v = m["Kp"][j] * b + m["Ki"][j], [m["M0"][j][c] * a + m["M1"][j][c] for c in range(nx)]
        one = [acb(int(c == j)) for c in range(n)]
        if part == "M":
            rows.append([g * x for x in v] + [a * b * e for e in one])
        elif part == "a":
            rows.append([g * x for x in m["M0"][j]] + [b * e for e in one])
        elif part == "b":
            rows.append([m["Kp"][j] * x for x in v] + [a * e for e in one])
        elif part == "x":
            dg = d["Kp"][j] * b + d["Ki"][j]
            rows.append([dg * v[c] + g * (d["M0"][j][c] * a + d["M1"][j][c]) for c in range(nx)]
                        + [acb(0)] * n)
        else:
            rows.append([acb(0)] * (nx + n))
    return acb_mat(rows)


def qab(cert: dict, w):
    """(q, q^λ1, q^λ2) for ω in the real ball w ⊂ [0, π/dt]."""
    h = arb(cert["dt"])
    r, phase = 2 * (w * h / 2).sin() / h, arb.pi() / 2 - w * h / 2
    return [(r ** e if r > 0 else arb(0).union(r.upper() ** e)) * acb(0, e * phase).exp()
            for e in (arb(1), *(arb(v) for v in cert["orders"]))]


def enclosure(cert: dict, t: dict, lo: float, hi: float) -> tuple[list, list]:
    """Φ̂ over [lo, hi] x the parameter cell (module docstring) as a first-order form: the
    terms [det M, det M tr F_v ..., det M (e_2 + R)] and their weights [1, δ_v ..., 1]."""
    centre = qab(cert, arb(math.sqrt(lo * hi) if lo > 0 else hi / 2))
    cell = qab(cert, span(lo, hi))
    M = matrix(cert, t["mid"], *centre, "M")
    G, size = M.inv(), M.nrows()
    pairs = [(acb(x - xm), matrix(cert, t["over"], *cell, "x", d))
             for x, xm, d in zip(t["box"], t["x_mid"], t["over"]["d"], strict=True)]
    pairs += [(c - m, matrix(cert, t["over"], *cell, p))
              for c, m, p in zip(cell, centre, "qab", strict=True)]
    Fs = [(delta, G * D) for delta, D in pairs]
    linear = sum((delta * F.trace() for delta, F in Fs), acb(0))
    squares = sum((dv * dw * (Fv * Fw).trace() for (dv, Fv), (dw, Fw) in
                   itertools.product(Fs, Fs)), acb(0))
    second = (linear * linear - squares) / 2  # e_2(F) = ((tr F)² - tr F²)/2
    reach = [abs(delta).upper() for delta, _ in Fs]
    bound = [[sum((d * abs(F[i, j]) for d, (_, F) in zip(reach, Fs, strict=True)), arb(0))
              for j in range(size)] for i in range(size)]
    s = [1.0] * size  # any positive diagonal similarity is allowed: balance the rows
    for _, i in itertools.product(range(8), range(size)):
        row = sum(float(bound[i][j].upper()) * s[i] / s[j] for j in range(size) if j != i)
        col = sum(float(bound[j][i].upper()) * s[j] / s[i] for j in range(size) if j != i)
        if row > 0 and col > 0:
            s[i] *= 2.0 ** round(0.5 * math.log2(col / row))
    r = [sum(((bound[i][j].upper() * (s[i] / s[j])) ** 2 for j in range(size)), arb(0)).sqrt()
         for i in range(size)]  # the rows' 2-norms (Hadamard)
    one = sum(r, arb(0))
    rest = math.prod((1 + v for v in r), start=arb(1)) - 1 - one - \
        (one * one - sum((v * v for v in r), arb(0))) / 2  # the orders >= 3
    rest = arb(0, up(rest))
    det = M.det()
    return ([det, *(det * F.trace() for _, F in Fs), det * (second + acb(rest, rest))],
            [acb(1), *(delta for delta, _ in Fs), acb(1)])


def point(cert: dict, t: dict, w):
    """Φ̂ at the parameter cell's midpoint, ω = w (a ball)."""
    q, a, b = (acb(0),) * 3 if w == 0 else qab(cert, w)
    return matrix(cert, t["mid"], q, a, b, "M").det()


def terms(model, box: list, variant: int) -> dict:
    """A variant's loop at the cell's midpoint and over it."""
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
    return {"mid": loop(model.c, at, []), "over": loop(model.c, over, rows), "box": balls,
            "x_mid": mid}


def test(model, variants: list, cell: dict, margins: bool = True,
         facing=None) -> str | None:
    """One cell: its enclosure inside the stored one and free of 0 (with ``facing``: in the
    open half-plane Re(z facing) > 0), and (``margins``) every margin test on the variants'
    first-order forms."""
    (a, b), tests = cell["omega"], model.tests if margins else []
    if not (cell["kind"] == "mid" and 0 <= a < b):
        return f"a {cell['kind']} cell cannot span ω in [{a}, {b}]"
    form, weights = enclosure(model.c, variants[0], a, b)
    value = bound(form, weights)
    forms = [form] + [enclosure(model.c, x, a, b)[0] for x in variants[1:]] if tests else []
    return verdict(value, cell, facing, "Φ", tests, ([mix(forms, m) for m in x[2]]
                                                     for x in tests), weights)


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
        why = test(model, [t], cell, False, r)
        if why:
            return why
        winding += half(vb * r) - half(va * r)
    zeros = (-winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"closed-loop modes with |z| >= 1: {zeros}"
