"""The file's programs on balls: CasADi's straight-line code, every operation an arb
operation, with forward derivatives (:class:`Jet`). Part of the checker (:mod:`.check`):
python-flint and the standard library only.
"""

from __future__ import annotations

import math
import operator

from flint import arb


class Jet:
    """A value v with its derivatives d in the cell coordinates, for forward differentiation
    on balls (over a cell: enclosures of the derivatives over it, the mean value's); v and d
    may be Jets themselves (second derivatives). Exact zeros stay the int 0."""

    def __init__(self, v, d: list):
        self.v, self.d = v, d

    def _lift(self, o) -> Jet:
        return o if isinstance(o, Jet) else Jet(o, [0] * len(self.d))

    def chain(self, value, rate) -> Jet:
        return Jet(value, [rate * x for x in self.d])

    def __add__(self, o) -> Jet:
        o = self._lift(o)
        return Jet(self.v + o.v, [x + y for x, y in zip(self.d, o.d, strict=True)])

    def __mul__(self, o) -> Jet:
        o = self._lift(o)
        return Jet(self.v * o.v, [self.v * y + o.v * x for x, y in zip(self.d, o.d, strict=True)])

    def __truediv__(self, o) -> Jet:
        o = self._lift(o)
        q = self.v / o.v
        return Jet(q, [(x - q * y) / o.v for x, y in zip(self.d, o.d, strict=True)])

    __radd__, __rmul__ = __add__, __mul__

    def __neg__(self) -> Jet:
        return self.chain(-self.v, -1)

    def __sub__(self, o) -> Jet:
        return self + -o

    def __rsub__(self, o) -> Jet:
        return -self + o

    def __rtruediv__(self, o) -> Jet:
        return self._lift(o) / self


def sq(a):
    return a * a if isinstance(a, Jet) or not a.contains(0) else arb(0).union(
        abs(a).upper() ** 2)


def atan2(y, x):
    if not isinstance(y, Jet) and not isinstance(x, Jet):
        return arb.atan2(y, x)
    y, x = (y if isinstance(y, Jet) else x._lift(y)), (x if isinstance(x, Jet) else y._lift(x))
    r = sq(x.v) + sq(y.v)
    return Jet(atan2(y.v, x.v), [(x.v * b - y.v * a) / r for a, b in zip(x.d, y.d, strict=True)])


RATES = {"sqrt": lambda v, r: 1 / (2 * r), "exp": lambda v, r: r, "log": lambda v, r: 1 / v,
         "sin": lambda v, r: call("cos", v), "cos": lambda v, r: -call("sin", v),
         "tan": lambda v, r: 1 + sq(r), "asin": lambda v, r: 1 / call("sqrt", 1 - sq(v)),
         "acos": lambda v, r: -1 / call("sqrt", 1 - sq(v)),
         "atan": lambda v, r: 1 / (1 + sq(v))}  # f' from v and r = f(v)


def call(f: str, a):
    """The function f of RATES (an arb method) on a ball or a Jet."""
    if not isinstance(a, Jet):
        return getattr(a, f)()
    r = call(f, a.v)
    return a.chain(r, RATES[f](a.v, r))


# the operations of the file's programs, on balls and on Jets of balls
OPS = {"assign": lambda a: a, "neg": operator.neg, "twice": lambda a: 2 * a, "sq": sq,
       "inv": lambda a: 1 / a, "add": operator.add, "sub": operator.sub, "mul": operator.mul,
       "div": operator.truediv, "atan2": atan2, "hypot": lambda a, b: call("sqrt", sq(a) + sq(b)),
       "pow": lambda a, b: power(a, b), "constpow": lambda a, b: power(a, b),
       **{f: lambda a, f=f: call(f, a) for f in RATES}}


def run(prog: dict, inputs: list[list], order: int = 0) -> list:
    """The file's straight-line program on arb balls (its first output); with ``order`` 1
    or 2, Jets in the entries of the first input (:func:`derivatives` reads them)."""
    work, out, m = {}, [arb(0)] * prog["outputs"][0], len(inputs[0])
    seeds = [[int(i == k) for k in range(m)] for i in range(m)]
    for op, at, *args in prog["ops"]:
        if op == "const":
            work[at] = arb(float.fromhex(args[0]))
        elif op == "input":
            x, e = inputs[args[0]][args[1]], seeds[args[1]] if args[0] == 0 else None
            work[at] = x if e is None or not order else Jet(x, e) if order == 1 else Jet(
                Jet(x, e), e)
        elif op == "output":
            out[args[0]] = work[args[1]] if at == 0 else out[args[0]]
        else:  # an operation of OPS; any other name fails the certificate
            work[at] = OPS[op](*(work[i] for i in args))
    return out


def derivatives(x, m: int) -> tuple:
    """A run's output as its value, first derivatives (m) and second (m x m), as balls (zero
    where the run carried none)."""
    outer = x.d if isinstance(x, Jet) else [0] * m
    inner = x.v if isinstance(x, Jet) else x
    if isinstance(inner, Jet):
        return arb(inner.v), [arb(g) for g in inner.d], [
            [arb(h) for h in (g.d if isinstance(g, Jet) else [0] * m)] for g in outer]
    return arb(inner), [arb(g) for g in outer], [[arb(0)] * m] * m


def power(x, y):
    if isinstance(y, Jet):
        return call("exp", y * call("log", x))
    if isinstance(x, Jet):
        return x.chain(power(x.v, y), y * power(x.v, y - 1))
    if x > 0 or y.is_integer():
        return x ** y
    return arb(0).union(x.upper() ** y.lower()).union(x.upper() ** y.upper()) \
        if x >= 0 and y > 0 else arb.nan()


def span(lo, hi):
    return arb(lo).union(arb(hi))


def up(x) -> float:
    hi = x.upper()
    return math.nextafter(float(hi.mid()) + float(hi.rad()) * (1 + 2**-50), math.inf)
