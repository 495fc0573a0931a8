"""Re-verify a rigorous stability certificate from its file alone.

``python -m fracjoint.prove.check DIR/certificate.json`` exits 0 only if everything holds
(continuous loops here; digital loops' cells in :mod:`.digital`):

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


def run(prog: dict, inputs: list[list]) -> list[list]:
    """The straight-line program of the file on arb balls."""
    unary = {"neg": lambda a: -a, "twice": lambda a: 2 * a, "inv": lambda a: 1 / a,
             "fabs": abs, "assign": lambda a: a,
             "sq": lambda a: a * a if not a.contains(0) else arb(0).union(abs(a).upper() ** 2)}
    binary = {"add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b,
              "div": lambda a, b: a / b, "atan2": arb.atan2, "fmin": lambda a, b: a.min(b),
              "fmax": lambda a, b: a.max(b), "hypot": lambda a, b: (a * a + b * b).sqrt(),
              "pow": power, "constpow": power}
    work, outs = {}, [[arb(0)] * n for n in prog["outputs"]]
    for op in prog["ops"]:
        name = op[0]
        if name == "const":
            work[op[1]] = arb(float.fromhex(op[2]))
        elif name == "input":
            work[op[1]] = inputs[op[2]][op[3]]
        elif name == "output":
            outs[op[1]][op[2]] = work[op[3]]
        elif name in unary:
            work[op[1]] = unary[name](work[op[2]])
        elif name in binary:
            work[op[1]] = binary[name](work[op[2]], work[op[3]])
        else:
            work[op[1]] = getattr(work[op[2]], name)()
    return outs


def power(x, y):
    if x > 0 or y.is_integer():
        return x ** y
    if x >= 0 and y > 0:
        return arb(0).union(x.upper() ** y.lower()).union(x.upper() ** y.upper())
    return arb.nan()


def span(lo: float, hi: float):
    return arb(lo).union(arb(hi))


def inside(z, rect: list) -> bool:
    """The ball z lies in the stored rectangle."""
    return all(arb(lo).union(arb(hi)).contains(part) and lo <= hi
               for part, (lo, hi) in zip((z.real, z.imag), rect, strict=True))


def half(z):
    """arg z for a ball known to lie in Re > 0, clipped to [-π/2, π/2]."""
    return z.arg().intersection(arb(0).union(arb.pi() / 2).union(-arb.pi() / 2))


class Model:
    """The certificate's programs with its data: θ_0, directions, the ranges' ends."""

    def __init__(self, cert: dict):
        self.c = cert
        self.variants, self.tests = disk_tests(cert["gains"], cert["disk"])
        self.data = []
        for variant in self.variants:
            theta = list(cert["theta"])
            dirs = [list(r["direction"]) for r in cert["ranges"]]
            for i, f in variant:
                theta[i] *= f
                for d in dirs:
                    d[i] *= f
            self.data.append([[arb(v) for v in theta], [arb(v) for d in dirs for v in d],
                              [arb(r["lo"]) for r in cert["ranges"]],
                              [arb(r["hi"]) for r in cert["ranges"]]])

    def terms(self, box: list, variant: int = 0) -> dict:
        """Coefficients at the midpoint and over the cell, slopes, exponents, j^e."""
        balls, mid = [span(lo, hi) for lo, hi in box], [(lo + hi) / 2 for lo, hi in box]
        data = self.data[variant]
        point = run(self.c["values"], [[arb(v) for v in mid], *data])[0]
        naive = run(self.c["values"], [balls, *data])[0]
        slope = run(self.c["slopes"], [balls, *data])[0]
        n = len(point)
        rows = [slope[i * n:(i + 1) * n] for i in range(len(box))]
        over = []
        for k in range(n):
            centred = point[k] + sum((row[k] * (x - m) for row, x, m in
                                      zip(rows, balls, mid, strict=True)), arb(0))
            over.append(centred.intersection(naive[k]) if centred.overlaps(naive[k])
                        else centred)
        if any(not row[k].is_zero() for row in rows for k in (n - 2, n - 1)):
            raise ValueError("the orders vary over a cell")
        e = [a + b * point[-2] + cc * point[-1] for a, b, cc in self.c["exponents"]]
        return {"mid": point[:-2], "over": over[:-2], "rows": [r[:-2] for r in rows], "e": e,
                "spin": [acb(ek / 2).exp_pi_i() for ek in e], "box": balls, "x_mid": mid}


def disk_tests(gains: dict, alpha: float | None) -> tuple[list, list]:
    """θ variants (gains scaled: a channel open, all open, all negated) and the disk-margin
    tests κ_0 |F_0| > Σ κ_i |F_i|, each F a combination [(weight, variant)]: channel j,
    2|Δ| > α|Δ - 2Δ_0j| (exact); all at once, two joints, 4|Δ| > 4α|H| + α²|Δ_-1|,
    H = (Δ + Δ_-1)/2 - 2Δ_0 (sufficient)."""
    if not alpha:
        return [[]], []
    kp, ki = gains["Kp"], gains["Ki"]
    variants = [[]] + [[[kp[j], 0.0], [ki[j], 0.0]] for j in range(len(kp))]
    tests = [[(2.0, [(1.0, 0)]), (alpha, [(1.0, 0), (-2.0, j + 1)])] for j in range(len(kp))]
    if len(kp) == 2:
        variants += [[[i, 0.0] for i in kp + ki], [[i, -1.0] for i in kp + ki]]
        tests.append([(4.0, [(1.0, 0)]), (4 * alpha, [(0.5, 0), (0.5, 4), (-2.0, 3)]),
                      (alpha * alpha, [(1.0, 4)])])
    return variants, tests


def mix(terms: list[dict], combination: list) -> dict:
    """A linear combination of variants' terms."""
    out = dict(terms[combination[0][1]])
    for key in ("mid", "over"):
        out[key] = [sum(w * terms[v][key][k] for w, v in combination)
                    for k in range(len(out[key]))]
    out["rows"] = [[sum(w * terms[v]["rows"][i][k] for w, v in combination)
                    for k in range(len(row))] for i, row in enumerate(out["rows"])]
    return out


def margin(test: list, a: float, b: float):
    """κ_0 |F_0| - Σ κ_i |F_i| over [a, b] x the cell."""
    return sum((k * abs(value(f, a, b)) * (1 if i == 0 else -1)
                for i, (k, f) in enumerate(test)), arb(0))


def tail_margin(test: list, zero: int, lead: int, w: float, end: int):
    """The same test below w (end = zero) or above it over |c_L| ω^e_L (end = lead)."""
    scale = abs(test[0][1]["over"][lead]) if end == lead else arb(1)
    total = arb(0)
    for i, (kappa, f) in enumerate(test):
        c, e = f["over"], f["e"]
        spread = sum((abs(c[k]) * arb(w) ** (e[k] - (e[lead] if end == lead else 0))
                      for k in range(len(c)) if k != end), arb(0)) / scale
        total += kappa * (abs(c[end]) / scale + (-spread if i == 0 else spread)) * \
            (1 if i == 0 else -1)
    return total


def up(x) -> float:
    hi = x.upper()
    return math.nextafter(float(hi.mid()) + float(hi.rad()) * (1 + 2**-50), math.inf)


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
    t = model.terms(box)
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
    variants = [t] + [model.terms(box, v) for v in range(1, len(model.variants))]
    tests = [[(k, mix(variants, m)) for k, m in test] for test in model.tests]
    if not all(tail_margin(x, zero, lead, w_lo, zero) > 0 and
               tail_margin(x, zero, lead, w_hi, lead) > 0 for x in tests):
        return "a disk-margin test fails in a tail"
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
        if not all(margin(x, a, b) > 0 for x in tests):
            return f"a disk-margin test fails for ω in [{a}, {b}]"
        winding += half(at(b) * r) - half(at(a) * r)
    winding -= half(at(w_hi) / (t["mid"][lead] * t["spin"][lead]))
    zeros = (e[lead] / 2 - winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"zeros in Re s >= 0: {zeros}"


def check(cert: dict) -> list[str]:
    """Every failure of a certificate (empty: it holds); digital loops: :mod:`.digital`."""
    group = check_group
    if cert.get("format") == "fracjoint-rigorous-digital-1":
        from .digital import check_group as group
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
        print(f"certificate holds: disk-margin floor {cert['disk'] or 'none'}, "
              f"{len(cert['cells'])} cells in {len({json.dumps(c['box']) for c in cert['cells']})}"
              " parameter cells")
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
