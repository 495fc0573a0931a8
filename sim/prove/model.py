"""What both loops' checks share: the cover, the programs on balls, the θ variants, the
margin tests, ball helpers.

Part of the certificate checker (:mod:`.check`): python-flint and the standard library only.
"""

from __future__ import annotations

import math

from flint import acb, arb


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
    """The ball z lies in the stored rectangle (finite)."""
    return all(arb(lo).union(arb(hi)).contains(part) and -math.inf < lo <= hi < math.inf
               for part, (lo, hi) in zip((z.real, z.imag), rect, strict=True))


def centre(lo: float, hi: float) -> float:
    """√(lo hi), a point of [lo, hi] even where lo hi underflows."""
    return min(max(math.sqrt(lo) * math.sqrt(hi), lo), hi)


def half(z):
    """arg z for a ball known to lie in Re > 0, clipped to [-π/2, π/2]."""
    return z.arg().intersection(arb(0).union(arb.pi() / 2).union(-arb.pi() / 2))


class Model:
    """The certificate's programs with its data: θ_0, directions, the ranges' ends."""

    def __init__(self, cert: dict):
        self.c = cert
        self.variants, self.tests = margin_tests(cert["gains"], cert["disk"], cert["delay"])
        self.one = [acb(1)]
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


def margin_tests(gains: dict, disk: float | None, delay: float | None) -> tuple[list, list]:
    """θ variants (gains scaled: a channel open, all open, all negated) and the floors' tests
    (region, τ, [P_0, P_1, ...]): Σ P_k x^k ≠ 0 on the region, each P a combination
    [(weight, variant)] of the variants' Δ. Disk α, x = δ over |δ| <= 1: channel j
    2Δ + αδ(Δ - 2Δ_0j); all at once 4Δ + 4αδ((Δ + Δ_-1)/2 - 2Δ_0) + α²δ²Δ_-1. Delay τ,
    x = f = e^(-jφ), 0 <= φ <= ωτ: channel j Δ_0j + f(Δ - Δ_0j); all at once
    Δ_0 + f(Δ - Δ_-1)/2 + f²((Δ + Δ_-1)/2 - Δ_0)."""
    if not disk and not delay:
        return [[]], []
    kp, ki = gains["Kp"], gains["Ki"]
    n = len(kp)
    variants = [[]] + [[[kp[j], 0.0], [ki[j], 0.0]] for j in range(n)]
    if n == 2:
        variants += [[[i, 0.0] for i in kp + ki], [[i, -1.0] for i in kp + ki]]
    tests = []
    if disk:
        tests += [("disk", None, [[(2.0, 0)], [(disk, 0), (-2.0 * disk, j + 1)]])
                  for j in range(n)]
        if n == 2:
            tests.append(("disk", None, [[(4.0, 0)], [(2 * disk, 0), (2 * disk, 4),
                                                      (-8 * disk, 3)], [(disk * disk, 4)]]))
    if delay:
        tests += [("arc", delay, [[(1.0, j + 1)], [(1.0, 0), (-1.0, j + 1)]]) for j in range(n)]
        if n == 2:
            tests.append(("arc", delay, [[(1.0, 3)], [(0.5, 0), (-0.5, 4)],
                                         [(0.5, 0), (0.5, 4), (-1.0, 3)]]))
    return variants, tests


def holds(test: tuple, forms: list, weights: list, b: float | None) -> bool:
    """A test on its coefficients, first-order forms (:func:`bound`), over a cell with
    ω <= b (None: ∞). Disk: |P_0| > Σ |P_k|, or (degree two, Schur–Cohn) |P_0| > |P_2| and
    |P_0|² - |P_2|² > |conj(P_0) P_1 - P_2 conj(P_1)|. Arc: balls of f over sub-arcs."""
    region, tau, _ = test
    if region == "disk":
        q = [bound(v, weights) for v in forms]
        if abs(q[0]) - sum((abs(v) for v in q[1:]), arb(0)) > 0:
            return True
        return len(q) == 3 and abs(q[0]) > abs(q[2]) and abs(q[0]) ** 2 - abs(q[2]) ** 2 - abs(
            q[0].conjugate() * q[1] - q[2] * q[1].conjugate()) > 0
    top = up(2 * arb.pi())
    stack = [(0.0, top if b is None else min(top, up(arb(b) * tau)), 0)]
    while stack:  # sub-arcs of f = e^(-jφ), halved at most 10 times
        lo, hi, level = stack.pop()
        f, value = acb(0, -span(lo, hi)).exp(), forms[-1]
        for p in reversed(forms[:-1]):
            value = [v * f + c for v, c in zip(value, p, strict=True)]
        if not abs(bound(value, weights)) > 0:
            if level >= 10:
                return False
            stack += [(lo, (lo + hi) / 2, level + 1), ((lo + hi) / 2, hi, level + 1)]
    return True


def verdict(value, cell: dict, facing, name: str, tests: list, polys, weights: list
            ) -> str | None:
    """The end of a cell's test, for both loops: its enclosure ``value`` of ``name`` inside
    the stored one and free of 0 (with ``facing``: in the open half-plane Re(z facing) > 0),
    then each margin test on its polynomial's coefficients (``polys``, one per test)."""
    a, b = cell["omega"]
    if not inside(value, cell["enclosure"]):
        return f"the stored enclosure of ω in [{a}, {b}] is too small"
    if facing is not None and not (value * facing).real > 0:
        return f"the enclosure of ω in [{a}, {b}] is in no half-plane"
    if value.contains(0):
        return f"{name} may vanish for ω in [{a}, {b}]"
    if not all(holds(x, p, weights, b) for x, p in zip(tests, polys, strict=True)):
        return f"a margin test fails for ω in [{a}, {b}]"
    return None


def bound(form: list, weights: list):
    """The ball Σ form_i weights_i of a first-order form (terms times their ranges)."""
    return sum((c * w for c, w in zip(form, weights, strict=True)), acb(0))


def up(x) -> float:
    hi = x.upper()
    return math.nextafter(float(hi.mid()) + float(hi.rad()) * (1 + 2**-50), math.inf)


def centred(centre, whole, rates: list, balls: list, mid: list):
    """The mean-value form centre + Σ_e rates_e (x_e - m_e) over the cell, within the direct
    enclosure ``whole`` where they meet."""
    v = centre + sum((r * (x - xm) for r, x, xm in zip(rates, balls, mid, strict=True)), arb(0))
    return v.intersection(whole) if v.overlaps(whole) else v


def fixed(rows: list) -> None:
    """The orders (the programs' last two outputs) do not vary over the cell."""
    if any(not row[k].is_zero() for row in rows for k in (-2, -1)):
        raise ValueError("the orders vary over a cell")


def mix(forms: list, combination: list) -> list:
    """Σ w forms[v] over a combination [(w, v), ...] of the variants' forms (or lists of
    coefficients)."""
    return [sum((w * forms[v][i] for w, v in combination), acb(0))
            for i in range(len(forms[0]))]


def cover(boxes: list, region: list) -> str | None:
    """None if the boxes ([lo, hi] per coordinate, hi None: ∞) tile the region: cut it
    where no box straddles the cut, and its parts likewise, until each part is one box."""
    def closed(b):
        return [[lo, math.inf if hi is None else hi] for lo, hi in b]

    stack = [(closed(region), [closed(b) for b in boxes])]
    while stack:
        region, boxes = stack.pop()
        if len(boxes) == 1 and boxes[0] == region:
            continue
        cuts = []
        for d in range(len(region)):
            boxes.sort(key=lambda b: b[d][0])
            reach = region[d][0]
            for i in range(1, len(boxes)):
                reach = max(reach, boxes[i - 1][d][1])
                if reach <= boxes[i][d][0] and region[d][0] < boxes[i][d][0] < region[d][1]:
                    cuts.append(i)
            if cuts:
                break
        if not cuts:
            return f"a gap or an overlap in {region}"
        i = min(cuts, key=lambda k: abs(2 * k - len(boxes)))
        v = boxes[i][d][0]
        stack += [([*region[:d], [region[d][0], v], *region[d + 1:]], boxes[:i]),
                  ([*region[:d], [v, region[d][1]], *region[d + 1:]], boxes[i:])]
    return None
