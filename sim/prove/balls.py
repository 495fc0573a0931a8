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
    may be Jets themselves (second derivatives). Every operation is :func:`apply`'s."""

    def __init__(self, v, d: list):
        self.v, self.d = v, d


Jet.__neg__ = lambda a: apply("neg", a)
for _op, _name in (("add", "add"), ("sub", "sub"), ("mul", "mul"), ("div", "truediv")):
    setattr(Jet, f"__{_name}__", lambda a, b, op=_op: apply(op, a, b))
    setattr(Jet, f"__r{_name}__", lambda a, b, op=_op: apply(op, b, a))


def sq(a):
    return apply("sq", a)


# the operations of the file's programs on balls (UNARY: arb methods), and their partial
# derivatives from the arguments and the value r (on balls, or on Jets for second ones)
UNARY = ("sqrt", "exp", "log", "sin", "cos", "tan", "asin", "acos", "atan")
OPS = {"assign": lambda a: a, "neg": operator.neg, "twice": lambda a: 2 * a,
       "sq": lambda a: a * a if not a.contains(0) else arb(0).union(abs(a).upper() ** 2),
       "inv": lambda a: 1 / a, "add": operator.add, "sub": operator.sub, "mul": operator.mul,
       "div": operator.truediv, "atan2": arb.atan2, "pow": lambda a, b: power(a, b),
       "constpow": lambda a, b: power(a, b), "hypot": lambda a, b: (sq(a) + sq(b)).sqrt(),
       **{f: lambda a, f=f: getattr(a, f)() for f in UNARY}}
RATES = {"assign": lambda a, r: (1,), "neg": lambda a, r: (-1,), "twice": lambda a, r: (2,),
         "sq": lambda a, r: (2 * a,), "inv": lambda a, r: (-sq(r),),
         "add": lambda a, b, r: (1, 1), "sub": lambda a, b, r: (1, -1),
         "mul": lambda a, b, r: (b, a), "div": lambda a, b, r: (1 / b, -r / b),
         "atan2": lambda y, x, r: (x / (sq(x) + sq(y)), -y / (sq(x) + sq(y))),
         "hypot": lambda a, b, r: (a / r, b / r),
         "pow": lambda a, b, r: (b * apply("pow", a, b - 1), apply("log", a) * r),
         "sqrt": lambda a, r: (1 / (2 * r),), "exp": lambda a, r: (r,),
         "log": lambda a, r: (1 / a,), "sin": lambda a, r: (apply("cos", a),),
         "cos": lambda a, r: (-apply("sin", a),), "tan": lambda a, r: (1 + sq(r),),
         "asin": lambda a, r: (1 / apply("sqrt", 1 - sq(a)),),
         "acos": lambda a, r: (-1 / apply("sqrt", 1 - sq(a)),),
         "atan": lambda a, r: (1 / (1 + sq(a)),)}
RATES["constpow"] = RATES["pow"]


def apply(op: str, *args):
    """The operation op on balls, or on Jets by the chain rule (a Jet's value and partials
    are taken one level down, so Jets of Jets carry second derivatives)."""
    jets = [a for a in args if isinstance(a, Jet)]
    if not jets:
        return OPS[op](*args)
    values = [a.v if isinstance(a, Jet) else a for a in args]
    r = apply(op, *values)
    rates = RATES[op](*values, r)
    return Jet(r, [sum((p * a.d[i] for p, a in zip(rates, args, strict=True)
                        if isinstance(a, Jet)), 0) for i in range(len(jets[0].d))])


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
            work[at] = apply(op, *(work[i] for i in args))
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
    if x > 0 or y.is_integer():
        return x ** y
    return arb(0).union(x.upper() ** y.lower()).union(x.upper() ** y.upper()) \
        if x >= 0 and y > 0 else arb.nan()


def span(lo, hi):
    return arb(lo).union(arb(hi))


def up(x) -> float:
    hi = x.upper()
    return math.nextafter(float(hi.mid()) + float(hi.rad()) * (1 + 2**-50), math.inf)
