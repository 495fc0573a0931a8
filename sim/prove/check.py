"""Re-verify a rigorous stability certificate from its file alone.

``python -m fracjoint.prove.check DIR/certificate.json`` exits 0 only if everything holds
(continuous loops here, digital loops in :mod:`.digital`, shared parts in :mod:`.model`):

1. the cells tile the domain x [0, ∞] (digital: x [0, π/dt]): cut where no cell straddles,
   recursively, down to single cells;
2. every cell's ball enclosure of Δ Π P_j (recomputed with python-flint from the file's
   programs, exponents and θ; the tails: the low- and high-frequency bounds) lies in the
   stored one and excludes 0, and so does every margin test's polynomial;
3. at the spine, one point of the domain, the frequency cells tile [0, ∞], lie in open
   half-planes through 0, and their argument increments give no zero in Re s >= 0.

Δ is nowhere zero on the connected domain x the axis, so the count is the spine's
everywhere. It imports nothing of fracjoint but this package: only the file format is shared.
"""

from __future__ import annotations

import json
import sys

from flint import acb, arb, ctx

from . import digital
from .model import Model, bound, centre, centred, cover, fixed, half, mix, run, span, up, verdict


def terms(model: Model, box: list, variant: int = 0) -> dict:
    """Coefficients at the midpoint and over the cell, slopes, exponents, j^e."""
    balls, mid = [span(lo, hi) for lo, hi in box], [(lo + hi) / 2 for lo, hi in box]
    data = model.data[variant]
    point = run(model.c["values"], [[arb(v) for v in mid], *data])[0]
    naive = run(model.c["values"], [balls, *data])[0]
    slope = run(model.c["slopes"], [balls, *data])[0]
    n = len(point)
    rows = [slope[i * n:(i + 1) * n] for i in range(len(box))]
    over = [centred(point[k], naive[k], [row[k] for row in rows], balls, mid) for k in range(n)]
    fixed(rows)
    e = [a + b * point[-2] + cc * point[-1] for a, b, cc in model.c["exponents"]]
    return {"mid": point[:-2], "over": over[:-2], "rows": [r[:-2] for r in rows], "e": e,
            "spin": [acb(ek / 2).exp_pi_i() for ek in e], "box": balls, "x_mid": mid}


def at(t: dict, w: float):
    """Δ Π P_j at the cell's midpoint and ω = w."""
    return sum((c * s * arb(w) ** x for c, s, x in zip(t["mid"], t["spin"], t["e"],
                                                         strict=True)), acb(0))


def form(t: dict, lo: float, hi: float) -> tuple[list, list]:
    """Δ Π P_j over [lo, hi] x the cell as a first-order form: second-order Taylor in ω
    about m = √(lo hi) at the midpoint, plus the parameters' mean-value terms; the terms
    [Δ(m), Δ'(m), Δ''(W), ∂_i Δ(W, X)...] of the weights [1, d, d²/2, x_i - m_i...]."""
    c, spin, e = t["mid"], t["spin"], t["e"]
    m, w = centre(lo, hi), span(lo, hi)
    p = [w ** x for x in e]
    slope = sum((ck * s * x * arb(m) ** (x - 1) for ck, s, x in zip(c, spin, e, strict=True)),
                acb(0))
    bend = sum((ck * s * x * (x - 1) * q / (w * w) for ck, s, x, q in zip(c, spin, e, p,
                                                                         strict=True)), acb(0))
    rows = [sum((j * s * q for j, s, q in zip(row, spin, p, strict=True)), acb(0))
            for row in t["rows"]]
    return [at(t, m), slope, bend, *rows], [acb(1), acb(w - m), acb((w - m) ** 2 / 2),
                                           *(acb(x - xm) for x, xm in zip(t["box"], t["x_mid"],
                                                                         strict=True))]


def combine(variants: list, combination: list) -> dict:
    """A linear combination of variants' terms (their coefficients: the ω-dependent factors
    stay shared)."""
    out = dict(variants[0], mid=mix([v["mid"] for v in variants], combination),
               over=mix([v["over"] for v in variants], combination))
    out["rows"] = [mix([v["rows"][i] for v in variants], combination)
                   for i in range(len(out["rows"]))]
    return out


def ends(model: Model, t: dict) -> tuple[int, int]:
    """The constant and the leading term's indices."""
    zero = [list(x) for x in model.c["exponents"]].index([0, 0, 0])
    return zero, max(range(len(t["e"])), key=lambda k: float(t["e"][k].mid()))


def spread(c: list, e: list, end: int, w: float, scale) -> acb:
    """±Σ_(k≠end) |c_k/scale| w^(e_k - e_end), the rest of a combination c beside its term
    ``end``: on [0, w] (end the constant, scale 1), on [w, ∞) over c_L (jω)^e_L (end the
    leading term, scale c_L)."""
    r = up(sum((abs(c[k]) * arb(w) ** (e[k] - e[end]) for k in range(len(c)) if k != end),
               arb(0)) / abs(scale))
    return acb(arb(0, r), arb(0, r))


def test(model: Model, variants: list, cell: dict, margins: bool = True,
         facing=None) -> str | None:
    """One cell: its enclosure inside the stored one and free of 0 (with ``facing``: in the
    open half-plane Re(z facing) > 0), and (``margins``) every margin test."""
    (a, b), kind, t = cell["omega"], cell["kind"], variants[0]
    zero, lead = ends(model, t)
    c, e, tests = t["over"], t["e"], model.tests if margins else []
    if kind == "mid" and 0 < a < b:
        weights, value = model.one, bound(*form(t, a, b))
        polys = [[[bound(*form(combine(variants, m), a, b))] for m in x[2]] for x in tests]
    elif (kind == "low" and a == 0 < b < 1 and all(x > 0 for x in e[:zero] + e[zero + 1:])) \
            or (kind == "high" and b is None and a > 1 and all(
                e[lead] - x > 0 for x in e[:lead] + e[lead + 1:])):
        end, w, scale = (zero, b, 1) if kind == "low" else (lead, a, c[lead])
        weights, value = model.one, (c[zero] if kind == "low" else 1) + spread(c, e, end, w,
                                                                             scale)
        gs = [[combine(variants, m)["over"] for m in x[2]] for x in tests]
        polys = [[[g[end] / scale + spread(g, e, end, w, scale)] for g in p] for p in gs]
    else:
        return f"a {kind} cell cannot span ω in [{a}, {b}]"
    return verdict(value, cell, facing, "Δ", tests, polys, weights)


def tests(model: Model, variants: list, cells: list) -> list[str | None]:
    """The cells of one parameter cell, each by :func:`test`."""
    return [test(model, variants, c) for c in cells]


def count(model: Model, cells: list) -> str | None:
    """The spine's zeros in Re s >= 0: e_L/2 - Δarg/π, the increments summed over cells
    that each lie in an open half-plane through 0."""
    t = terms(model, cells[0]["box"])
    zero, lead = ends(model, t)
    why = test(model, [t], cells[0], False) or test(model, [t], cells[-1], False)
    if why:
        return why
    values = [at(t, c["omega"][0]) for c in cells[1:]]  # at ω_lo, the edges, ω_hi
    winding = half(values[0] * (1 if t["over"][zero] > 0 else -1))
    for cell, va, vb in zip(cells[1:-1], values[:-1], values[1:], strict=True):
        r = acb(float(va.real.mid()), -float(va.imag.mid()))
        why = test(model, [t], cell, False, r)
        if why:
            return why
        winding += half(vb * r) - half(va * r)
    winding -= half(values[-1] / (t["mid"][lead] * t["spin"][lead]))
    zeros = (t["e"][lead] / 2 - winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"zeros in Re s >= 0: {zeros}"


def check(cert: dict) -> list[str]:
    """Every failure of a certificate (empty: it holds)."""
    kinds = {"fracjoint-rigorous-1": (sys.modules[__name__], None),
             "fracjoint-rigorous-digital-1": (digital, cert.get("end"))}
    if cert.get("format") not in kinds:
        return ["not a fracjoint-rigorous-1 or -digital-1 certificate"]
    kind, top = kinds[cert["format"]]
    ctx.prec = cert["precision"]
    domain, spine, model = cert["domain"], cert["spine"], Model(cert)
    if domain[:len(cert["ranges"])] != [[r["lo"], r["hi"]] for r in cert["ranges"]] or not all(
            lo < hi for lo, hi in domain):
        return ["the domain does not match the ranges of the parameter map"]
    point = spine[0]["box"] if spine else None
    if point is None or len(point) != len(domain) or any(
            c["box"] != point for c in spine) or not all(
            d[0] <= lo == hi <= d[1] for (lo, hi), d in zip(point, domain, strict=True)):
        return ["the spine is not one point of the domain"]
    why = cover([[*c["box"], c["omega"]] for c in cert["cells"]], [*domain, [0.0, top]])
    errors = [f"the cells: {why}"] if why else []
    spine = sorted(spine, key=lambda c: c["omega"][0])
    why = cover([[c["omega"]] for c in spine], [[0.0, top]]) or kind.count(model, spine)
    errors += [f"the spine: {why}"] if why else []
    groups: dict[str, list] = {}
    for cell in cert["cells"]:
        groups.setdefault(json.dumps(cell["box"]), []).append(cell)
    for cells in groups.values():
        box = cells[0]["box"]
        variants = [kind.terms(model, box, v) for v in range(len(model.variants))]
        errors += [f"cell {box}: {why}" for why in kind.tests(model, variants, cells) if why]
    return errors


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m fracjoint.prove.check CERTIFICATE.json", file=sys.stderr)
        return 2
    try:
        with open(args[0]) as f:
            cert = json.load(f)
        errors = check(cert)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        errors = [f"unreadable certificate: {exc!r}"]
    for text in errors:
        print(text, file=sys.stderr)
    if not errors:
        print(f"certificate holds over the domain {cert['domain']}: disk-margin floor "
              f"{cert['disk'] or 'none'}, delay-margin floor {cert['delay'] or 'none'}, "
              f"{len(cert['cells'])} cells in "
              f"{len({json.dumps(c['box']) for c in cert['cells']})} parameter cells")
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
