"""CasADi SX Functions evaluated in ball arithmetic (python-flint's ``arb``).

An SX Function is a straight-line program; :func:`program` writes its algorithm out as
plain data (op names, work slots, constants as exact hexadecimal floats), which the
checker's :func:`fracjoint.prove.loop.run` runs on real balls. Every operation is an arb
operation, so the result encloses the exact value of the expression for every point of the
input balls: the rigorous certificate evaluates the very expression graph that CasADi built
(no second model), and the certificate file carries the program for its checker.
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
