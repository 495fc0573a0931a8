"""Re-verify a rigorous stability certificate from its file alone.

``python -m fracjoint.prove.check DIR/certificate.json`` exits 0 only if everything holds:

1. the cells tile the domain x [0, ω_end] (∞, or π/dt for the digital loop): cut where no
   cell straddles, recursively, down to single cells;
2. on every cell, N = det(G M) (:func:`.loop.enclosure`, from the file's programs, G ≈ M^-1
   at the cell's centre with det G exact, F = G M - I = E + Σ_v δ_v G D_v by the mean
   value over the cell) lies in N ∈ 1 + tr F + e_2 + R, e_2 = ((tr F)² - tr F²)/2 exactly to
   second order, |R| <= Σ_(k>=3) e_k(r) (r: the rows' 2-norms of Σ|δ_v||G D_v| after a
   diagonal similarity; Hadamard): inside the stored enclosure and free of 0, and every
   margin floor's test holds on the loop's complementary sensitivity T at the voltages
   (:func:`.loop.transfer`; Φ with channel gains scaled by f is Φ det(I - (1 - f) T));
3. at the spine, the domain's centre, Φ on the frequency cells lies in open half-planes
   through 0, and the argument's increment gives Z = -Δarg Φ/π = 0 modes in Re s >= 0
   (digital: |z| >= 1).

Φ is nowhere zero on the connected domain x [0, ω_end], so Z is the spine's everywhere.
It imports nothing of fracjoint but this package: only the file format is shared.
"""

from __future__ import annotations

import json
import math
import sys

from flint import acb, arb, ctx

from .balls import span, up
from .loop import Model, enclosure, scale, terms

FORMAT = "fracjoint-rigorous-2"


def holds(test: tuple, T: list, b: float | None) -> bool:
    """The margin test on the cell's T (:func:`.loop.transfer`), t and d the trace and the
    determinant of its block, ω <= b (None: ∞). Disk α: the polynomial [2, α(2t - 1)], or
    [4, 4α(t - 1), α²(4d - 2t + 1)] for two channels, has no zero in |x| <= 1: |P_0| > Σ
    |P_k|, or (Schur–Cohn) |P_0| > |P_2| and |P_0|² - |P_2|² > |conj(P_0) P_1 - P_2 conj(P_1)|.
    Delay τ: 1 - yt (+ y²d) ≠ 0 on balls of y = 1 - e^(-jφ) over sub-arcs of [0, ωτ]."""
    region, size, block = test
    t = sum((T[i][i] for i in block), acb(0))
    d = T[0][0] * T[1][1] - T[0][1] * T[1][0] if len(block) == 2 else acb(0)
    if region == "disk":
        a = arb(size)
        q = [acb(2), a * (2 * t - 1)] if len(block) == 1 else [
            acb(4), 4 * a * (t - 1), a * a * (4 * d - 2 * t + 1)]
        if abs(q[0]) - sum((abs(v) for v in q[1:]), arb(0)) > 0:
            return True
        return len(q) == 3 and abs(q[0]) > abs(q[2]) and abs(q[0]) ** 2 - abs(q[2]) ** 2 - abs(
            q[0].conjugate() * q[1] - q[2] * q[1].conjugate()) > 0
    top = up(2 * arb.pi())
    stack = [(0.0, top if b is None else min(top, up(arb(b) * size)), 0)]
    while stack:  # sub-arcs of φ, halved at most 10 times
        lo, hi, level = stack.pop()
        y = 1 - acb(0, -span(lo, hi)).exp()
        if not abs(1 - y * t + y * y * d) > 0:
            if level >= 10:
                return False
            stack += [(lo, (lo + hi) / 2, level + 1), ((lo + hi) / 2, hi, level + 1)]
    return True


def inside(z, rect: list) -> bool:
    """The ball z lies in the stored rectangle (finite)."""
    return all(span(lo, hi).contains(part) and -math.inf < lo <= hi < math.inf
               for part, (lo, hi) in zip((z.real, z.imag), rect, strict=True))


def judge(model: Model, groups: list, margins: bool = True, facing=None) -> list[tuple]:
    """For each parameter cell's terms t and each [a, b] of its intervals (``groups``: pairs
    of them): N (with ``facing``: Φ), why it fails (None: N is free of 0, with ``facing``
    in the open half-plane Re(z facing) > 0, and with ``margins`` every margin test holds)
    and what :func:`.loop.enclosure` tells the prover."""
    checks, out = model.tests if margins else [], []
    for (_, b), (value, got) in zip([w for _, omegas in groups for w in omegas], enclosure(
            model.c, groups, bool(checks)), strict=True):
        value *= 1 if facing is None else scale(got["det"])
        why = "in no half-plane" if facing is not None and not (value * facing).real > 0 \
            else "Φ may vanish" if value.contains(0) else None
        if why is None and not all(holds(x, got["T"], b) for x in checks):
            why = "a margin test fails"
        out.append((value, why, got))
    return out


def tests(model: Model, t: dict, cells: list, margins: bool = True,
          facing=None) -> list[str | None]:
    """The cells of one parameter cell by :func:`judge`, each inside its stored enclosure."""
    return [f"the stored enclosure of ω in {c['omega']} is too small" if not inside(
        value, c["enclosure"]) else why and f"{why} for ω in {c['omega']}" for c, (value, why, _)
            in zip(cells, judge(model, [(t, [c["omega"] for c in cells])], margins, facing),
                   strict=True)]


def phi(model: Model, t: dict, w) -> acb:
    """Φ at the parameter cell's midpoint for ω = w (a float, a ball, None: ∞)."""
    value, got = enclosure(model.c, [(t, [(w, w)])])[0]
    return value * scale(got["det"])


def count(model: Model, cells: list) -> str | None:
    """The spine's zeros: -Δarg Φ/π over ω from 0 to the end, the increments summed over
    cells that each lie in an open half-plane through 0."""
    cert, t, winding = model.c, terms(model, cells[0]["box"]), arb(0)
    end = None if cert["dt"] is None else arb.pi() / arb(cert["dt"])
    if end is not None and not arb(cells[-1]["omega"][0]) < end:
        return "the last frequency cell does not hold π/dt"
    values = [phi(model, t, c["omega"][0]) for c in cells] + [phi(model, t, end)]
    for cell, va, vb in zip(cells, values[:-1], values[1:], strict=True):
        r = acb(float(va.real.mid()), -float(va.imag.mid()))
        why = tests(model, t, [cell], False, r)[0]
        if why:
            return why
        winding += half(vb * r) - half(va * r)
    zeros = (-winding / arb.pi()).unique_fmpz()
    return None if zeros == 0 else f"unstable closed-loop modes: {zeros}"


def half(z):
    """arg z for a ball known to lie in Re > 0, clipped to [-π/2, π/2]."""
    return z.arg().intersection(arb(0).union(arb.pi() / 2).union(-arb.pi() / 2))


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


def check(cert: dict) -> list[str]:
    """Every failure of a certificate (empty: it holds)."""
    if cert.get("format") != FORMAT:
        return [f"not a {FORMAT} certificate"]
    ctx.prec = cert["precision"]
    domain, spine, model, (dt, end, k) = cert["domain"], cert["spine"], Model(cert), (
        cert["dt"], cert["end"], cert["delay_steps"])
    if not all(0 < e < 2 for e in cert["orders"]) or ((end, k) != (None, 0) if dt is None else not (
            type(k) is int and k >= 0 and 0 < dt < math.inf and math.isfinite(end)
            and arb.pi() / dt <= arb(end) < 2 * arb.pi() / dt)):
        return ["the orders are not in (0, 2), or dt, the delay steps or the end are wrong"]
    if domain[:len(cert["ranges"])] != [[r["lo"], r["hi"]] for r in cert["ranges"]] or not all(
            lo < hi for lo, hi in domain):
        return ["the domain does not match the ranges of the parameter map"]
    if not spine or any(c["box"] != [[(lo + hi) / 2] * 2 for lo, hi in domain] for c in spine):
        return ["the spine is not at the domain's centre"]
    why = cover([[*c["box"], c["omega"]] for c in cert["cells"]], [*domain, [0.0, end]])
    errors = [f"the cells: {why}"] if why else []
    spine = sorted(spine, key=lambda c: c["omega"][0])
    why = cover([[c["omega"]] for c in spine], [[0.0, end]]) or count(model, spine)
    errors += [f"the spine: {why}"] if why else []
    groups: dict[str, list] = {}
    for cell in cert["cells"]:
        groups.setdefault(json.dumps(cell["box"]), []).append(cell)
    for cells in groups.values():
        errors += [f"cell {cells[0]['box']}: {why}"
                   for why in tests(model, terms(model, cells[0]["box"]), cells) if why]
    return errors


def finite(text: str) -> float:
    if not math.isfinite(x := float(text)):
        raise ValueError(f"{text} is not a finite number")
    return x


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m fracjoint.prove.check CERTIFICATE.json", file=sys.stderr)
        return 2
    try:
        with open(args[0]) as f:  # numbers that are not finite (1e999, NaN) are refused
            cert = json.load(f, parse_float=finite, parse_constant=finite)
        errors = check(cert)
    except Exception as exc:  # a file it cannot read is a certificate that does not hold
        errors = [f"unreadable certificate: {exc!r}"]
    for text in errors:
        print(text, file=sys.stderr)
    if not errors:
        print(f"certificate holds over the domain {cert['domain']}: disk-margin floor "
              f"{cert['disk'] or 'none'}, delay-margin floor {cert['delay'] or 'none'}, "
              f"{len(cert['cells'])} cells")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
