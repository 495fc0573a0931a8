"""The checker's part for digital-loop certificates (``fracjoint-rigorous-digital-1``).

From the file alone: the loop matrices (the serialised program at the pose), A_d and B_d by
python-flint's ball matrix exponential of [[A, B], [0, 0]] dt, the polynomial

    Φ̂(q) = det [[A_d q - (A_d - I)/dt, (1 - dt q)^(d+1) B_d/dt],
                [(Kp_j b + Ki_j)(M0_j a + M1_j) (row j), a b I]],   a = q^λ1, b = q^λ2,

its coefficients by the inverse discrete Fourier transform of determinants at the roots of
unity (degrees n(d + 5) in q, n in a and b), then every frequency cell on the contour
q = (1 - e^{-jω dt})/dt, ω from 0 to π/dt: the low bound, each enclosure, the disk tests and
the winding, which must count no closed-loop mode with |z| >= 1.
"""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

from flint import acb, acb_mat, arb, arb_mat

from .model import half, inside, mix, run, span, tail_margin, up


def coefficients(cert: dict, parts: list) -> dict:
    """{(i, j, k): real ball} of Φ̂ from the loop matrices (row by row: A, B, M0, M1, Kp,
    Ki)."""
    nx, n = cert["shape"]
    h, d, (nq, na) = arb(cert["dt"]), cert["delay_steps"], sizes_of(cert)
    if len(parts) != nx * (nx + n) + 2 * n * nx + 2 * n:
        raise ValueError("the program's outputs do not match the loop's shape")
    take = iter(parts)
    A = [[next(take) for _ in range(nx)] for _ in range(nx)]
    B = [[next(take) for _ in range(n)] for _ in range(nx)]
    M0, M1 = ([[next(take) for _ in range(nx)] for _ in range(n)] for _ in range(2))
    Kp, Ki = [next(take) for _ in range(n)], [next(take) for _ in range(n)]
    E = arb_mat([A[i] + B[i] for i in range(nx)] + [[0] * (nx + n) for _ in range(n)]) * h
    E = E.exp()
    sizes = (nq, na, na)
    scale = [2 / h, arb(2 / h) ** arb(cert["orders"][0]), arb(2 / h) ** arb(cert["orders"][1])]
    samples = {}
    for p in itertools.product(*(range(m) for m in sizes)):
        q, a, b = (r * acb(0, 2 * arb.pi() * i / m).exp()
                   for r, i, m in zip(scale, p, sizes, strict=True))
        M = [[E[i, j] * q - (E[i, j] - (i == j)) / h for j in range(nx)]
             + [(1 - h * q) ** (d + 1) * E[i, nx + j] / h for j in range(n)] for i in range(nx)]
        M += [[(Kp[j] * b + Ki[j]) * (M0[j][k] * a + M1[j][k]) for k in range(nx)]
              + [a * b * (k == j) for k in range(n)] for j in range(n)]
        samples[p] = acb_mat(M).det()
    out = {}
    for key in samples:  # c_key = mean of samples x conj(root)^(key . p), over the radii
        turns = {p: sum((Fraction(k * i, m) for k, i, m in zip(key, p, sizes, strict=True)),
                        Fraction(0)) for p in samples}
        total = sum((v * acb(0, -2 * arb.pi() * turns[p].numerator / turns[p].denominator).exp()
                     for p, v in samples.items()), acb(0))
        out[key] = (total / math.prod(sizes) / math.prod(
            r ** k for r, k in zip(scale, key, strict=True))).real
    return out


def sizes_of(cert: dict) -> tuple[int, int]:
    """The interpolation grid, from the degrees (never from the file): n(d + 5) + 1, n + 1."""
    n, d = cert["shape"][1], cert["delay_steps"]
    return n * (d + 5) + 1, n + 1


def terms(model, variant: int) -> dict:
    """A variant's coefficients and exponents (the fields :func:`.check.mix` combines)."""
    point = run(model.c["values"], [[], *model.data[variant]])[0]
    c = coefficients(model.c, point[:-2])
    keys = [tuple(k) for k in model.c["exponents"]]
    e = [i + j * point[-2] + k * point[-1] for i, j, k in keys]
    return {"mid": [c[k] for k in keys], "over": [c[k] for k in keys], "rows": [], "e": e}


def power(w, e, h):
    """q^e for ω in the real ball w ⊂ (0, π/h]."""
    return (2 * (w * h / 2).sin() / h) ** e * acb(0, e * (arb.pi() / 2 - w * h / 2)).exp()


def value(t: dict, lo, hi, h):
    """Φ̂ at ω = lo (a ball) when hi is None, else over [lo, hi]: Φ̂(m) + Φ̂'(W)(W - m)."""
    if hi is None:
        return sum((c * power(lo, e, h) for c, e in zip(t["mid"], t["e"], strict=True)), acb(0))
    m, w = math.sqrt(lo * hi), span(lo, hi)
    slope = sum((c * e * power(w, e - 1, h) for c, e in zip(t["mid"], t["e"], strict=True)
                 if not e.is_zero()), acb(0)) * acb(0, 1) * acb(0, -w * h).exp()
    return value(t, arb(m), None, h) + slope * (w - m)


def check_group(model, box: list, cells: list) -> str | None:
    """The frequency cells of the (single) pose; None when every test holds."""
    cert = model.c
    h, end = arb(cert["dt"]), arb.pi() / arb(cert["dt"])
    cells = sorted(cells, key=lambda c: c["omega"][0])
    if box or cells[0]["kind"] != "low" or any(c["kind"] != "mid" for c in cells[1:]):
        return "the cells are not one pose's low, mid, ..."
    if cells[0]["omega"][0] != 0.0 or not arb(cells[-1]["omega"][1]) >= end:
        return "the frequency cells do not reach 0 and π/dt"
    for a, b in itertools.pairwise(cells):
        if a["omega"][1] != b["omega"][0] or not a["omega"][0] < a["omega"][1]:
            return f"gap or overlap in ω at {a['omega'][1]}"
    nq, na = sizes_of(cert)
    if cert["exponents"] != [list(p) for p in itertools.product(range(nq), range(na), range(na))]:
        return "the exponents are not every q^i a^j b^k of the degrees"
    variants = [terms(model, v) for v in range(len(model.variants))]
    t, keys = variants[0], [list(k) for k in cert["exponents"]]
    c, e, zero = t["over"], t["e"], keys.index([0, 0, 0])
    w_lo = cells[0]["omega"][1]
    low = sum((abs(c[k]) * arb(w_lo) ** e[k] for k in range(len(c)) if k != zero), arb(0))
    if not (all(e[k] > 0 for k in range(len(e)) if k != zero) and abs(c[zero]) - low > 0):
        return f"the low-frequency bound fails below {w_lo}"
    r_lo = arb(0, up(low))
    if not inside(acb(c[zero]) + acb(r_lo, r_lo), cells[0]["enclosure"]):
        return f"the stored enclosure of ω in [0, {w_lo}] is too small"
    tests = [[(k, mix(variants, m)) for k, m in test] for test in model.tests]
    if not all(tail_margin(x, zero, None, w_lo, zero) > 0 for x in tests):
        return "a disk-margin test fails in the low tail"
    winding = half(value(t, arb(w_lo), None, h) * (1 if c[zero] > 0 else -1))
    for cell in cells[1:]:
        a, b = cell["omega"]
        enclosure = value(t, a, b, h)
        if not inside(enclosure, cell["enclosure"]):
            return f"the stored enclosure of ω in [{a}, {b}] is too small"
        va = value(t, arb(a), None, h)
        vb = value(t, end if cell is cells[-1] else arb(b), None, h)
        r = acb(float(va.real.mid()), -float(va.imag.mid()))
        if not (enclosure * r).real > 0:
            return f"the enclosure of ω in [{a}, {b}] is in no half-plane"
        for test in tests:
            total = sum((k * abs(value(f, a, b, h)) * (1 if i == 0 else -1)
                         for i, (k, f) in enumerate(test)), arb(0))
            if not total > 0:
                return f"a disk-margin test fails for ω in [{a}, {b}]"
        winding += half(vb * r) - half(va * r)
    zeros = (-winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"closed-loop modes with |z| >= 1: {zeros}"

