"""Robust design: the optimiser against a brute-force grid and finite differences, the
certificate against a constructed interior instability, and tuned scenario files."""

import json
import math

import casadi as ca
import numpy as np
import pytest

from fracjoint.sim.analysis import tune as T
from fracjoint.sim.analysis.certify import certify
from fracjoint.sim.analysis.sensitivity import crossover_margin
from fracjoint.sim.analysis.stability import argument_principle, linear_loop
from fracjoint.sim.analysis.uncertainty import make_box, trajectory_poses
from fracjoint.sim.cli import main
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

pytestmark = pytest.mark.needs_cc
SHORT = ["simulation.T=1.0", "trajectory.period=1.0"]
BOX = ["controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K=0.8:1.2"]


@pytest.fixture(scope="module")
def small():
    """Integer controller, Kp of both joints free, a short run over a narrow set."""
    sc = load_scenario(overrides=[*SHORT, "controller.Kp=0.2", "controller.Ki=0.5",
                                  "controller.K1=0.5"])
    box = make_box(BOX, "test", sc)
    return T.build_problem(sc, "integer", ("Kp",), box, trajectory_poses(sc, 2), 15.0)


def test_optimum_matches_a_brute_force_grid(small):
    """No feasible point of a 25 x 25 grid beats the optimum, and the best feasible grid point
    lies within one grid step of it (feasible: MIMO-stable, margins above the floor)."""
    sol = T.solve(small, small.design.encode(small.base))
    assert sol.mimo_stable
    axis = np.linspace(math.log(0.02), math.log(2.0), 25)
    grid = [np.array([a, b]) for a in axis for b in axis]
    values = np.array([small.worst(z) for z in grid])
    order = np.argsort(values)

    def feasible(z):
        pm, mimo = T.min_margin_and_mimo(small, z)
        return mimo and (pm is None or pm >= small.phase_margin)

    better = [i for i in order[:12] if values[i] < sol.worst_J * (1 - 1e-6)]
    assert not any(feasible(grid[i]) for i in better)
    best = next(grid[i] for i in order if feasible(grid[i]))
    assert small.worst(best) >= sol.worst_J * (1 - 1e-6)
    assert np.all(np.abs(sol.z - best) <= axis[1] - axis[0])


def test_objective_gradient_matches_central_differences(small, rng):
    z = small.design.encode(small.base) + rng.normal(0, 0.1, small.design.size)
    data = small.samples[0].data
    zz = ca.MX.sym("z", small.design.size)
    jac = ca.Function("dJ", [zz], [ca.jacobian(small.objective.function(zz, data), zz)])
    ad = np.asarray(jac(z)).ravel()
    h = 1e-6
    fd = [(float(small.objective.function(z + h * e, data))
           - float(small.objective.function(z - h * e, data))) / (2 * h)
          for e in np.eye(z.size)]
    assert np.allclose(ad, fd, rtol=1e-5, atol=1e-9)


def test_margin_constraint_gradient_matches_central_differences(small):
    z = small.design.encode(small.base)
    zz = ca.MX.sym("z", small.design.size)
    theta_sym, u0s = next(T._margin_terms(small, zz, z))
    j = next(i for i, u in enumerate(u0s) if u is not None)
    pm = ca.Function("pm", [zz], [crossover_margin(2, j)(math.log(u0s[j]), theta_sym)[1]])
    grad = ca.Function("g", [zz], [ca.jacobian(pm(zz), zz)])
    ad = np.asarray(grad(z)).ravel()
    h = 1e-6
    fd = [(float(pm(z + h * e)) - float(pm(z - h * e))) / (2 * h) for e in np.eye(z.size)]
    assert np.allclose(ad, fd, rtol=1e-5, atol=1e-7)
    assert np.any(np.abs(ad) > 1e-3)  # the margin does depend on the free gains


def test_fractional_family_contains_the_integer_law(small):
    """At λ1 = λ2 = 1 the fractional rollout's objective is the integer one's (its band-limited
    Oustaloup integrator aside), so starting there the tuner cannot end worse."""
    sc = small.base
    frac = T.build_problem(sc, "fractional", ("Kp", "lambda1", "lambda2"), small.box,
                           small.poses, 0.0)
    zi = small.design.encode(sc)
    zf = np.r_[zi, 1.0, 1.0]
    assert frac.worst(zf) == pytest.approx(small.worst(zi), rel=2e-2)
    sol = T.solve(frac, zf, "integer law")
    assert sol.worst_J <= frac.worst(zf)


def test_certificate_rejects_an_instability_between_grid_poses():
    """Kp = 0.0912: stable at the poses of t = 0, 2.5, 5 and 7.5 s but not between the
    first two (a pose-dependent boundary); every grid point passes, the segments do not."""
    sc = load_scenario(overrides=["controller.Kp=0.0912"])
    box = make_box(["controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
                    "=0.2:0.21"], "test", sc)
    poses = trajectory_poses(sc, 4)
    assert all(argument_principle(linear_loop(sc, q))[0].stable for q in poses)
    assert not argument_principle(linear_loop(sc, trajectory_poses(sc, 32)[5]))[0].stable
    cert = certify(sc, box, 4, points=8, workers=1)
    assert cert.points == 8
    assert not cert.stable
    assert cert.failures and all(f["kind"] == "segment" for f in cert.failures)
    robust = certify(sc.updated({"controller.Kp": 0.12}), box, 4, points=8, workers=1)
    assert robust.stable and robust.segments == 8 + 4  # two grid lines, four pose steps each


@pytest.mark.parametrize(("args", "words"), [
    (["--box", "controller.Kp=1:0.5"], "controller.Kp: expected LO:HI with finite LO < HI"),
    (["--box", "controller.Kq=1:2"], "controller.Kq: expected KEY=LO:HI"),
    (["--box", "controller.estimates.Jm=-1:2"], "controller.estimates.Jm: expected"),
    (["--free", "Kp,v_max"], "v_max: expected a gain or an order"),
    (["--phase-margin", "95"], "robust.phase_margin: expected"),
])
def test_bad_requests_exit_2_naming_the_key(tmp_path, capsys, args, words):
    assert main(["tune", *args, "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "t").exists()


@pytest.mark.slow
def test_tune_writes_scenarios_that_reproduce_its_metrics(tmp_path, capsys):
    out = tmp_path / "t"
    code = main(["tune", "--controller", "integer", "--set", "simulation.T=2.0", "--set",
                 "trajectory.period=2.0", "--box", BOX[0], "--poses", "3", "--points", "30",
                 "--starts", "0", "--set", "controller.Kp=0.2", "--out", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code in (0, 1)
    entry = report["controllers"]["integer"]
    assert set(entry) >= {"gains", "certificate", "simulation", "worst_e_max", "scenario_file"}
    assert set(entry["certificate"]) >= {"stable", "points", "min_phase_margin_deg",
                                         "min_mimo_margin", "worst_point"}
    assert (out / "report.md").is_file() and (out / "tune.json").is_file()
    tuned = load_scenario(out / entry["scenario_file"])
    row = entry["simulation"][0]
    key = next(iter(row["point"]))
    run = simulate(tuned.updated({k: row["point"][key] for k in key.split("+")}), "compiled",
                   progress=False)
    assert run.metrics["e_max"] == pytest.approx(row["e_max"], rel=1e-12)
    assert run.metrics["e_rms"] == pytest.approx(row["e_rms"], rel=1e-12)
    assert main(["stability", "check", "--scenario", str(out / entry["scenario_file"])]) in (0, 1)
