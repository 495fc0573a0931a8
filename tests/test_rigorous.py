"""The rigorous certificate: ball evaluation of the CasADi graph, the proof, its checker."""

from __future__ import annotations

import ast
import copy
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from fracjoint.derive import layout
from fracjoint.derive.stability import delta_coefficients, loop_functions
from fracjoint.sim.analysis.stability import linear_loop, mimo_zeros
from fracjoint.sim.cli.main import main
from fracjoint.sim.core.scenario import load_scenario

flint = pytest.importorskip("flint", reason="needs the [prove] extra")

from fracjoint.prove import check as checker  # noqa: E402  (python-flint first)
from fracjoint.sim.analysis import rigorous  # noqa: E402
from fracjoint.sim.analysis.balls import evaluate, program  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FACTOR = "controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
POSE = "0.4,1.2"


@pytest.fixture
def double_precision():
    """Balls at 53 bits: a tighter ball (the prover sets 80) need not hold CasADi's rounded
    double, so the test must not depend on which test ran before it in the process."""
    before, flint.ctx.prec = flint.ctx.prec, 53
    yield
    flint.ctx.prec = before


def test_the_ball_evaluator_contains_casadi_at_random_points(double_precision):
    loop = linear_loop(load_scenario(None))
    arb = flint.arb
    rng = np.random.default_rng(1)
    for f in (loop_functions(loop.structure)["delta"], delta_coefficients(loop.structure)[0]):
        prog = program(f)
        for _ in range(5):
            theta = loop.theta * (1 + 0.2 * rng.standard_normal(loop.theta.size))
            args = [theta] if f.n_in() == 1 else [np.array([10 ** rng.uniform(-3, 4)]), theta]
            balls = evaluate(prog, [[arb(float(v)) for v in a] for a in args], arb)
            got = f(*args)
            floats = [np.asarray(v).ravel() for v in (got if isinstance(got, tuple | list)
                                                      else [got])]
            for ball, value in zip((b for out in balls for b in out),
                                   np.concatenate(floats), strict=True):
                assert ball.contains(float(value)), (f.name(), ball, value)
                assert float(ball.rad()) <= 1e-9 * abs(float(value)) + 1e-300
        # over a box of inputs: the float value at any interior point lies in the ball
        theta = loop.theta
        box = [arb(float(v)).union(arb(float(v) * 1.01)) for v in theta]
        w = [arb(2.0).union(arb(2.5))]
        balls = evaluate(prog, [box] if f.n_in() == 1 else [w, box], arb)
        inner = theta * 1.005
        got = f(inner) if f.n_in() == 1 else f(2.2, inner)
        got = got if isinstance(got, tuple | list) else [got]
        for ball, value in zip((b for out in balls for b in out),
                               np.concatenate([np.asarray(v).ravel() for v in got]),
                               strict=True):
            assert ball.contains(float(value))


def test_the_coefficients_are_delta_times_the_motor_polynomials():
    loop = linear_loop(load_scenario(None))
    f, exponents = delta_coefficients(loop.structure)
    c = np.asarray(f(loop.theta)).ravel()
    lam1, lam2 = loop.lambdas
    p = loop.parts["p"]
    n, d = loop.n, loop.n * (5 + lam1 + lam2)
    blk = layout.loop_params(loop.structure).block("p").inner.split(p)
    for w in (1e-3, 0.7, 30.0, 1e4):
        s = 1j * w
        poly = sum(ck * s**a * (s**lam1) ** b * (s**lam2) ** e
                   for ck, (a, b, e) in zip(c, exponents, strict=True))
        re, im = loop_functions(loop.structure)["delta"](w, loop.theta)
        motors = np.prod([blk["Jm"][j] * s * s + blk["Bm"][j] * s + blk["K"][j]
                          for j in range(n)])
        assert poly / ((float(re) + 1j * float(im)) * (1 + w * w) ** (d / 2) * motors) == \
            pytest.approx(1, abs=1e-9)


@pytest.fixture(scope="module")
def proved(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prove")
    assert main(["certify", "--rigorous", "--pose", POSE, "--box", f"{FACTOR}=0.19:0.21",
                 "--out", str(out)]) == 0
    return out / "certificate.json"


def test_a_stable_loop_is_proved_and_the_checker_accepts_it(proved, capsys):
    cert = json.loads(proved.read_text())
    assert cert["proved"] and cert["cells"]
    assert {c["kind"] for c in cert["cells"]} == {"low", "mid", "high"}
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


def test_a_changed_parameter_is_rejected(proved, tmp_path):
    scenario = load_scenario(None)
    changed = linear_loop(scenario.updated({"controller.Kp": 0.11})).theta != \
        linear_loop(scenario).theta
    index = int(np.flatnonzero(changed)[0])  # Kp of joint 1 in θ

    def kp(cert):
        cert["theta"][index] *= 1.1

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


def test_a_disk_margin_floor_is_proved_below_the_margin_and_refused_above(tmp_path, capsys):
    # the sampled coupled disk margin at this pose is 0.10 (channel 1) and 0.105 all at once
    assert main(["certify", "--rigorous", "--pose", POSE, "--disk-margin", "0.05",
                 "--out", str(tmp_path / "low")]) == 0
    path = tmp_path / "low" / "certificate.json"
    assert checker.main([str(path)]) == 0
    cert = json.loads(path.read_text())
    cert["disk"] = 0.3  # a claimed floor the cells do not bear
    assert any("disk-margin" in e for e in checker.check(cert))
    capsys.readouterr()
    assert main(["certify", "--rigorous", "--pose", POSE, "--disk-margin", "0.3",
                 "--out", str(tmp_path / "high")]) == 1
    assert "failing cell" in capsys.readouterr().out


def test_without_python_flint_rigorous_exits_3_with_the_install_command(monkeypatch, capsys,
                                                                        tmp_path):
    monkeypatch.setitem(sys.modules, "flint", None)
    assert main(["certify", "--rigorous", "--pose", POSE, "--out", str(tmp_path)]) == 3
    assert "pip install 'fracjoint[prove]'" in capsys.readouterr().err


def test_the_checker_is_small_and_imports_nothing_of_fracjoint():
    path = ROOT / "sim" / "prove" / "check.py"
    assert len(path.read_text().splitlines()) <= 300
    tree = ast.parse(path.read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert names and not any(name.startswith(("fracjoint", ".")) or not name
                             for name in names), names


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
                 "--rigorous", "--out", str(out), "--json"])
    entry = json.loads(capsys.readouterr().out)["controllers"]["fractional"]
    assert code == 0 and entry["certificate"]["certified"]
    assert entry["rigorous"]["stable"] and entry["rigorous"]["proved"]
    cert = json.loads((out / "rigorous_fractional" / "certificate.json").read_text())
    assert cert["claim"]["pose"] == "the whole trajectory"
    assert checker.main([str(out / "rigorous_fractional" / "certificate.json")]) == 0
    assert "rigorous certificate:** the continuous frozen-pose loop is proved stable" in (
        out / "report.md").read_text()
