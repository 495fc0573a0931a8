"""Human-readable D(q), C(q,q')q' and g(q): the CasADi expressions translated to SymPy.

The translation walks the CasADi algorithm instruction by instruction, so what is printed
is the very expression the simulator and the code generator use, only simplified.
"""

from __future__ import annotations

import casadi as ca
import sympy as sp

from .dynamics import derive_plant
from .layout import PLANT_BLOCKS

_UNARY = {
    ca.OP_NEG: lambda a: -a, ca.OP_SQ: lambda a: a**2, ca.OP_TWICE: lambda a: 2 * a,
    ca.OP_SIN: sp.sin, ca.OP_COS: sp.cos, ca.OP_TAN: sp.tan, ca.OP_SQRT: sp.sqrt,
    ca.OP_EXP: sp.exp, ca.OP_LOG: sp.log, ca.OP_INV: lambda a: 1 / a,
    ca.OP_ASIN: sp.asin, ca.OP_ACOS: sp.acos, ca.OP_ATAN: sp.atan, ca.OP_FABS: sp.Abs,
    ca.OP_ASSIGN: lambda a: a,
}
_BINARY = {
    ca.OP_ADD: lambda a, b: a + b, ca.OP_SUB: lambda a, b: a - b,
    ca.OP_MUL: lambda a, b: a * b, ca.OP_DIV: lambda a, b: a / b,
    ca.OP_POW: lambda a, b: a**b, ca.OP_CONSTPOW: lambda a, b: a**b,
    ca.OP_ATAN2: sp.atan2,
}


def to_sympy(fun: ca.Function, symbols: list[list[sp.Symbol]]) -> list[sp.Matrix]:
    """Evaluate an SX Function on SymPy symbols: ``symbols[k]`` are input k's nonzeros."""
    work: dict[int, sp.Expr] = {}
    outs = [[sp.Integer(0)] * fun.nnz_out(k) for k in range(fun.n_out())]
    for k in range(fun.n_instructions()):
        op, args, res = fun.instruction_id(k), fun.instruction_input(k), fun.instruction_output(k)
        if op == ca.OP_INPUT:
            work[res[0]] = symbols[args[0]][args[1]]
        elif op == ca.OP_OUTPUT:
            outs[res[0]][res[1]] = work[args[0]]
        elif op == ca.OP_CONST:
            work[res[0]] = sp.nsimplify(fun.instruction_constant(k))
        elif op in _UNARY:
            work[res[0]] = _UNARY[op](work[args[0]])
        elif op in _BINARY:
            work[res[0]] = _BINARY[op](work[args[0]], work[args[1]])
        else:
            raise NotImplementedError(f"CasADi operation {op} has no SymPy translation")
    return [_dense(fun.sparsity_out(k), vals) for k, vals in enumerate(outs)]


def _dense(sparsity: ca.Sparsity, values: list[sp.Expr]) -> sp.Matrix:
    M = sp.zeros(sparsity.size1(), sparsity.size2())
    for (r, c), v in zip(zip(*sparsity.get_triplet(), strict=True), values, strict=True):
        M[r, c] = v
    return M


def symbolic_dynamics(n: int) -> dict[str, sp.Matrix]:
    """D, C q' and g of the n-link chain as simplified SymPy matrices.

    Symbols: q1.., dq1.. (link rates), and the parameters named as in the model file with the
    joint number as subscript (l1, lc1, m1, I1, ..., gravity as g).
    """
    plant = derive_plant(n)
    q = list(sp.symbols(f"q1:{n + 1}"))
    qd = list(sp.symbols(f"dq1:{n + 1}"))
    params = [sp.Symbol("g")] + [sp.Symbol(f"{k}{j + 1}") for k in PLANT_BLOCKS for j in range(n)]
    (D,) = to_sympy(plant.mass, [q, params])
    (Cqd,) = to_sympy(plant.coriolis_force, [q, qd, params])
    (g,) = to_sympy(plant.gravity, [q, params])
    tidy = lambda M: M.applyfunc(lambda e: sp.factor_terms(sp.trigsimp(sp.expand(e))))  # noqa: E731
    return {"D": tidy(D), "Cqd": tidy(Cqd), "g": tidy(g)}


def render(n: int, style: str = "text") -> str:
    """The equations as plain text (``style='text'``) or LaTeX (``'latex'``)."""
    eqs = symbolic_dynamics(n)
    titles = {"D": "D(q)", "Cqd": "C(q, dq) dq", "g": "g(q)"}
    if style == "latex":
        names = {"D": r"D(q)", "Cqd": r"C(q,\dot q)\,\dot q", "g": r"g(q)"}
        return "\n".join(f"{names[k]} = {sp.latex(M)}" for k, M in eqs.items())
    blocks = []
    for key, M in eqs.items():
        rows = [f"  [{r + 1}{'' if M.cols == 1 else f',{c + 1}'}] = {sp.sstr(M[r, c])}"
                for r in range(M.rows) for c in range(M.cols)]
        blocks.append(f"{titles[key]}:\n" + "\n".join(rows))
    return "\n\n".join(blocks)
