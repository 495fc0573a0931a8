"""Stability analysis: closed forms, two independent tests, AD against finite differences,
and agreement with the nonlinear simulation."""

import json

import numpy as np
import pytest

from fracjoint.derive.layout import loop_params
from fracjoint.derive.stability import Cx, jw_power
from fracjoint.sim.analysis.agreement import agreement
from fracjoint.sim.analysis.region import d_decomposition
from fracjoint.sim.analysis.sensitivity import margin_functions, sensitivity
from fracjoint.sim.analysis.stability import (
    argument_principle,
    check,
    frequency_grid,
    frequency_response,
    linear_loop,
    margins,
    matignon,
    mimo_zeros,
    winding,
)
from fracjoint.sim.cli import main
from fracjoint.sim.core.scenario import load_scenario


def test_d_decomposition_closed_form():
    """G = 1/(s+1), C = Kp + Ki s^-0.5: the boundary is Kp = -1 - ω, Ki = √2 ω^1.5."""
    import casadi as ca

    w_sym, kp, ki = ca.SX.sym("w"), ca.SX.sym("kp"), ca.SX.sym("ki")
    s = Cx(ca.SX(0), w_sym)
    delta = s + 1 + kp + ki / jw_power(w_sym, 0.5)  # (s + 1)(1 + C G)
    f = ca.Function("delta", [w_sym, kp, ki], [delta.re, delta.im])

    def evaluate(w, x, y):
        re, im = f(w[None, :], x, y)
        return np.asarray(re).ravel() + 1j * np.asarray(im).ravel()

    w = np.logspace(-2, 2, 50)
    kp_b, ki_b = d_decomposition(evaluate, w)
    assert np.allclose(kp_b, -1 - w, rtol=1e-12)
    assert np.allclose(ki_b, np.sqrt(2) * w**1.5, rtol=1e-12)
    assert d_decomposition(lambda w, x, y: evaluate(w, x, y) * (1 + x), w) is None


def _random_commensurate(rng, m):
    orders = rng.integers(1, m + 1, size=2) / m
    kind = rng.choice(["fractional", "integer"])
    sets = [f'controller.kind="{kind}"', f"controller.lambda1={orders[0]}",
            f"controller.lambda2={orders[1]}",
            f"controller.Kp={rng.uniform(0.05, 0.8):.6f}",
            f"controller.Ki={rng.uniform(0.1, 2.0):.6f}",
            f"controller.K1={rng.uniform(0.5, 5.0):.6f}",
            *(f"controller.estimates.{p}={rng.uniform(0.2, 1.8):.6f}" for p in ("Jm", "Bm", "K"))]
    return load_scenario(overrides=sets)


def test_argument_principle_agrees_with_matignon(rng):
    seen = set()
    for trial in range(24):
        sc = _random_commensurate(rng, [2, 4, 5][trial % 3])
        loop = linear_loop(sc)
        mimo, joints = argument_principle(loop)
        assert abs(mimo.raw - mimo.unstable_roots) < 1e-6  # a clean integer winding
        mat = matignon(loop)
        assert mat["results"][0]["unstable_roots"] == mimo.unstable_roots, sc.controller
        per_joint = matignon(loop, mimo=False)["results"]
        assert [r["unstable_roots"] for r in per_joint] == [z.unstable_roots for z in joints]
        seen.add(mimo.stable)
    assert seen == {True, False}  # both verdicts were exercised


def test_delta_is_the_determinant_of_the_linearised_loop():
    """Δ(jω) from the Schur form equals det M(jω) built directly from the three equations."""
    sc = load_scenario()
    loop = linear_loop(sc)
    n, th = 2, loop.theta
    from fracjoint.derive.dynamics import derive_plant

    p, k = th[:23], th[23:40]
    lam1, lam2 = loop.lambdas
    blk = {b: p[1 + 2 * j:3 + 2 * j] for j, b in enumerate(
        ("l", "lc", "m", "I", "Jm", "Bm", "K", "km", "R", "L", "kb"))}
    Kp, Ki, K1, _, Jh, Bh, Kh, kmh = (k[2 * j:2 * j + 2] for j in range(8))
    plant = derive_plant(n)
    D = np.asarray(plant.mass(loop.pose, p))
    h = 1e-6
    G = np.column_stack([(np.asarray(plant.gravity(loop.pose + h * e, p)).ravel()
                          - np.asarray(plant.gravity(loop.pose - h * e, p)).ravel()) / (2 * h)
                         for e in np.eye(n)])
    for w in (0.3, 5.0, 80.0):
        s = 1j * w
        C = Kp + Ki * s**-lam2
        M = np.zeros((3 * n, 3 * n), complex)
        M[:n, :n] = D * s**2 + G + np.diag(blk["K"])
        M[:n, n:2 * n] = -np.diag(blk["K"])
        M[n:2 * n, :n] = -np.diag(blk["K"])
        M[n:2 * n, n:2 * n] = np.diag(blk["Jm"] * s**2 + blk["Bm"] * s + blk["K"])
        M[n:2 * n, 2 * n:] = -np.diag(blk["km"])
        M[2 * n:, :n] = np.diag(C * Kh * K1 * s**-lam1 / kmh)
        M[2 * n:, n:2 * n] = np.diag(blk["kb"] * s + C * (Jh * s**2 + Bh * s + Kh) / kmh)
        M[2 * n:, 2 * n:] = np.diag(blk["L"] * s + blk["R"] - C)
        want = np.linalg.det(M) * s ** (n * (lam1 + lam2))
        want /= (1 + w**2) ** (n * (5 + lam1 + lam2) / 2)  # Δ's positive scale on the axis
        got = frequency_response(loop, "delta", np.array([w]))[0]
        assert got == pytest.approx(want, rel=1e-9)


def test_sensitivities_match_central_differences():
    loop = linear_loop(load_scenario())
    names = loop_params(loop.n).names()
    marg = margins(loop)
    for j in range(loop.n):
        f = margin_functions(loop.n, j)
        u0 = np.log(marg[j]["crossover_rad_s"])
        value, jac = (np.asarray(v) for v in f(u0, loop.theta))
        checked = 0
        for i, name in enumerate(names):
            if loop.theta[i] == 0 or not np.any(jac[:, i]):
                continue
            h = 1e-4 * abs(loop.theta[i])  # truncation O(h²) ~ 1e-8; root noise / h small
            up, down = loop.theta.copy(), loop.theta.copy()
            up[i] += h
            down[i] -= h
            fd = (np.asarray(f(u0, up)[0]) - np.asarray(f(u0, down)[0])).ravel() / (2 * h)
            scale = np.abs(jac[:, i]).max()
            assert np.allclose(jac[:, i], fd, rtol=1e-5, atol=1e-5 * scale), name
            checked += 1
        assert checked >= 20
        assert value[0] == pytest.approx(marg[j]["crossover_rad_s"], rel=1e-10)


def test_boundary_distance_and_its_gradient():
    """Newton on Δ(jω) = 0 agrees with the bisection; its IFT gradient with differences."""
    import math

    from fracjoint.sim.analysis.sensitivity import boundary_function, refine_boundary
    from fracjoint.sim.analysis.stability import boundary_distance

    loop = linear_loop(load_scenario())
    names = loop_params(loop.n).names()
    i = names.index("k.Kp[0]")
    t = boundary_distance(loop, [i])
    exact = refine_boundary(loop, i, t)
    assert exact["t"] == pytest.approx(t, rel=1e-7, abs=1e-9)
    f = boundary_function(loop.n, i, crossing_at_zero=False)
    z0 = [math.log(exact["omega"]), exact["t"]]
    for name in ("lambda2", "p.km[0]", "k.Ki[0]", "p.m[1]"):
        j = names.index(name)
        h = 1e-4 * abs(loop.theta[j])
        up, down = loop.theta.copy(), loop.theta.copy()
        up[j] += h
        down[j] -= h
        fd = (float(f(z0, up)[0]) - float(f(z0, down)[0])) / (2 * h)
        assert exact["gradient"][j] == pytest.approx(fd, rel=1e-5), name


@pytest.mark.slow
def test_linear_prediction_agrees_with_simulation():
    """Six points well away from the boundary, on both sides of it, for both controllers."""
    rows = agreement(load_scenario(), [0.2, 0.6, 1.8])
    assert len(rows) == 6
    for r in rows:
        assert r["agree"], r
        pm = r["min_phase_margin_deg"]
        assert pm is None or abs(pm) > 3  # well away from the boundary
    for kind in ("fractional", "integer"):
        assert {r["predicted"] for r in rows if r["controller"] == kind} == {"stable", "unstable"}


def test_check_cli_json_and_assert(capsys):
    assert main(["stability", "check", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["stable"] is True and report["mimo"]["unstable_roots"] == 0
    assert [j["joint"] for j in report["decoupled"]] == [1, 2]
    assert report["decoupled"][0]["phase_margin_deg"] > 0
    assert report["matignon"]["m"] == 10 and report["matignon"]["stable"] is True
    assert report["paper_lemma"]["satisfied"] is False
    change = report["mimo"]["margins"]["voltage_gain_change_to_boundary"]
    assert change is not None and abs(change) < 1
    unstable = ["stability", "check", "--set", 'controller.kind="integer"', "--assert-stable"]
    assert main(unstable) == 1
    assert "UNSTABLE" in capsys.readouterr().out


def test_region_cli(tmp_path, capsys):
    out = tmp_path / "region"
    assert main(["stability", "region", "--x", "controller.Kp=0.02:0.6:12", "--y",
                 "controller.Ki=0.05:2.0:10", "--out", str(out), "--json", "--workers", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == 120 and 0 < summary["stable_fraction"] < 1
    assert summary["operating_point"] == [0.1, 0.5]
    grid = np.genfromtxt(out / "region.csv", delimiter=",", names=True)
    assert grid.size == 120
    # the grid agrees with single checks at two of its points
    stable = grid[grid["stable"] == 1][0]
    unstable = grid[grid["stable"] == 0][-1]
    for row in (stable, unstable):
        single = check(load_scenario(overrides=[f"controller.Kp={float(row['x'])!r}",
                                                f"controller.Ki={float(row['y'])!r}"]))
        assert bool(row["stable"]) == single["stable"]
    assert (out / "region.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "boundary_joint1.csv").exists()


def test_region_over_a_model_parameter(tmp_path):
    """Model parameters move the pose (nonlinearly): the exact per-point path is taken."""
    from fracjoint.sim.cli.syntax import parse_axis
    from fracjoint.sim.studies.region import region_study

    summary = region_study(load_scenario(), parse_axis("model.scale.l=1.0:1.2:3", "--x"),
                           parse_axis("model.scale.K=0.5:2.0:3", "--y"), tmp_path, workers=1)
    grid = np.genfromtxt(tmp_path / "region.csv", delimiter=",", names=True)
    for row in grid[[0, 4, 8]]:
        single = check(load_scenario(overrides=[f"model.scale.l={float(row['x'])!r}",
                                                f"model.scale.K={float(row['y'])!r}"]))
        assert bool(row["stable"]) == single["stable"]
    assert summary["operating_point"] == [1.0, 1.0]


@pytest.mark.slow
def test_sensitivity_report():
    report = sensitivity(load_scenario())
    assert report["stable"] and report["weakest_joint"] == 1
    top = report["ranked"][0]
    assert top["boundary_distance"] is not None
    # the distance found really is the boundary: just short of it stable, just past it not
    i = loop_params(2).names().index(top["parameter"])
    loop = linear_loop(load_scenario())
    from fracjoint.sim.analysis.stability import roots_after_scaling

    assert roots_after_scaling(loop, [i], 0.98 * top["boundary_distance"]) == 0
    assert roots_after_scaling(loop, [i], 1.02 * top["boundary_distance"]) > 0


def test_sensitivity_prints_no_solver_warnings():
    """A Newton refinement that leaves the domain falls back to the bisection value quietly
    (CasADi printed four NaN warnings before the table)."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", "stability", "sensitivity"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0
    assert "WARNING" not in run.stderr + run.stdout and "| parameter |" in run.stdout


@pytest.mark.parametrize(("args", "words"), [
    (["check", "--pose", "1,2,3"], "--pose: expected 2 finite joint angles"),
    (["check", "--set", "controller.Kp=-1"], "controller.Kp: expected"),
    (["region", "--x", "controller.Kq=0:1:3", "--y", "controller.Ki=0:1:3", "--out", "x"],
     "controller.Kq: expected KEY=LO:HI:N"),
    (["region", "--x", "controller.Kp=1:0:3", "--y", "controller.Ki=0:1:3", "--out", "x"],
     "LO < HI"),
    (["region", "--x", "controller.Kp=0:1:1", "--y", "controller.Ki=0:1:3", "--out", "x"],
     "N >= 2"),
    (["region", "--x", "controller.Kp=-1:1:3", "--y", "controller.Ki=0.1:1:3", "--out", "x"],
     "controller.Kp: expected"),
])
def test_bad_stability_arguments(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    assert main(["stability", *args]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_refined_winding_equals_a_dense_grid():
    """The winding's coarse first grid, refined where the phase turns, counts the zeros a
    dense grid counts, at designs spread around the stability boundary."""
    rng = np.random.default_rng(5)
    dense = frequency_grid(40000)
    for _ in range(24):
        g = np.exp(rng.normal(0, 0.6, 2))
        f = rng.uniform(0.2, 1.8)
        loop = linear_loop(load_scenario(None, [
            f"controller.Kp={0.1 * g[0]}", f"controller.Ki={0.5 * g[1]}",
            *(f"controller.estimates.{k}={f}" for k in ("Jm", "Bm", "K"))]))
        lam1, lam2 = loop.lambdas
        reference = round(float(winding(frequency_response(loop, "delta", dense),
                                        2 * (5 + lam1 + lam2))))
        assert mimo_zeros(loop).unstable_roots == reference
