"""Spatial chains through the toolchain: references, both backends, the linearised loop.

References are checked against closed forms and the kinematics' own definition (FK of the
solution, the rest-posture optimality condition, task-space rates); the compiled backend
against the CasADi one; Δ against the determinant of the loop built from Pinocchio's mass
matrix and gravity.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from robots import ARM3, reduced_model, robot_urdf, write_urdf_model

from fracjoint.codegen import generate as gen
from fracjoint.codegen.build import build
from fracjoint.derive import layout, load_model
from fracjoint.derive.dynamics import derive_plant
from fracjoint.sim.analysis.stability import frequency_response, linear_loop
from fracjoint.sim.cli import main
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

pin = pytest.importorskip("pinocchio")
pytest.importorskip("yourdfpy")

READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


def scenario_file(folder, model, body: str):
    path = folder / "scenario.toml"
    path.write_text(f'[model]\nfile = "{model}"\n{body}')
    return path


@pytest.fixture
def panda(tmp_path):
    return write_urdf_model(tmp_path, robot_urdf("panda_description/urdf/panda.urdf"),
                            "panda_link0", "panda_link8")


def test_spatial_circle_reference_is_the_rest_posture_ik(tmp_path, panda):
    """FK(q_d) is the circle, q_d - q_rest is normal to the self-motions (null space of J),
    and q_d' gives the circle's velocity through J."""
    sc = load_scenario(scenario_file(tmp_path, panda, (
        '[trajectory]\nkind = "circle"\ncenter = [0.45, 0.0, 0.55]\nradius = 0.1\n'
        f"period = 10.0\nnormal = [1.0, 0.0, 0.0]\nrest = {READY}\n")))
    t = np.linspace(0, 10, 41)
    ref = sc.reference(t)
    a = 2 * np.pi * t / 10
    circle = np.column_stack([np.full_like(t, 0.45), 0.1 * np.cos(a), 0.55 + 0.1 * np.sin(a)])
    plant, p = derive_plant(sc.model.structure), sc.model.params()
    assert np.max(np.abs(np.asarray(plant.fk(ref.q.T, p)).T - circle)) < 1e-10
    assert np.allclose(ref.x, circle, atol=1e-15)
    velocity = np.column_stack([0 * t, -0.1 * np.sin(a), 0.1 * np.cos(a)]) * 2 * np.pi / 10
    for k in range(t.size):
        J = np.asarray(plant.jacobian(ref.q[k], p))
        null = np.linalg.svd(J)[2][3:]  # the self-motions
        assert np.max(np.abs(null @ (ref.q[k] - READY))) < 1e-9
        assert np.allclose(J @ ref.qd[k], velocity[k], atol=1e-10)


def test_joint_path_reference_is_the_closed_form(tmp_path):
    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    sc = load_scenario(scenario_file(tmp_path, model, (
        '[trajectory]\nkind = "joint"\nq0 = [0.1, -0.2, 0.3]\namplitude = 0.4\nperiod = 4.0\n')))
    t = np.linspace(0, 4, 9)
    ref = sc.reference(t)
    w = 2 * np.pi / 4
    q0 = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(ref.q, q0 + 0.4 * (1 - np.cos(w * t))[:, None] / 2, atol=1e-15)
    np.testing.assert_allclose(ref.qd, 0.2 * w * np.sin(w * t)[:, None] * np.ones(3), atol=1e-14)
    np.testing.assert_allclose(ref.qdd, 0.2 * w**2 * np.cos(w * t)[:, None] * np.ones(3),
                               atol=1e-13)
    tips = np.asarray(derive_plant(sc.model.structure).fk(ref.q.T, sc.model.params())).T
    np.testing.assert_allclose(ref.x, tips, atol=1e-15)


@pytest.mark.needs_cc
@pytest.mark.parametrize("trajectory", [
    '[trajectory]\nkind = "joint"\nq0 = [0.2, 0.4, -0.3]\namplitude = 0.5\nperiod = 2.0\n',
    '[trajectory]\nkind = "circle"\ncenter = [-0.317, 0.026, 0.625]\nradius = 0.02\n'
    'period = 2.0\nnormal = [1.0, 0.0, 0.0]\nrest = [1.0, -0.7, 0.6]\n',
])
def test_spatial_backends_agree(tmp_path, trajectory):
    """A 3-joint spatial arm generated, built and run in C equals the CasADi backend."""
    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    out = tmp_path / "gen"
    gen.generate(load_model(model), out)
    build(out)
    sc = load_scenario(scenario_file(tmp_path, model, trajectory + (
        "[simulation]\nT = 0.5\n[operator]\nmethod = \"oustaloup\"\n"
        "[controller]\nKp = 0.3\nKi = 0.2\nK1 = 0.5\n")))
    a, b = simulate(sc, "casadi", progress=False), simulate(sc, "compiled", progress=False)
    assert not a.diverged and a.t.size == b.t.size == 501
    for key in ("e_max", "e_rms", "u_max", "task_max"):
        assert b.metrics[key] == pytest.approx(a.metrics[key], rel=1e-9, abs=1e-12)
    for name, values in a.signals.items():
        np.testing.assert_allclose(b.signals[name], values, rtol=1e-9, atol=1e-9)
    assert a.task.shape == (501, 3)
    np.testing.assert_allclose(b.task, a.task, atol=1e-12)


def test_spatial_delta_is_the_determinant_of_the_linearised_loop(tmp_path):
    """Δ(jω) of a spatial arm equals det of its 3n x 3n loop with Pinocchio's D and dg/dq."""
    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    sc = load_scenario(scenario_file(tmp_path, model, (
        '[trajectory]\nkind = "joint"\nq0 = [0.2, 0.4, -0.3]\n')))
    loop = linear_loop(sc)
    n, m, ctrl = 3, sc.model, sc.controller
    lam1, lam2 = loop.lambdas
    pmodel = reduced_model(ARM3, "base", "tool")
    base = pmodel.frames[pmodel.getFrameId("base", pin.BODY)].placement.rotation
    pmodel.gravity.linear = base @ np.array(m.gravity)
    data = pmodel.createData()

    def config(q):
        out = np.zeros(pmodel.nq)
        for j, angle in zip(pmodel.joints[1:], q, strict=True):
            out[j.idx_q:j.idx_q + j.nq] = (np.cos(angle), np.sin(angle)) if j.nq == 2 else angle
        return out

    q = loop.pose
    D = pin.crba(pmodel, data, config(q))
    D = np.triu(D) + np.triu(D, 1).T
    h = 1e-6
    G = np.column_stack([(pin.computeGeneralizedGravity(pmodel, data, config(q + h * e))
                          - pin.computeGeneralizedGravity(pmodel, data, config(q - h * e)))
                         / (2 * h) for e in np.eye(n)])
    est = ctrl.estimates
    Jh, Bh, Kh, kmh = (est[k] * np.asarray(getattr(m, k)) for k in ("Jm", "Bm", "K", "km"))
    K, Jm, Bm, km = (np.asarray(getattr(m, k)) for k in ("K", "Jm", "Bm", "km"))
    for w in (0.3, 5.0, 80.0):
        s = 1j * w
        C = ctrl.Kp + ctrl.Ki * s**-lam2
        M = np.zeros((3 * n, 3 * n), complex)
        M[:n, :n] = D * s**2 + G + np.diag(K)
        M[:n, n:2 * n] = M[n:2 * n, :n] = -np.diag(K)
        M[n:2 * n, n:2 * n] = np.diag(Jm * s**2 + Bm * s + K)
        M[n:2 * n, 2 * n:] = -np.diag(km)
        M[2 * n:, :n] = np.diag(C * Kh * ctrl.K1 * s**-lam1 / kmh)
        M[2 * n:, n:2 * n] = np.diag(np.asarray(m.kb) * s + C * (Jh * s**2 + Bh * s + Kh) / kmh)
        M[2 * n:, 2 * n:] = np.diag(np.asarray(m.L) * s + np.asarray(m.R) - C)
        want = np.linalg.det(M) * s ** (n * (lam1 + lam2))
        want /= (1 + w**2) ** (n * (5 + lam1 + lam2) / 2)  # Δ's positive scale on the axis
        got = frequency_response(loop, "delta", np.array([w]))[0]
        assert got == pytest.approx(want, rel=1e-7)


def test_spatial_stability_check_cli(tmp_path, capsys):
    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    path = scenario_file(tmp_path, model, '[trajectory]\nkind = "joint"\nq0 = 0.3\n')
    assert main(["stability", "check", "--scenario", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["decoupled"]) == 3 and isinstance(report["stable"], bool)


@pytest.mark.parametrize("body, key", [
    ('[trajectory]\ncenter = [0.1, 0.2]\n', "trajectory.center"),
    ('[trajectory]\nkind = "circle"\nq0 = 0.1\n', "trajectory.q0"),
    ('[trajectory]\nkind = "joint"\nq0 = [0.1, 0.2]\n', "trajectory.q0"),
    ('[trajectory]\nkind = "joint"\nrest = [0.1]\n', "trajectory.rest"),
    ('[trajectory]\ncenter = [0.1, 0.2, 0.3]\nnormal = [0, 0, 0]\n', "trajectory.normal"),
    ('[trajectory]\nkind = "joint"\n[model.scale]\nl = 2.0\n', "model.scale.l"),
    ('[trajectory]\ncenter = [5.0, 5.0, 5.0]\nradius = 0.1\n', "trajectory"),
])
def test_bad_spatial_scenarios_exit_2_naming_the_key(tmp_path, capsys, body, key):
    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    path = scenario_file(tmp_path, model, body)
    assert main(["stability", "check", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


@pytest.mark.parametrize("body, key", [
    ('[trajectory]\ncenter = [0.1, 0.2, 0.3]\n', "trajectory.center"),
    ('[trajectory]\nnormal = [0, 0, 1]\n', "trajectory.normal"),
    ("[model.scale]\ninertia = 2.0\n", "model.scale.inertia"),
])
def test_bad_planar_scenarios_exit_2_naming_the_key(tmp_path, capsys, body, key):
    path = tmp_path / "s.toml"
    path.write_text(body)
    assert main(["stability", "check", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


def test_spatial_layout_sizes():
    s = layout.Structure("spatial", 7)
    assert layout.plant_params(s).size == 3 + 7 * (3 + 9 + 1 + 3 + 6 + 7) + 12
    assert layout.reference_state(s).size == 2 * 7 + 3
    assert layout.trajectory_params(s).size == 3 + 2 + 6


def test_reference_pieces_continue_the_inverse_kinematics(tmp_path):
    """A long reference computed piece by piece equals the one computed whole (each piece's
    inverse kinematics starts from the previous piece's last solution)."""
    from fracjoint.sim.core.closed_loop import reference_chunks

    model = write_urdf_model(tmp_path, ARM3, "base", "tool")
    sc = load_scenario(scenario_file(tmp_path, model, (
        '[trajectory]\nkind = "circle"\ncenter = [-0.317, 0.026, 0.625]\nradius = 0.02\n'
        'period = 2.0\nnormal = [1.0, 0.0, 0.0]\nrest = [1.0, -0.7, 0.6]\n'
        "[simulation]\nT = 2.0\n")))
    whole = sc.reference(np.arange(sc.steps + 1) * sc.dt)
    pieces = np.concatenate([r.q for r in reference_chunks(sc, 300)])
    np.testing.assert_array_equal(pieces, whole.q)


def test_circle_needs_as_many_joints_as_tip_coordinates(tmp_path, capsys):
    """Two joints cannot follow a 3-D circle: exit 2 naming trajectory.kind (a joint path)."""
    model = write_urdf_model(tmp_path, ARM3, "base", "l2")
    path = scenario_file(tmp_path, model, "[trajectory]\ncenter = [0.1, 0.2, 0.3]\n")
    assert main(["stability", "check", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert "trajectory.kind" in err and "Traceback" not in err
