"""`fracjoint derive`: the printed equations are the paper's (44), in text and LaTeX."""

import pytest
import sympy as sp

from fracjoint.derive.render import symbolic_dynamics
from fracjoint.sim.cli import main


def test_sympy_rendering_equals_paper_closed_form():
    eqs = symbolic_dynamics(2)
    q1, q2, dq1, dq2, g = sp.symbols("q1 q2 dq1 dq2 g")
    l1, lc1, lc2, m1, m2, I1, I2 = sp.symbols("l1 lc1 lc2 m1 m2 I1 I2")
    c2 = sp.cos(q2)
    D = sp.Matrix([[m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + m1 * lc1**2 + I1 + I2,
                    m2 * lc2**2 + m2 * l1 * lc2 * c2 + I2],
                   [m2 * lc2**2 + m2 * l1 * lc2 * c2 + I2, m2 * lc2**2 + I2]])
    Cqd = sp.Matrix([-2 * m2 * l1 * lc2 * sp.sin(q2) * (dq1 * dq2 + dq2**2 / 2),
                     m2 * l1 * lc2 * sp.sin(q2) * dq1**2])
    G = sp.Matrix([(m1 * lc1 + m2 * l1) * g * sp.cos(q1) + m2 * lc2 * g * sp.cos(q1 + q2),
                   m2 * lc2 * g * sp.cos(q1 + q2)])
    for key, want in {"D": D, "Cqd": Cqd, "g": G}.items():
        assert sp.simplify(eqs[key] - want) == sp.zeros(*want.shape), key


def test_derive_prints_text_and_latex(capsys):
    assert main(["derive"]) == 0
    out = capsys.readouterr().out
    assert "two_link_paper" in out and "D(q):" in out and "cos(q1 + q2)" in out
    assert main(["derive", "--latex"]) == 0
    assert r"\cos{\left(q_{2} \right)}" in capsys.readouterr().out


@pytest.mark.slow
def test_derive_three_link_model(capsys):
    from fracjoint.derive import packaged_model_path

    assert main(["derive", "--model", str(packaged_model_path("three_link"))]) == 0
    out = capsys.readouterr().out
    assert "[3,3]" in out and "q3" in out
