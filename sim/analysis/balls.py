"""CasADi SX Functions evaluated in ball arithmetic (python-flint's ``arb``).

An SX Function is a straight-line program; :func:`program` writes its algorithm out as
plain data (op names, work slots, constants as exact hexadecimal floats) and
:func:`evaluate` runs that data on real balls. Every operation is an arb operation, so the
result encloses the exact value of the expression for every point of the input balls: the
rigorous certificate evaluates the very expression graph that CasADi built (no second
model), and the certificate file carries the same program for its checker.

python-flint is imported by the caller (the ``[prove]`` extra); this module only needs
``arb`` passed in.
"""

from __future__ import annotations

from typing import Any

import casadi as ca

_UNARY = {"neg", "sq", "twice", "sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "exp",
          "log", "inv", "fabs", "assign"}
_BINARY = {"add", "sub", "mul", "div", "pow", "constpow", "atan2", "fmin", "fmax", "hypot"}
_NAMES = {getattr(ca, "OP_" + name.upper()): name
          for name in (*_UNARY, *_BINARY, "const", "input", "output")}


def program(f: ca.Function) -> dict:
    """The algorithm of an SX Function as data: ``inputs``/``outputs`` (non-zero counts) and
    ``ops``, each ``[op, out, a, b]`` over work slots (``["const", out, hex]``,
    ``["input", out, input, nz]``, ``["output", output, nz, slot]``)."""
    ops: list[list[Any]] = []
    for k in range(f.n_instructions()):
        code = f.instruction_id(k)
        name = _NAMES.get(code)
        if name is None:
            raise ValueError(f"{f.name()}: operation {code} has no ball form")
        args, outs = f.instruction_input(k), f.instruction_output(k)
        if name == "const":
            ops.append([name, outs[0], float(f.instruction_constant(k)).hex()])
        elif name == "input":
            ops.append([name, outs[0], args[0], args[1]])
        elif name == "output":
            ops.append([name, outs[0], outs[1], args[0]])
        else:
            ops.append([name, outs[0], *args[: 1 if name in _UNARY else 2]])
    return {"inputs": [f.nnz_in(i) for i in range(f.n_in())],
            "outputs": [f.nnz_out(i) for i in range(f.n_out())], "ops": ops}


def _pow(arb, x, y):
    """x^y for real balls, with x >= 0 allowed to touch 0 when y > 0 (monotone hull)."""
    if x > 0 or y.is_integer():
        return x ** y
    if x >= 0 and y > 0:
        top = x.upper()
        return arb(0).union(top ** y.lower()).union(top ** y.upper())
    return arb.nan()


def _apply(arb, name: str, a, b=None):
    match name:
        case "assign":
            return a
        case "add":
            return a + b
        case "sub":
            return a - b
        case "mul":
            return a * b
        case "div":
            return a / b
        case "neg":
            return -a
        case "sq":
            return a * a if not a.contains(0) else arb(0).union(abs(a).upper() ** 2)
        case "twice":
            return 2 * a
        case "inv":
            return 1 / a
        case "fabs":
            return abs(a)
        case "pow" | "constpow":
            return _pow(arb, a, b)
        case "atan2":
            return arb.atan2(a, b)
        case "fmin":
            return a.min(b)
        case "fmax":
            return a.max(b)
        case "hypot":
            return (a * a + b * b).sqrt()
    return getattr(a, name)()


def evaluate(prog: dict, inputs: list[list], arb) -> list[list]:
    """Run :func:`program`'s data on lists of arb balls (one list per input)."""
    work: dict[int, Any] = {}
    outs = [[arb(0)] * n for n in prog["outputs"]]
    for op in prog["ops"]:
        name = op[0]
        if name == "const":
            work[op[1]] = arb(float.fromhex(op[2]))
        elif name == "input":
            work[op[1]] = inputs[op[2]][op[3]]
        elif name == "output":
            outs[op[1]][op[2]] = work[op[3]]
        elif name in _UNARY:
            work[op[1]] = _apply(arb, name, work[op[2]])
        else:
            work[op[1]] = _apply(arb, name, work[op[2]], work[op[3]])
    return outs
