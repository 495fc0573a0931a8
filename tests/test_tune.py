"""Robust design: the optimiser against a brute-force grid and finite differences, the
certificate against a constructed interior instability, and tuned scenario files."""

import json
import math
import sys

import casadi as ca
import numpy as np
import pytest

from fracjoint.sim.analysis import tune as T
from fracjoint.sim.analysis.certify import certify
from fracjoint.sim.analysis.margins import Floors
from fracjoint.sim.analysis.stability import argument_principle, linear_loop
from fracjoint.sim.analysis.uncertainty import make_box, trajectory_poses
from fracjoint.sim.cli import main
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate
from fracjoint.sim.studies.tune_report import answer

pytestmark = pytest.mark.needs_cc
SHORT = ["simulation.T=1.0", "trajectory.period=1.0"]
BOX = ["controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K=0.8:1.2"]


@pytest.fixture(scope="module")
def small():
    """Integer controller, Kp of both joints free, a short run over a narrow set."""
    sc = load_scenario(overrides=[*SHORT, "controller.Kp=0.2", "controller.Ki=0.5",
                                  "controller.K1=0.5"])
    box = make_box(BOX, "test", sc)
    return T.build_problem(sc, "integer", ("Kp",), box, trajectory_poses(sc, 2),
                           Floors(disk=0.25))


def test_optimum_matches_a_brute_force_grid(small):
    """No feasible point of a 25 x 25 grid beats the optimum, and the best feasible grid point
    lies within one grid step of it (feasible: stable, coupled margins above the floors)."""
    sol = T.solve(small, small.design.encode(small.base))
    assert sol.check.stable and small.meets(sol.check)
    axis = np.linspace(math.log(0.02), math.log(2.0), 25)
    grid = [np.array([a, b]) for a in axis for b in axis]
    values = np.array([small.worst(z) for z in grid])
    order = np.argsort(values)

    def feasible(z):
        return small.meets(T.coupled_check(small, z))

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


def test_linearised_slack_predicts_the_exact_one(small):
    """The round's linear model of a loop's slack above the floors agrees with the exact slack
    a small step away (and the slack depends on the free gains)."""
    z = small.design.encode(small.base)
    check = T.coupled_check(small, z)
    slack, grad = T._linearised_slacks(small, z, check)[0]
    assert np.any(np.abs(grad) > 1e-3)
    step = 0.01 * grad / np.linalg.norm(grad)
    moved = T.coupled_check(small, z + step)
    pairs = [(i, j) for i in range(len(small.stability_points)) for j in range(len(small.poses))]
    k = min(range(len(pairs)), key=lambda i: abs(check.slacks[i] - slack))
    assert moved.slacks[k] == pytest.approx(slack + grad @ step, abs=2e-3 * abs(slack) + 1e-4)


def test_slack_gradients_at_the_upper_order_bound(small):
    """At λ1 = λ2 = 1 (the integer law, the orders' upper bound) the slack's differences go
    backwards instead of leaving the orders' range."""
    frac = T.build_problem(small.base, "fractional", ("Kp", "lambda1", "lambda2"), small.box,
                           small.poses, Floors(disk=0.05))
    z = np.r_[small.design.encode(small.base), 1.0, 1.0]
    terms = T._linearised_slacks(frac, z, T.coupled_check(frac, z), active=math.inf)
    assert terms and all(np.all(np.isfinite(g)) for _, g in terms)
    assert any(abs(g[-1]) > 0 for _, g in terms)  # the slack depends on λ2


def test_fractional_family_contains_the_integer_law(small):
    """At λ1 = λ2 = 1 the fractional rollout's objective is the integer one's (its band-limited
    Oustaloup integrator aside), so starting there the tuner cannot end worse."""
    sc = small.base
    frac = T.build_problem(sc, "fractional", ("Kp", "lambda1", "lambda2"), small.box,
                           small.poses, Floors())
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
    # stable everywhere, but a floor above its margins is not certified, and says where
    floor = 1.5 * robust.margins["disk"]
    strict = certify(sc.updated({"controller.Kp": 0.12}), box, 4, points=8,
                     floors=Floors(disk=floor), workers=1)
    assert strict.stable and not strict.certified
    miss = strict.shortfalls[0]
    assert miss["margin"] == "disk" and miss["value"] == pytest.approx(robust.margins["disk"])
    assert set(miss) >= {"floor", "box", "pose"}


def test_certificate_carries_the_floors_between_grid_poses():
    """Kp = 0.12: the worst disk margin at the poses of t = 0, 2.5, 5, 7.5 s is 0.105, but
    between the first two it dips to 0.096 (a 16-pose scan). A floor of 0.1 holds at every
    grid point and not between them: not certified, and the report says so; 0.09 holds."""
    sc = load_scenario(overrides=["controller.Kp=0.12"])
    box = make_box(["controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
                    "=0.2:0.21"], "test", sc)
    dip = certify(sc, box, 4, points=8, floors=Floors(disk=0.1), workers=1)
    assert dip.stable and dip.margins["disk"] > 0.1 and not dip.certified
    assert [s["margin"] for s in dip.shortfalls] == ["between grid points"]
    assert certify(sc, box, 4, points=8, floors=Floors(disk=0.09), workers=1).certified


@pytest.mark.parametrize(("args", "words"), [
    (["--box", "controller.Kp=1:0.5"], "controller.Kp: expected LO:HI with finite LO < HI"),
    (["--box", "controller.Kq=1:2"], "controller.Kq: expected KEY=LO:HI"),
    (["--box", "controller.estimates.Jm=-1:2"], "controller.estimates.Jm: expected"),
    (["--free", "Kp,v_max"], "v_max: expected a gain or an order"),
    (["--phase-margin", "95"], "robust.phase_margin: expected"),
    (["--disk-margin", "-0.1"], "robust.disk_margin: expected"),
    (["--poses", "0"], "robust.poses: expected"),
    (["--starts", "-1"], "--starts: expected"),
    (["--rigorous", "--front"], "--rigorous: expected a single design"),
    (["--rigorous", "--set", 'trajectory.kind="joint"'], "trajectory: expected a circle"),
])
def test_bad_requests_exit_2_naming_the_key(tmp_path, capsys, args, words):
    assert main(["tune", *args, "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "t").exists()


def test_many_ranges_are_sampled_at_a_balanced_two_level_design():
    sc = load_scenario()
    small = make_box([*BOX, "model.scale.m=0.5:2"], "test", sc)
    assert sorted(small.corners()) == [(0.8, 0.5), (0.8, 2.0), (1.2, 0.5), (1.2, 2.0)]
    keys = ["Jm", "Bm", "K", "km"]
    texts = [f"controller.estimates.{k}=0.5:1.5" for k in keys] + [
        f"model.scale.{k}=0.9:1.1" for k in ("R", "L", "kb")]
    box = make_box(texts, "test", sc)
    corners = np.array(box.corners())
    assert corners.shape == (17, 7)  # of 2^7 = 128
    lo, hi = np.array([r.lo for r in box.ranges]), np.array([r.hi for r in box.ranges])
    signs = np.where(corners == hi, 1, np.where(corners == lo, -1, 0))
    assert np.all(signs != 0)  # corners only
    assert any((s == 1).all() for s in signs) and any((s == -1).all() for s in signs)
    rest = signs[[not (abs(s.sum()) == 7 and s[0] == -1) for s in signs]]  # all but all-low
    assert np.all(rest.sum(axis=0) == 0)  # each range at each end equally often
    for i in range(7):  # every pair of ranges meets its four corners equally often
        for j in range(i + 1, 7):
            pairs = {(a, b): 0 for a in (-1, 1) for b in (-1, 1)}
            for a, b in rest[:, [i, j]]:
                pairs[(a, b)] += 1
            assert set(pairs.values()) == {4}


@pytest.mark.parametrize(("f", "i", "words"), [
    (0.5, 1.0, "Yes: 50% lower"), (0.97, 1.0, "Only slightly: 3.0% lower"),
    (1.005, 1.0, "No, not measurably (within 1%)"), (1.05, 1.0, "No: 5.0% higher"),
    (0.5, math.inf, "Not comparable: the tuned integer diverged"),
])
def test_the_answer_says_which_way_the_difference_goes(f, i, words):
    gains = {"lambda1": 0.5, "lambda2": 0.8}
    report = {"controllers": {"fractional": {"worst_e_max": f, "gains": gains},
                              "integer": {"worst_e_max": i, "gains": gains}},
              "paper": {"fractional": {"worst_e_max": 2.0}, "integer": {"worst_e_max": 3.0}}}
    assert words in answer(report)


def test_rigorous_without_python_flint_exits_3_before_tuning(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "flint", None)
    assert main(["tune", "--rigorous", "--out", str(tmp_path / "t")]) == 3
    assert "pip install 'fracjoint[prove]'" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


@pytest.mark.slow
def test_tune_writes_scenarios_that_reproduce_its_metrics(tmp_path, capsys):
    out = tmp_path / "t"
    code = main(["tune", "--controller", "integer", "--set", "simulation.T=2.0", "--set",
                 "trajectory.period=2.0", "--box", BOX[0], "--poses", "3", "--points", "30",
                 "--starts", "0", "--set", "controller.Kp=0.2", "--disk-margin", "1.9",
                 "--out", str(out), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 1  # no design reaches a disk margin of 1.9: not certified
    assert not report["controllers"]["integer"]["certificate"]["certified"]
    assert "integer is NOT certified" in (out / "report.md").read_text()
    entry = report["controllers"]["integer"]
    assert set(entry) >= {"gains", "certificate", "simulation", "worst_e_max", "scenario_file"}
    assert set(entry["certificate"]) >= {"certified", "stable", "points", "min_disk",
                                         "min_delay_s", "worst_point"}
    assert set(report["floors"]) == {"disk", "delay_s", "gain", "phase_deg"}
    assert report["analysis"] == {"digital": True, "delay_steps": 1, "dt": 1e-3}
    assert (out / "report.md").is_file() and (out / "tune.json").is_file()
    tuned = load_scenario(out / entry["scenario_file"])
    row = entry["simulation"][0]
    key = next(iter(row["point"]))
    run = simulate(tuned.updated({k: row["point"][key] for k in key.split("+")}), "compiled",
                   progress=False)
    assert run.metrics["e_max"] == pytest.approx(row["e_max"], rel=1e-12)
    assert run.metrics["e_rms"] == pytest.approx(row["e_rms"], rel=1e-12)
    assert main(["stability", "check", "--scenario", str(out / entry["scenario_file"])]) in (0, 1)


@pytest.mark.slow
def test_front_writes_each_floor_and_stops_above_what_certifies(tmp_path):
    """The front on a small problem: a point per floor with its certified verdict and
    scenario, continued upwards until no controller certifies; front.json and front.png."""
    from fracjoint.sim.studies.robust import front

    sc = load_scenario(overrides=[*SHORT, "controller.Kp=0.2", "controller.Ki=0.5",
                                  "controller.K1=0.5", "simulation.delay_steps=1"])
    box = make_box(BOX, "test", sc)
    out = tmp_path / "front"
    report = front(sc, box, trajectory_poses(sc, 2), Floors(), out, ("integer",), ("Kp",),
                   random_starts=0, points=16, series=(0.1,), step=0.9)
    rows = report["controllers"]["integer"]
    assert [r["floor"] for r in rows] == report["floors"] and report["complete"]
    assert rows[0]["certified"] and rows[0]["min_disk"] >= 0.1
    assert not rows[-1]["certified"]  # it went on up to a floor it cannot certify
    assert all(r["min_disk"] >= r["floor"] for r in rows if r["certified"])
    saved = json.loads((out / "front.json").read_text())
    assert saved["controllers"]["integer"] == rows and (out / "front.png").is_file()
    # the max-min design from the highest certified point: at least as robust, certified
    top = saved["max_disk"]["integer"]
    assert top["certified"] and top["floor"] >= rows[0]["floor"]
    assert top["min_disk"] >= rows[0]["min_disk"] and top["min_disk"] >= top["floor"]
    assert load_scenario(out / top["scenario_file"]).controller.kind == "integer"
    tuned = load_scenario(out / rows[0]["scenario_file"])
    assert tuned.controller.kind == "integer"
