"""Scenario validation (every rule has a malformed file) and the simulate CLI contract."""

import json
from pathlib import Path

import numpy as np
import pytest

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError
from fracjoint.sim.cli import main
from fracjoint.sim.cli.syntax import parse_sweep
from fracjoint.sim.core.closed_loop import controller_parameters
from fracjoint.sim.core.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

# (id, scenario text, key named in the message, words of the expectation)
CASES = [
    ("unknown-section", "[plant]\nx = 1", "plant", "scenario section"),
    ("unknown-key", "[controller]\ngain = 1", "controller.gain", "known key"),
    ("unknown-estimate", "[controller.estimates]\nR = 1.0", "controller.estimates.R",
     "known key"),
    ("section-not-table", "controller = 3", "controller", "a table"),
    ("estimates-not-table", "[controller]\nestimates = 2", "controller.estimates", "a table"),
    ("model-missing", '[model]\nfile = "nope.toml"', "model.file", "existing model file"),
    ("model-type", "[model]\nfile = 3", "model.file", "model file path"),
    ("bad-model-file", '[model]\nfile = "bad_model.toml"', "links.m[0]", "positive"),
    ("scale-negative", "[model.scale]\nK = -1.0", "model.scale.K", "positive factor"),
    ("scale-unknown", "[model.scale]\nv_max = 2.0", "model.scale.v_max", "known key"),
    ("scale-lc-beyond-l", "[model.scale]\nlc = 2.5", "links.lc[0]", "after [model.scale]"),
    ("trajectory-kind", '[trajectory]\nkind = "square"', "trajectory.kind", "'circle'"),
    ("center-length", "[trajectory]\ncenter = [0.8]", "trajectory.center", "list of 2"),
    ("radius-zero", "[trajectory]\nradius = 0.0", "trajectory.radius", "positive"),
    ("period-type", '[trajectory]\nperiod = "10"', "trajectory.period", "positive"),
    ("elbow", "[trajectory]\nelbow = 0", "trajectory.elbow", "one of 1, -1"),
    ("unreachable", "[trajectory]\ncenter = [1.5, 0.5]", "trajectory", "workspace"),
    ("kind", '[controller]\nkind = "pid"', "controller.kind", "'fractional', 'integer'"),
    ("Kp-negative", "[controller]\nKp = -0.1", "controller.Kp", "positive"),
    ("Ki-bool", "[controller]\nKi = true", "controller.Ki", "positive"),
    ("K1-length", "[controller]\nK1 = [1.0, 2.0, 3.0]", "controller.K1", "list of 2"),
    ("lambda-zero", "[controller]\nlambda1 = 0.0", "controller.lambda1", "(0, 1]"),
    ("lambda-large", "[controller]\nlambda2 = 1.5", "controller.lambda2", "(0, 1]"),
    ("lambda-one-rational", '[controller]\nlambda2 = 1.0\n[operator]\nmethod = "matsuda"',
     "controller.lambda2", "below 1"),
    ("v_max-zero", "[controller]\nv_max = 0.0", "controller.v_max", "positive"),
    ("v_max-nan", "[controller]\nv_max = nan", "controller.v_max", "finite"),
    ("accel", '[controller]\naccel = "measured"', "controller.accel", "'exact', 'filtered'"),
    ("accel-tau", "[controller]\naccel_tau = -1.0", "controller.accel_tau", "positive"),
    ("accel-tau-short", '[controller]\naccel = "filtered"\naccel_tau = 1e-5',
     "controller.accel_tau", "at least one step"),
    ("estimate-zero", "[controller.estimates]\nJm = 0.0", "controller.estimates.Jm", "positive"),
    ("method", '[operator]\nmethod = "tustin"', "operator.method", "'gl'"),
    ("memory", "[operator]\nmemory = 0.0", "operator.memory", "positive"),
    ("memory-short", '[operator]\nmethod = "gl-short"\nmemory = 1e-4', "operator.memory",
     "two steps"),
    ("band-order", "[operator]\nband = [10.0, 1.0]", "operator.band", "0 < LO < HI"),
    ("band-length", "[operator]\nband = [1.0]", "operator.band", "0 < LO < HI"),
    ("order-zero", "[operator]\norder = 0", "operator.order", "N >= 1"),
    ("order-float", "[operator]\norder = 2.5", "operator.order", "integer"),
    ("discretization", '[operator]\ndiscretization = "euler"', "operator.discretization",
     "'tustin', 'zoh'"),
    ("T-zero", "[simulation]\nT = 0.0", "simulation.T", "positive"),
    ("dt-inf", "[simulation]\ndt = inf", "simulation.dt", "finite"),
    ("T-below-dt", "[simulation]\nT = 1e-4", "simulation.T", "at least one step"),
    ("syntax", "[simulation\nT = 1", "(syntax)", "valid TOML"),
]


@pytest.mark.parametrize(("text", "key", "expected"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_malformed_scenario(tmp_path, capsys, text, key, expected):
    from fracjoint.derive import packaged_model_path

    bad_model = packaged_model_path().read_text().replace("m  = [0.5, 0.5]", "m  = [-1, 0.5]")
    (tmp_path / "bad_model.toml").write_text(bad_model)
    path = tmp_path / "scenario.toml"
    path.write_text(text + "\n")
    out = tmp_path / "out"
    assert main(["simulate", "--scenario", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{key}: expected" in err and expected in err, err
    assert ".toml" in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(("setting", "key", "expected"), [
    ("controller.Kq=1", "controller.Kq", "a scenario key"),
    ("controller.Kp=-1", "controller.Kp", "positive"),
    ("noequals", "noequals", "KEY=VALUE"),
])
def test_bad_set_override(capsys, setting, key, expected):
    assert main(["simulate", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert f"{key}: expected" in err and expected in err


def test_simulate_json_and_files(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["simulate", "--set", "simulation.T=0.5", "--set", 'operator.method="oustaloup"',
               "--out", str(out), "--json"])
    assert rc == 0
    m = json.loads(capsys.readouterr().out)
    for key in ("diverged", "t_end", "steps", "e_rms", "e_max", "e_final", "task_max", "u_max",
                "ie_max", "backend", "wall_s"):
        assert key in m
    assert m["steps"] == 500 and m["t_end"] == pytest.approx(0.5) and m["backend"] == "casadi"
    data = np.load(out / "result.npz")
    e = np.linalg.norm(data["e"], axis=1)
    assert m["e_max"] == pytest.approx(e.max()) and m["e_final"] == pytest.approx(e[-1])
    assert m["e_rms"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m["u_max"] == pytest.approx(np.abs(data["u"]).max())
    assert json.loads((out / "metrics.json").read_text())["e_max"] == m["e_max"]
    header = (out / "result.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["t", "q_1", "q_2"] and "task_x" in header and "target_y" in header


def test_model_scale_changes_the_simulated_plant():
    base = load_scenario()
    scaled = load_scenario(overrides=["model.scale.K=0.5", "model.scale.m=2.0"])
    assert np.allclose(scaled.model.K, 0.5 * np.asarray(base.model.K))
    assert np.allclose(scaled.model.m, 2.0 * np.asarray(base.model.m))
    assert scaled.model.Jm == base.model.Jm
    # the controller's estimates are factors on the plant that is simulated
    for key, factor in base.controller.estimates.items():
        assert np.array_equal(scaled.controller.estimates[key], factor)


def test_estimates_per_joint_set_the_controllers_values_joint_by_joint():
    sc = load_scenario(overrides=["controller.estimates.K=[0.5, 2.0]"])
    k = layout.controller_params(sc.model.n).split(controller_parameters(sc))
    assert np.allclose(k["K_hat"], [0.5 * sc.model.K[0], 2.0 * sc.model.K[1]])
    with pytest.raises(InputError, match=r"controller\.estimates\.K.*list of 2"):
        load_scenario(overrides=["controller.estimates.K=[0.5, 2.0, 1.0]"])


def test_on_plant_keeps_the_controllers_values_on_another_robot(tmp_path, monkeypatch):
    design = load_scenario(overrides=["model.scale.K=0.5", "controller.estimates.Jm=[0.5, 2]"])
    text = (ROOT / "derive" / "models" / "two_link_paper.toml").read_text()
    robot = tmp_path / "robot.toml"
    robot.write_text(text.replace("K     = [1000.0, 1000.0]", "K     = [800.0, 1250.0]"))
    moved = design.on_plant(robot)
    monkeypatch.chdir(tmp_path)
    assert list(design.on_plant("robot.toml").model.K) == [800.0, 1250.0]  # relative: to cwd
    assert list(moved.model.K) == [800.0, 1250.0]  # the robot, unscaled
    hat = [layout.controller_params(2).split(controller_parameters(sc)) for sc in (design, moved)]
    for key in ("Jm_hat", "Bm_hat", "K_hat", "km_hat", "Kp", "Ki", "K1"):
        assert np.allclose(hat[1][key], hat[0][key], rtol=1e-14), key
    assert np.allclose(hat[1]["K_hat"], 0.2 * 0.5 * 1000.0)  # the paper's 0.2 x the scaled K


def test_bare_string_override():
    sc = load_scenario(overrides=["operator.method=gl-short", "controller.kind=integer"])
    assert sc.operator.method == "gl-short" and sc.controller.kind == "integer"


def test_diverged_run_exit_codes(capsys):
    args = ["simulate", "--set", "simulation.T=1.0", "--set", "controller.Kp=5.0", "--set",
            "controller.v_max=1e12", "--set", "controller.kind=integer", "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["diverged"] is True
    assert main([*args, "--assert-stable"]) == 1


def test_sweep_rows(tmp_path, capsys):
    rc = main(["simulate", "--set", "simulation.T=0.3", "--set", 'operator.method="oustaloup"',
               "--sweep", "controller.estimates.Jm=0.2:1.8:3", "--sweep",
               "controller.kind=fractional,integer", "--out", str(tmp_path), "--json",
               "--workers", "2"])
    assert rc == 0
    runs = json.loads(capsys.readouterr().out)["runs"]
    assert len(runs) == 6
    assert [r["controller.estimates.Jm"] for r in runs[::2]] == pytest.approx([0.2, 1.0, 1.8])
    assert {r["controller.kind"] for r in runs} == {"fractional", "integer"}
    rows = np.genfromtxt(tmp_path / "sweep.csv", delimiter=",", names=True)
    assert rows.size == 6 and "e_max" in rows.dtype.names
    assert parse_sweep(["simulation.T=1:2:2"]) == [[("simulation.T", 1.0)],
                                                    [("simulation.T", 2.0)]]


@pytest.mark.parametrize("spec", ["controller.bogus=1:2:3", "controller.Kp=1:x:3",
                                  "controller.Kp=1:2:0"])
def test_bad_sweep(capsys, spec):
    assert main(["simulate", "--sweep", spec]) == 2
    assert "expected" in capsys.readouterr().err
