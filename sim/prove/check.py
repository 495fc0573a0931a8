"""Re-verify a rigorous stability certificate from its file alone.

``python -m fracjoint.prove.check DIR/certificate.json`` exits 0 only if everything holds
(continuous loops here, digital loops in :mod:`.digital`, shared parts in :mod:`.model`):

1. the parameter cells cover the domain with no gap (inside it, interiors disjoint, exact
   total volume) and each cell's frequency cells cover [0, ∞] in order;
2. every cell's ball enclosure of Δ Π P_j (recomputed with python-flint from the file's
   programs, exponents and θ) lies in the stored one and in an open half-plane through 0
   (tails: the low- and high-frequency bounds);
3. per parameter cell, the summed argument increments give exactly zero zeros in Re s >= 0.
It imports nothing of fracjoint but this package: only the file format is shared.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from fractions import Fraction

from flint import acb, arb, ctx

from . import digital
from .model import Model, centred, fixed, half, holds, inside, run, span, up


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


def mix(terms: list[dict], combination: list) -> dict:
    """A linear combination of variants' terms."""
    out = dict(terms[combination[0][1]])
    for key in ("mid", "over"):
        out[key] = [sum(w * terms[v][key][k] for w, v in combination)
                    for k in range(len(out[key]))]
    out["rows"] = [[sum(w * terms[v]["rows"][i][k] for w, v in combination)
                    for k in range(len(row))] for i, row in enumerate(out["rows"])]
    return out


def tails(fs: list, end: int, lead: int, w: float, scale) -> list:
    """Enclosures of the combinations on [0, w] (end = the constant term, scale None) or
    over c_L (jω)^e_L on [w, ∞) (end = lead, scale = c_L): g_end ± Σ |g_k| w^(e_k - e_end)."""
    out = []
    for f in fs:
        c, e = f["over"], f["e"]
        base = e[lead] if scale is not None else 0
        r = up(sum((abs(c[k]) * arb(w) ** (e[k] - base) for k in range(len(c)) if k != end),
                   arb(0)) / (1 if scale is None else abs(scale)))
        out.append(acb(c[end] if scale is None else c[end] / scale) + acb(arb(0, r), arb(0, r)))
    return out


def value(t: dict, lo: float, hi: float):
    """Δ Π P_j at the midpoint (lo = hi), or over [lo, hi] x the cell: second-order Taylor
    in ω about √(lo hi) at the midpoint, plus the mean-value term of the parameters."""
    c, spin, e = t["mid"], t["spin"], t["e"]
    if lo == hi:
        return sum((ck * s * arb(lo) ** x for ck, s, x in zip(c, spin, e, strict=True)),
                   acb(0))
    m, w = math.sqrt(lo * hi), span(lo, hi)
    d, p = w - m, [w ** x for x in e]
    slope = sum((ck * s * x * arb(m) ** (x - 1) for ck, s, x in zip(c, spin, e, strict=True)),
                acb(0))
    bend = sum((ck * s * x * (x - 1) * q / (w * w) for ck, s, x, q in zip(c, spin, e, p,
                                                                         strict=True)), acb(0))
    total = value(t, m, m) + d * slope + d * d / 2 * bend
    for row, x, xm in zip(t["rows"], t["box"], t["x_mid"], strict=True):
        total += (x - xm) * sum((j * s * q for j, s, q in zip(row, spin, p, strict=True)),
                                acb(0))
    return total


def check_group(model: Model, box: list, cells: list) -> str | None:
    """The frequency cells of one parameter cell; None when every test holds."""
    cells = sorted(cells, key=lambda c: c["omega"][0])
    kinds = [c["kind"] for c in cells]
    if kinds[0] != "low" or kinds[-1] != "high" or set(kinds[1:-1]) - {"mid"}:
        return "the frequency cells are not low, mid..., high"
    if cells[0]["omega"][0] != 0.0 or cells[-1]["omega"][1] is not None:
        return "the frequency cells do not reach 0 and infinity"
    for a, b in itertools.pairwise(cells):
        if a["omega"][1] != b["omega"][0] or not a["omega"][0] < a["omega"][1]:
            return f"gap or overlap in ω at {a['omega'][1]}"
    t = terms(model, box)
    c, e = t["over"], t["e"]
    ex = [list(x) for x in model.c["exponents"]]
    zero, lead = ex.index([0, 0, 0]), max(range(len(e)), key=lambda k: float(e[k].mid()))
    w_lo, w_hi = cells[0]["omega"][1], cells[-1]["omega"][0]
    if not (w_lo < 1 < w_hi):
        return "tails must end below and start above ω = 1"
    low = sum((abs(c[k]) * arb(w_lo) ** e[k] for k in range(len(c)) if k != zero), arb(0))
    if not (all(e[k] > 0 for k in range(len(e)) if k != zero) and abs(c[zero]) - low > 0):
        return f"the low-frequency bound fails below {w_lo}"
    high = sum((abs(c[k] / c[lead]) * arb(w_hi) ** (e[k] - e[lead])
                for k in range(len(c)) if k != lead), arb(0))
    if not (all(e[lead] - e[k] > 0 for k in range(len(e)) if k != lead) and 1 - high > 0):
        return f"the high-frequency bound fails above {w_hi}"
    r_lo, r_hi = arb(0, up(low)), arb(0, up(high))
    if not inside(acb(c[zero]) + acb(r_lo, r_lo), cells[0]["enclosure"]):
        return f"the stored enclosure of ω in [0, {w_lo}] is too small"
    if not inside(acb(1 + r_hi, r_hi), cells[-1]["enclosure"]):
        return f"the stored enclosure of ω >= {w_hi} is too small"
    variants = [t] + [terms(model, box, v) for v in range(1, len(model.variants))]
    tests = [(x, [mix(variants, m) for m in x[2]]) for x in model.tests]
    one = [acb(1)]
    if not all(holds(x, [[v] for v in tails(fs, zero, lead, w_lo, None)], one, w_lo) and
               holds(x, [[v] for v in tails(fs, lead, lead, w_hi, c[lead])], one, None)
               for x, fs in tests):
        return "a margin test fails in a tail"
    point = {}

    def at(w):
        return point[w] if w in point else point.setdefault(w, value(t, w, w))

    winding = half(at(w_lo) * (1 if c[zero] > 0 else -1))
    for cell in cells[1:-1]:
        a, b = cell["omega"]
        enclosure = value(t, a, b)
        if not inside(enclosure, cell["enclosure"]):
            return f"the stored enclosure of ω in [{a}, {b}] is too small"
        r = acb(float(at(a).real.mid()), -float(at(a).imag.mid()))
        if not (enclosure * r).real > 0:
            return f"the enclosure of ω in [{a}, {b}] is in no half-plane"
        if not all(holds(x, [[value(f, a, b)] for f in fs], one, b) for x, fs in tests):
            return f"a margin test fails for ω in [{a}, {b}]"
        winding += half(at(b) * r) - half(at(a) * r)
    winding -= half(at(w_hi) / (t["mid"][lead] * t["spin"][lead]))
    zeros = (e[lead] / 2 - winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"zeros in Re s >= 0: {zeros}"


def check(cert: dict) -> list[str]:
    """Every failure of a certificate (empty: it holds); digital loops: :mod:`.digital`."""
    group = check_group
    if cert.get("format") == "fracjoint-rigorous-digital-1":
        group = digital.check_group
    elif cert.get("format") != "fracjoint-rigorous-1":
        return ["not a fracjoint-rigorous-1 or -digital-1 certificate"]
    ctx.prec = cert["precision"]
    domain, groups = cert["domain"], {}
    if [d for d in domain[:len(cert["ranges"])]] != [[r["lo"], r["hi"]] for r in cert["ranges"]]:
        return ["the domain does not match the ranges of the parameter map"]
    for cell in cert["cells"]:
        groups.setdefault(json.dumps(cell["box"]), []).append(cell)
    boxes = [json.loads(k) for k in groups]
    errors = []
    for box in boxes:
        if len(box) != len(domain) or any(not (d[0] <= lo < hi <= d[1])
                                          for (lo, hi), d in zip(box, domain, strict=True)):
            errors.append(f"cell {box} is not inside the domain {domain}")
    total = sum((math.prod((Fraction(hi) - Fraction(lo) for lo, hi in b), start=Fraction(1))
                 for b in boxes), Fraction(0))
    if total != math.prod((Fraction(hi) - Fraction(lo) for lo, hi in domain),
                          start=Fraction(1)):
        errors.append("the parameter cells do not cover the domain (a gap or an overlap)")
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            if all(max(x[0], y[0]) < min(x[1], y[1]) for x, y in zip(a, b, strict=True)):
                errors.append(f"cells {a} and {b} overlap")
    model = Model(cert)
    whys = ((box, group(model, box, groups[key])) for box, key in zip(boxes, groups, strict=True))
    return errors + [f"cell {box}: {why}" for box, why in whys if why]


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
        print(f"certificate holds: disk-margin floor {cert['disk'] or 'none'}, delay-margin "
              f"floor {cert['delay'] or 'none'}, "
              f"{len(cert['cells'])} cells in {len({json.dumps(c['box']) for c in cert['cells']})}"
              " parameter cells")
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
