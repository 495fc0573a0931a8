"""The rigorous certificate: ball evaluation of the CasADi graph, the proof, its checker."""

from __future__ import annotations

import ast
import copy
import json
import math
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fracjoint.derive.stability import loop_functions
from fracjoint.sim.analysis.stability import linear_loop, mimo_zeros
from fracjoint.sim.analysis.uncertainty import make_box
from fracjoint.sim.cli.main import main
from fracjoint.sim.core.scenario import load_scenario

flint = pytest.importorskip("flint", reason="needs the [prove] extra")

from fracjoint.prove import check as checker  # noqa: E402  (python-flint first)
from fracjoint.prove.balls import derivatives, run  # noqa: E402
from fracjoint.prove.check import cover, phi  # noqa: E402
from fracjoint.prove.loop import enclosure, scale, terms  # noqa: E402
from fracjoint.sim.analysis import rigorous  # noqa: E402
from fracjoint.sim.analysis.balls import program  # noqa: E402
from fracjoint.sim.analysis.margins import coupled_loop, loop_matrices  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FACTOR = "controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
POSE = "0.4,1.2"


@pytest.fixture
def coarse_balls():
    """Balls at 44 bits: a ball as tight as a double (the prover sets 80) need not hold
    CasADi's rounded double, whose own rounding errors add up along the graph."""
    before, flint.ctx.prec = flint.ctx.prec, 44
    yield
    flint.ctx.prec = before


def test_the_ball_evaluator_contains_casadi_at_random_points(coarse_balls):
    """The checker's program runner on arb balls holds CasADi's float evaluation of the same
    graph, Δ on the axis (of ω and θ) and the loop matrices (of θ), at points and over boxes;
    its forward derivatives in the first input (first and second) agree with CasADi's at
    points, and over an interval of ω the first holds the mean slope between its ends (the
    mean value theorem)."""
    loop = linear_loop(load_scenario(None))
    arb, rng = flint.arb, np.random.default_rng(1)
    w, theta = ca.SX.sym("w"), ca.SX.sym("theta", loop.theta.size)
    matrices = loop_matrices(loop.structure)(theta)
    for out in (ca.vertcat(*loop_functions(loop.structure)["delta"](w, theta)),
                ca.densify(ca.vertcat(*map(ca.vec, matrices)))):
        f = ca.Function("f", [w, theta], [out])
        J = ca.Function("J", [w, theta], [ca.densify(ca.jacobian(out, w)),
                                          ca.densify(ca.jacobian(ca.jacobian(out, w), w))])
        prog = program(f)
        for _ in range(5):
            x = [np.array([10 ** rng.uniform(-3, 4)]),
                 loop.theta * (1 + 0.2 * rng.standard_normal(loop.theta.size))]
            balls = [[arb(float(v)) for v in a] for a in x]
            for ball, value in zip(run(prog, balls), np.asarray(f(*x)).ravel(), strict=True):
                assert ball.contains(float(value)), (ball, value)
                assert float(ball.rad()) <= 1e-6 * abs(float(value)) + 1e-300
            found = [derivatives(y, 1) for y in run(prog, balls, 2)]
            for (_, (rate,), ((bend,),)), one, two in zip(found, *(
                    np.asarray(d).ravel() for d in J(*x)), strict=True):
                assert abs(float(rate.mid()) - one) <= 1e-6 * abs(one) + 1e-12, (rate, one)
                assert abs(float(bend.mid()) - two) <= 1e-6 * abs(two) + 1e-12, (bend, two)
        # over a box of inputs: the float value at a point inside lies in the ball
        box = [[arb(2.0).union(arb(2.5))],
               [arb(float(v)).union(arb(float(v) * 1.01)) for v in loop.theta]]
        for ball, value in zip(run(prog, box), np.asarray(f(2.2, loop.theta * 1.005)).ravel(),
                               strict=True):
            assert ball.contains(float(value))
        point = [arb(float(v)) for v in loop.theta]
        ends = [run(prog, [[arb(e)], point]) for e in (2.0, 2.5)]
        for y, a, b in zip(run(prog, [[arb(2.0).union(arb(2.5))], point], 1), *ends,
                           strict=True):
            assert derivatives(y, 1)[1][0].overlaps((b - a) / 0.5)


def test_every_operation_differentiates_as_casadi_does_in_two_coordinates(coarse_balls):
    """Each operation the runner knows (but inv: CasADi writes 1/b as a div), in expressions
    of two coordinates: values, gradient and the whole Hessian (the mixed term too) on balls
    agree with CasADi's at points."""
    x = ca.SX.sym("x", 2)
    a, b = x[0], x[1]
    parts = [-a, 2 * a, a * a, 1 / b, a + b, a - b, a * b, a / b, ca.atan2(b, a),
             ca.sqrt(a * a + b * b), a ** b, a ** 2.5, ca.sqrt(a), ca.exp(a), ca.log(b),
             ca.sin(a * b), ca.cos(a), ca.tan(b), ca.asin(a / 4), ca.acos(b / 4), ca.atan(a)]
    out = ca.vertcat(*[p * (1 + b) for p in parts])  # each part times b: mixed terms
    f = ca.Function("f", [x], [out], {"cse": True})
    H = ca.Function("H", [x], [ca.densify(ca.jacobian(out, x)),
                                ca.densify(ca.vertcat(*(ca.vec(ca.hessian(out[i], x)[0])
                                                        for i in range(out.numel()))))])
    prog = program(f)
    assert {op for op, *_ in prog["ops"]} >= {"neg", "twice", "sq", "add", "sub", "mul",
                                               "div", "atan2", "pow", "constpow", "sqrt", "exp",
                                               "log", "sin", "cos", "tan", "asin", "acos", "atan"}
    for point in ([0.7, 1.3], [2.1, 0.4], [1.5, 2.9]):
        grad, hess = (np.asarray(m) for m in H(point))
        for i, y in enumerate(run(prog, [[flint.arb(v) for v in point]], 2)):
            value, rates, bends = derivatives(y, 2)
            assert value.contains(float(f(point)[i]))
            for got, want in zip([*rates, *(h for row in bends for h in row)],
                                 [*grad[i], *hess[4 * i:4 * i + 4].ravel()], strict=True):
                assert abs(float(got.mid()) - want) <= 1e-9 * (1 + abs(want)), (i, got, want)


def test_the_continuous_determinant_equals_the_sampled_loop_at_random_frequencies():
    """Φ on balls (the CasADi graph walked on arb balls) against an independent float
    evaluation of det(sI - A - B K(s)), K(s) = (Kp + Ki s^-λ2)(M0 + M1 s^-λ1), scaled as the
    proof scales it: (ab)^n / ((1 + s)^nx ((1 + a)(1 + b))^n), a = s^λ1, b = s^λ2."""
    scenario = load_scenario(None, ["controller.Kp=[1.0,2.0]"])  # an unstable loop too
    for sc in (load_scenario(None), scenario):
        pose = np.array([0.4, 1.2])
        prover = rigorous.Prover(sc, None, path=False, pose=pose)
        t, loop = terms(prover.model, []), coupled_loop(sc, pose)
        nx, n = loop.A.shape[0], loop.n
        lam1, lam2 = sc.controller.orders
        for w in 10 ** np.random.default_rng(4).uniform(-3, 7, 8):
            s, ball = 1j * w, phi(prover.model, t, float(w))
            a, b = s**lam1, s**lam2
            K = (loop.Kp + loop.Ki / b)[:, None] * (loop.M0 + loop.M1 / a)
            expected = (a * b) ** n * np.linalg.det(s * np.eye(nx) - loop.A - loop.B @ K) / (
                (1 + s) ** nx * ((1 + a) * (1 + b)) ** n)
            got = complex(float(ball.real.mid()), float(ball.imag.mid()))
            assert abs(got - expected) <= 1e-9 * abs(expected), (w, got, expected)
            assert float(ball.real.rad()) <= 1e-7 * abs(expected)
        limit = phi(prover.model, t, None)  # ω = ∞: det [[I, 0], [Kp M0, I]]
        assert limit.contains(1) and float(limit.rad()) < 1e-9


def test_the_complementary_sensitivity_equals_the_determinant_ratios_of_the_sampled_loop():
    """The margin tests' T (:func:`fracjoint.prove.loop.transfer`) at a point against
    independent float determinants of the continuous loop det(sI - A - B K(s)): 1 - T_jj is
    the ratio with channel j's gains zeroed, det(I - T) the one with every gain zeroed; and
    over a cell (an F range and an ω interval) T holds its values at random points."""
    sc, pose = load_scenario(None), np.array([0.4, 1.2])
    box = make_box([f"{FACTOR}=0.9:1.1"], "test", sc)
    prover = rigorous.Prover(sc, box, path=False, pose=pose, disk=0.3)
    rng = np.random.default_rng(5)
    lam1, lam2 = sc.controller.orders
    for f, w in zip(rng.uniform(0.9, 1.1, 4), 10 ** rng.uniform(-1, 3, 4), strict=True):
        loop = coupled_loop(sc.updated(box.assignments([f])), pose)
        s = 1j * w
        a, b = s**lam1, s**lam2
        K = (loop.Kp + loop.Ki / b)[:, None] * (loop.M0 + loop.M1 / a)

        def det(k: np.ndarray, s: complex = s, loop=loop) -> complex:
            return np.linalg.det(s * np.eye(loop.A.shape[0]) - loop.A - loop.B @ k)
        T = enclosure(prover.model.c, [(terms(prover.model, [[f, f]]), [(w, w)])], True)[0][1]["T"]
        t = np.array([[complex(float(x.real.mid()), float(x.imag.mid())) for x in r] for r in T])
        for j in range(2):
            zeroed = K.copy()
            zeroed[j] = 0
            assert abs(1 - t[j, j] - det(zeroed) / det(K)) <= 1e-8, (f, w, j)
        assert abs(np.linalg.det(np.eye(2) - t) - det(0 * K) / det(K)) <= 1e-8, (f, w)
        assert max(float(x.rad()) for r in T for x in r) <= 1e-8
    cell, omegas = [[0.95, 1.0]], [(3.0, 3.3)]
    T = enclosure(prover.model.c, [(terms(prover.model, cell), omegas)], True)[0][1]["T"]
    for f, w in zip(rng.uniform(0.95, 1.0, 5), rng.uniform(3.0, 3.3, 5), strict=True):
        inner = enclosure(prover.model.c, [(terms(prover.model, [[f, f]]), [(w, w)])], True)
        for big, small in zip((x for r in T for x in r), (x for r in inner[0][1]["T"]
                                                          for x in r), strict=True):
            assert big.contains(small), (f, w)


@pytest.fixture(scope="module")
def proved(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prove")
    assert main(["certify", "--rigorous", "--pose", POSE, "--box", f"{FACTOR}=0.19:0.21",
                 "--out", str(out)]) == 0
    return out / "certificate.json"


def test_a_stable_loop_is_proved_and_the_checker_accepts_it(proved, capsys):
    cert = json.loads(proved.read_text())
    assert cert["proved"] and cert["cells"]
    assert [0.0, 1e-3] in [c["omega"] for c in cert["cells"]]
    assert [rigorous.W_TOP, None] in [c["omega"] for c in cert["cells"]]  # the tail to ∞
    assert checker.main([str(proved)]) == 0
    assert "certificate holds" in capsys.readouterr().out
    # the sampled count agrees at the box's ends
    scenario = load_scenario(None)
    for v in (0.19, 0.21):
        loop = linear_loop(scenario.updated({k: v for k in FACTOR.split("+")}),
                           np.array([0.4, 1.2]))
        assert mimo_zeros(loop).stable


def _tampered(proved: Path, tmp_path: Path, change) -> list[str]:
    cert = json.loads(proved.read_text())
    change(cert)
    path = tmp_path / "tampered.json"
    path.write_text(json.dumps(cert))
    assert checker.main([str(path)]) == 1
    return checker.check(cert)


def test_a_shrunk_enclosure_is_rejected(proved, tmp_path):
    def shrink(cert):
        lo, hi = cert["cells"][40]["enclosure"][1]
        cert["cells"][40]["enclosure"][1] = [lo + (hi - lo) / 4, hi - (hi - lo) / 4]

    assert any("too small" in e for e in _tampered(proved, tmp_path, shrink))


def test_a_removed_cell_leaves_a_gap_and_is_rejected(proved, tmp_path):
    assert any("gap" in e for e in _tampered(proved, tmp_path,
                                             lambda cert: cert["cells"].pop(40)))


def test_a_tampered_spine_is_rejected(proved, tmp_path):
    """The count is taken at the spine: it must be the domain's centre, its frequency cells
    must tile the axis."""
    def outside(cert):
        for cell in cert["spine"]:
            cell["box"] = [[0.25, 0.25]]

    def gap(cert):
        cert["spine"].pop(len(cert["spine"]) // 2)

    assert any("not at the domain's centre" in e for e in _tampered(proved, tmp_path, outside))
    assert any(e.startswith("the spine: a gap") for e in _tampered(proved, tmp_path, gap))


def test_a_bad_worker_count_is_one_line_naming_it(tmp_path, capsys):
    assert main(["certify", "--rigorous", "--workers", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workers" in err[0]


def _kp_index() -> int:
    """Where Kp of joint 1 is in θ."""
    scenario = load_scenario(None)
    changed = linear_loop(scenario.updated({"controller.Kp": 0.11})).theta != \
        linear_loop(scenario).theta
    return int(np.flatnonzero(changed)[0])


def test_a_changed_parameter_is_rejected(proved, tmp_path):
    def kp(cert):
        cert["theta"][_kp_index()] *= 1.1

    def domain(cert):
        cert["domain"][0][1] = 0.25

    assert _tampered(proved, tmp_path, kp)
    assert _tampered(proved, tmp_path, domain)


def test_a_boundary_inside_the_path_is_refused_naming_the_cell(tmp_path):
    # stable at the poses t = 0, 2.5, 5, 7.5 s, unstable on t in (0.6, 2.4) s between two
    scenario = load_scenario(None, ["controller.Kp=0.38", "controller.Ki=1.4"])
    poses = scenario.reference(np.array([0.0, 2.5, 5.0, 7.5, 1.5])).q
    counts = [mimo_zeros(linear_loop(scenario, q)).unstable_roots for q in poses]
    assert counts == [0, 0, 0, 0, 2]
    prover = rigorous.Prover(scenario, None)
    outcome = rigorous.prove(prover, depth_limit=5)
    assert not outcome.proved
    t_lo, t_hi = outcome.failure["box"][-1]
    assert 0.0 <= t_lo < t_hi <= 2.5, outcome.failure
    cert = rigorous.certificate(prover, outcome, {})
    assert checker.check(cert)  # the file of a refused proof does not check either


def test_without_python_flint_rigorous_exits_3_with_the_install_command(monkeypatch, capsys,
                                                                        tmp_path):
    monkeypatch.setitem(sys.modules, "flint", None)
    assert main(["certify", "--rigorous", "--pose", POSE, "--out", str(tmp_path)]) == 3
    assert "pip install 'fracjoint[prove]'" in capsys.readouterr().err


def _code_lines(text: str) -> int:
    """Lines that hold code: not blank, not only a comment, not a docstring's."""
    tree, docs = ast.parse(text), set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(
                body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            docs.update(range(body[0].lineno, body[0].end_lineno + 1))
    return sum(1 for i, line in enumerate(text.splitlines(), 1)
               if i not in docs and line.strip() and not line.strip().startswith("#"))


CHECKER = ["balls.py", "check.py", "disks.py", "loop.py"]


def test_the_checker_stays_small():
    """Its code (docstrings, comments and blank lines aside) must not grow: 435 lines now,
    75 of them the programs on balls with their forward derivatives (the file carries no
    derivative to trust), where the rigorous-certificate issue asks for 300."""
    assert sum(_code_lines((ROOT / "sim" / "prove" / name).read_text())
               for name in CHECKER) <= 435


@pytest.mark.parametrize("name", CHECKER)
def test_the_checker_imports_nothing_of_fracjoint(name):
    path = ROOT / "sim" / "prove" / name
    tree = ast.parse(path.read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
              and not n.level]
    own = {n.module or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
           and n.level for a in n.names}
    assert own <= {"balls", "check", "disks", "loop"}, own  # the checker's own files
    assert names and not any(name.startswith("fracjoint") or not name for name in names), names


def test_a_copy_of_the_file_checks_alone(proved):
    cert = copy.deepcopy(json.loads(proved.read_text()))
    assert checker.check(cert) == []


@pytest.mark.slow
def test_rigorous_proves_the_tuned_design_and_the_checker_accepts_the_file(tmp_path, capsys):
    out = tmp_path / "t"
    code = main(["tune", "--controller", "fractional", "--free", "Kp", "--set",
                 "simulation.T=1.0", "--set", "trajectory.period=1.0", "--set",
                 "trajectory.radius=0.01", "--box", f"{FACTOR}=0.199:0.201", "--poses", "2",
                 "--points", "8", "--starts", "0", "--disk-margin", "0", "--delay-margin", "0",
                 "--continuous", "--rigorous", "--out", str(out), "--json"])
    entry = json.loads(capsys.readouterr().out)["controllers"]["fractional"]
    assert code == 0 and entry["certificate"]["certified"]
    assert entry["rigorous"]["stable"] and entry["rigorous"]["proved"]
    cert = json.loads((out / "rigorous_fractional" / "certificate.json").read_text())
    assert cert["claim"]["pose"] == "the whole trajectory"
    assert checker.main([str(out / "rigorous_fractional" / "certificate.json")]) == 0
    assert "rigorous certificate:** the continuous frozen-pose loop is proved stable" in (
        out / "report.md").read_text()


# -- the digital loop ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def digital_proved(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("digital")
    assert main(["certify", "--rigorous", "--digital", "--pose", POSE, "--disk-margin", "0.05",
                 "--out", str(out)]) == 0
    return out / "certificate.json"


def test_the_digital_determinant_equals_the_sampled_loop_at_random_frequencies():
    """Φ̂ = det M on balls (the CasADi graph walked on arb balls, A_d by the ball exponential)
    against an independent float evaluation of det(I - A_d/z - z^-(d+1) B_d K(z)) (SciPy's
    expm, the operators' own responses, σ = 0), scaled by (q^λ1 q^λ2)^n h^-5n."""
    from scipy.linalg import expm

    scenario = load_scenario(None)
    pose = np.array([0.4, 1.2])
    prover = rigorous.Prover(scenario, None, path=False, pose=pose, digital=True)
    t = terms(prover.model, [])
    loop = coupled_loop(scenario, pose, digital=True)
    h, d, n, nx = scenario.dt, scenario.delay_steps, loop.n, loop.A.shape[0]
    big = np.zeros((nx + n, nx + n))
    big[:nx, :nx], big[:nx, nx:] = loop.A * h, loop.B * h
    E = expm(big)
    Ad, Bd = E[:nx, :nx], E[:nx, nx:]
    lam1, lam2 = scenario.controller.orders
    for w in np.random.default_rng(3).uniform(0.5, np.pi / h, 6):
        z = np.exp(1j * w * h)
        K = (loop.Kp + loop.Ki * loop.G2(np.array([1j * w])))[:, None] * \
            (loop.M0 + loop.G1(np.array([1j * w]))[0] * loop.M1)
        det = np.linalg.det(np.eye(nx) - Ad / z - z ** -(d + 1) * Bd @ K)
        q = (1 - 1 / z) / h
        expected = det * (q ** lam1 * q ** lam2) ** n * h ** -nx
        ball = phi(prover.model, t, float(w))
        got = complex(float(ball.real.mid()), float(ball.imag.mid()))
        assert abs(got - expected) <= 1e-7 * abs(expected), (w, got, expected)
        assert float(ball.real.rad()) <= 1e-7 * abs(expected)


def test_the_digital_loop_is_proved_with_a_disk_floor_and_the_checker_accepts_it(
        digital_proved, capsys):
    cert = json.loads(digital_proved.read_text())
    assert cert["proved"] and cert["format"] == "fracjoint-rigorous-2"
    assert cert["claim"]["statement"].startswith("the digital frozen-pose linearisation")
    assert checker.main([str(digital_proved)]) == 0
    out = capsys.readouterr().out
    assert "certificate holds over the domain []" in out and "disk-margin floor 0.05" in out


def test_a_tampered_digital_file_is_rejected(digital_proved, tmp_path):
    def shrink(cert):
        lo, hi = cert["cells"][60]["enclosure"][0]
        cert["cells"][60]["enclosure"][0] = [lo + (hi - lo) / 4, hi - (hi - lo) / 4]

    def gain(cert):
        cert["theta"][_kp_index()] *= 1.5

    def delay(cert):
        cert["delay_steps"] = 3

    def endless(cert):  # a last cell to ∞ in a digital file, which needs an end of ∞
        cert["end"] = math.inf
        cert["cells"][-1]["omega"][1] = None

    def orders(cert):  # 1 + s^λ vanishes in Re s > 0 for λ > 2: a count would be wrong
        cert["orders"] = [2.5, 0.5]

    def beyond(cert):  # the count must read Φ̂ at π/dt inside its last cell
        last = max(cert["spine"], key=lambda c: c["omega"][0])
        cert["spine"].append({**last, "omega": [cert["end"], 1.5 * cert["end"]]})
        cert["end"] *= 1.5

    assert any("too small" in e for e in _tampered(digital_proved, tmp_path, shrink))
    assert any("gap" in e for e in _tampered(digital_proved, tmp_path,
                                             lambda cert: cert["cells"].pop(60)))
    assert _tampered(digital_proved, tmp_path, gain)
    assert _tampered(digital_proved, tmp_path, delay)
    assert any("orders" in e for e in _tampered(digital_proved, tmp_path, endless))
    assert any("orders" in e for e in _tampered(digital_proved, tmp_path, orders))
    assert any("does not hold π/dt" in e for e in _tampered(digital_proved, tmp_path, beyond))


@pytest.mark.parametrize("digital", [False, True])
@pytest.mark.parametrize("margin, flag, key, below, above, expected",
                         [("disk", "--disk-margin", "disk", 0.98, 1.02, (0.09, 0.11)),
                          ("delay_s", "--delay-margin", "delay", 0.95, 1.05, (0.019, 0.022))])
def test_a_margin_floor_is_proved_below_the_sampled_margin_and_refused_above(
        digital, margin, flag, key, below, above, expected, tmp_path, capsys):
    """The sampled coupled margin (each channel and all at once,
    :mod:`~fracjoint.sim.analysis.margins`) brackets the proved floor."""
    from fracjoint.sim.analysis.margins import coupled_margins, worst

    sampled = worst(coupled_margins(coupled_loop(load_scenario(None), np.array([0.4, 1.2]),
                                                 digital=digital)))[margin]
    assert expected[0] < sampled < expected[1]
    flags = ["certify", "--rigorous", "--pose", POSE, *(["--digital"] if digital else [])]
    assert main([*flags, flag, f"{below * sampled:.5f}", "--out", str(tmp_path / "low")]) == 0
    assert f"{key} margin" in capsys.readouterr().out
    path = tmp_path / "low" / "certificate.json"
    assert checker.main([str(path)]) == 0
    cert = json.loads(path.read_text())
    cert[key] = 1.5 * sampled  # a claimed floor the cells do not bear
    assert any("margin test fails" in e for e in checker.check(cert))
    assert main([*flags, flag, f"{above * sampled:.5f}", "--out", str(tmp_path / "high")]) == 1
    assert "failing cell" in capsys.readouterr().out


def test_an_unstable_digital_loop_is_refused_with_its_mode_count(tmp_path, capsys):
    scenario = load_scenario(None, ["controller.Kp=[1.0,2.0]"])
    assert coupled_loop(scenario, np.array([0.4, 1.2]), digital=True).unstable_zeros() == 4
    assert main(["certify", "--rigorous", "--digital", "--pose", POSE,
                 "--set", "controller.Kp=[1.0,2.0]", "--out", str(tmp_path)]) == 1
    assert "4 closed-loop modes with |z| >= 1" in capsys.readouterr().out


@pytest.mark.parametrize("flags, key", [(["--set", "operator.method=gl-soe"], "operator.method"),
                                        (["--set", "controller.accel=filtered"],
                                         "controller.accel")])
def test_what_the_digital_proof_does_not_cover_is_refused(flags, key, tmp_path, capsys):
    assert main(["certify", "--rigorous", "--digital", "--pose", POSE, *flags,
                 "--out", str(tmp_path)]) == 2
    assert key in capsys.readouterr().err


def test_the_digital_loop_is_proved_over_a_box_and_the_checker_accepts_it(tmp_path, capsys):
    assert main(["certify", "--rigorous", "--digital", "--pose", POSE, "--box",
                 f"{FACTOR}=0.1995:0.2005", "--out", str(tmp_path)]) == 0
    cert = json.loads((tmp_path / "certificate.json").read_text())
    assert cert["domain"] == [[0.1995, 0.2005]] and cert["proved"]
    assert checker.main([str(tmp_path / "certificate.json")]) == 0


def _inside(exact, m: complex, r: float) -> bool:
    """The flint ball ``exact`` lies within r of m (decided by flint)."""
    return bool(abs(exact - flint.acb(m.real, m.imag)) < r)


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_the_float_disks_hold_every_exact_product_and_combination(data):
    """Disk arithmetic (midpoints and radii in doubles) against exact products of points
    on the disks' edges, in flint at 300 bits: every entry of A B and Σ c_k C_k holds its
    exact value, across 2^-60 to 2^60 in scale and radii from none to large."""
    from fracjoint.prove.disks import Disk, lin, mul

    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    n, k, p = (data.draw(st.integers(1, 7)) for _ in range(3))

    def draw(shape):
        scale = 2.0 ** rng.integers(-60, 61, shape)
        m = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * scale
        r = np.abs(m) * rng.choice([0.0, 1e-15, 1e-3, 1.0], shape)
        return Disk(m, r)

    def edge(d):  # an exact point on each entry's disk, as flint balls
        turn = rng.uniform(0, 2 * np.pi, d.m.shape)
        return np.vectorize(lambda m, r, a: flint.acb(m.real, m.imag) + flint.acb(r) * (
            1 - flint.arb(2.0**-30)) * flint.acb(0, flint.arb(a)).exp(), otypes=[object])(
            d.m, d.r, turn)

    before, flint.ctx.prec = flint.ctx.prec, 300
    try:
        A, B, c, C = draw((n, k)), draw((k, p)), draw((k,)), draw((k, n, p))
        got, combined = mul(A, B), lin(c, C)
        a, b, cc, CC = edge(A), edge(B), edge(c), edge(C)
        for i in range(n):
            for j in range(p):
                assert _inside(sum((a[i, x] * b[x, j] for x in range(k)), flint.acb(0)),
                               got.m[i, j], got.r[i, j])
                assert _inside(sum((cc[x] * CC[x, i, j] for x in range(k)), flint.acb(0)),
                               combined.m[i, j], combined.r[i, j])
    finally:
        flint.ctx.prec = before


@pytest.mark.parametrize("digital", [False, True])
def test_the_cell_enclosure_holds_phi_at_random_points_of_the_cell(digital):
    """Φ = N / det G over a cell (F and ω ranges at a pose, the continuous tail to ∞
    included) holds Φ at points of the cell (a point cell: its radius is rounding)."""
    scenario = load_scenario(None)
    box = make_box([f"{FACTOR}=0.9:1.1"], "--box", scenario)
    prover = rigorous.Prover(scenario, box, path=False, pose=np.array([0.4, 1.2]),
                             digital=digital)
    rng, tight = np.random.default_rng(5), 0
    top = [(3000.0, prover.end)] if digital else [(3000.0, 1e4), (1e6, None)]
    omegas = [(0.0, 1e-3), (2.0, 2.5), (40.0, 45.0), *top]
    for cell in ([[0.9, 1.1]], [[1.0, 1.0125]]):
        t = terms(prover.model, cell)
        for (lo, hi), (value, got) in zip(omegas, enclosure(prover.model.c, [(t, omegas)]),
                                          strict=True):
            whole = value * scale(got["det"])
            tight += not whole.contains(0)
            ws = rng.uniform(lo, hi, 3) if hi else lo / rng.uniform(1e-9, 1, 3)
            for x, w in zip(rng.uniform(*cell[0], 3), ws, strict=True):
                point = phi(prover.model, terms(prover.model, [[float(x)] * 2]), float(w))
                assert whole.contains(point), (cell, lo, hi, x, w)
    assert tight >= 4  # the narrow cells' enclosures exclude 0: the test has teeth


def test_cells_enclosed_together_are_enclosed_as_each_alone():
    """The prover encloses the cells on top of its stack together, across parameter cells,
    where the checker encloses one parameter cell at a time: each interval must get its own
    cell's enclosure and T either way (the same balls up to the floats' order of summation)."""
    scenario = load_scenario(None)
    box = make_box([f"{FACTOR}=0.9:1.1"], "--box", scenario)
    prover = rigorous.Prover(scenario, box, pose=np.array([0.4, 1.2]), digital=True,
                             disk=0.3, delay=0.002)
    groups = [(terms(prover.model, [[0.9, 0.95], [4.0, 4.1]]), [(2.0, 2.5), (40.0, 45.0)]),
              (terms(prover.model, [[1.05, 1.1], [0.0, 0.1]]), [(0.0, 1e-3)]),
              (terms(prover.model, [[1.0, 1.0], [6.0, 6.0]]), [(2.0, 2.5), (5.0, 5.5)])]
    together = enclosure(prover.model.c, groups, True)
    alone = [x for group in groups for x in enclosure(prover.model.c, [group], True)]
    for (n, got), (m, want) in zip(together, alone, strict=True):
        for a, b in [(n, m), *zip((x for r in got["T"] for x in r),
                                  (x for r in want["T"] for x in r), strict=True)]:
            assert abs(complex(a.mid()) - complex(b.mid())) <= 1e-12 * (1 + abs(complex(b.mid())))
            assert abs(float(a.rad()) - float(b.rad())) <= 1e-9 * (1e-12 + float(b.rad()))
    assert len({complex(n.mid()) for n, _ in alone}) == len(alone)  # different cells


@pytest.mark.parametrize("workers", [1, 2])
def test_the_progress_reports_add_up_to_the_whole_domain(workers):
    """One process reports each cell, worker processes each part of the domain; either
    way the shares add up to the domain and the checker accepts the cells."""
    scenario = load_scenario(None)
    box = make_box([f"{FACTOR}=0.19:0.21"], "--box", scenario)
    prover = rigorous.Prover(scenario, box)
    prover.span[-1] = [0.0, 0.04]  # the path's first 0.04 s
    shares: list[float] = []
    outcome = rigorous.prove(prover, report=shares.append, workers=workers)
    parts = len(outcome.cells) if workers == 1 else rigorous.PARTS * workers
    assert outcome.proved and len(shares) == parts and outcome.groups > 1
    assert abs(sum(shares) - 1.0) < 1e-12
    assert checker.check(rigorous.certificate(prover, outcome, {})) == []


def _tiles(boxes: list, region: list) -> bool:
    """The reference: exact total area and pairwise disjoint interiors, inside the region."""
    from fractions import Fraction

    def area(b):
        return math.prod((Fraction(hi) - Fraction(lo) for lo, hi in b), start=Fraction(1))

    inside = all(r[0] <= lo < hi <= r[1] for b in boxes
                 for (lo, hi), r in zip(b, region, strict=True))
    apart = all(any(max(x[0], y[0]) >= min(x[1], y[1]) for x, y in zip(a, b, strict=True))
                for i, a in enumerate(boxes) for b in boxes[i + 1:])
    return inside and apart and sum(map(area, boxes)) == area(region)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_the_cover_check_agrees_with_exact_area_and_disjointness(data):
    """Random guillotine partitions of a rectangle (cuts at halves and thirds), then one
    change (a box split in two, dropped, doubled, widened or halved): the checker's cover
    test accepts exactly what the reference accepts."""
    boxes, todo = [], [[[0.0, 1.0], [0.0, 8.0]]]
    while todo:
        b = todo.pop()
        if len(boxes) + len(todo) > 12 or not data.draw(st.booleans()):
            boxes.append(b)
            continue
        d = data.draw(st.integers(0, 1))
        lo, hi = b[d]
        v = data.draw(st.sampled_from([(lo + hi) / 2, lo + (hi - lo) / 3]))
        todo += [[*b[:d], [lo, v], *b[d + 1:]], [*b[:d], [v, hi], *b[d + 1:]]]
    region = [[0.0, 1.0], [0.0, 8.0]]
    assert cover(copy.deepcopy(boxes), region) is None
    i = data.draw(st.integers(0, len(boxes) - 1))
    change = data.draw(st.sampled_from(["split", "drop", "double", "widen", "shrink"]))
    changed = copy.deepcopy(boxes)
    if change == "split":  # still a tiling
        (lo, hi), rest = changed.pop(i)
        changed += [[[lo, (lo + hi) / 2], rest], [[(lo + hi) / 2, hi], rest]]
    elif change == "drop":
        changed.pop(i)
    elif change == "double":
        changed.append(changed[i])
    else:  # one edge moved out by a quarter, or the box halved
        lo, hi = changed[i][1]
        changed[i][1] = [lo, hi + 0.25] if change == "widen" else [lo, (lo + hi) / 2]
    assert (cover(copy.deepcopy(changed), region) is None) == _tiles(changed, region)
