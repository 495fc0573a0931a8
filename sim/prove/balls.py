"""The file's programs on balls: CasADi's straight-line code, every operation an arb
operation, with forward derivatives (:class:`Jet`). Part of the checker (:mod:`.check`):
python-flint and the standard library only.
"""

from __future__ import annotations

import math
import operator

from flint import arb


class Jet:
    """A value v with its gradient g in the m cell coordinates and, to second order, its
    Hessian h (m x m; None: first order), for forward differentiation on balls (over a cell:
    enclosures of them over it, the mean value's). Every operation is :func:`apply`'s."""

    def __init__(self, v, g: list, h: list | None = None):
        self.v, self.g, self.h = v, g, h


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
    """The operation op on balls, or on Jets by the chain rule: the partials (RATES) at
    the arguments one order down give the gradient, and their own gradients the Hessian."""
    if not any(isinstance(a, Jet) for a in args):
        return OPS[op](*args)
    low = [(a.v if a.h is None else Jet(a.v, a.g)) if isinstance(a, Jet) else a for a in args]
    r = apply(op, *low)
    pairs = [(p, a) for p, a in zip(RATES[op](*low, r), args, strict=True)
             if isinstance(a, Jet)]
    m = len(pairs[0][1].g)
    if pairs[0][1].h is None:
        return Jet(r, [sum(p * a.g[i] for p, a in pairs) for i in range(m)])
    return Jet(r.v, r.g, [[sum(p.v * a.h[i][j] + p.g[j] * a.g[i] if isinstance(p, Jet) else
                               p * a.h[i][j] for p, a in pairs) for j in range(m)]
                          for i in range(m)])


def run(prog: dict, inputs: list[list], order: int = 0) -> list:
    """The file's straight-line program on arb balls (its first output); with ``order`` 1
    or 2, Jets in the entries of the first input (:func:`derivatives` reads them)."""
    work, out, m = {}, [arb(0)] * prog["outputs"][0], len(inputs[0])
    seeds = [[int(i == k) for k in range(m)] for i in range(m)]
    hessian = [[0] * m for _ in range(m)] if order == 2 else None
    for op, at, *args in prog["ops"]:
        if op == "const":
            work[at] = arb(float.fromhex(args[0]))
        elif op == "input":
            x = inputs[args[0]][args[1]]
            work[at] = Jet(x, seeds[args[1]], hessian) if order and args[0] == 0 else x
        elif op == "output":
            out[args[0]] = work[args[1]] if at == 0 else out[args[0]]
        else:  # an operation of OPS; any other name fails the certificate
            work[at] = apply(op, *(work[i] for i in args))
    return out


def derivatives(x, m: int) -> tuple:
    """A run's output as its value, first derivatives (m) and second (m x m; None from a
    first-order run), as balls (zero where the run carried none)."""
    x = x if isinstance(x, Jet) else Jet(x, [0] * m, [[0] * m] * m)
    return arb(x.v), [arb(y) for y in x.g], x.h and [[arb(y) for y in row] for row in x.h]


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
