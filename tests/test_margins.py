"""Coupled margins broken at the motor voltages, continuous and digital.

References: the hand-eliminated characteristic function Δ of derive/stability.py (the loop
matrix here comes from the CasADi plant's Jacobians instead), python-control's margins of a
rational (integer-order) loop, each joint's decoupled loop gain, and the argument principle
applied to the perturbed loop on either side of every reported margin.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant
from fracjoint.sim.analysis.margins import SIGMA, Floors, coupled_loop, coupled_margins
from fracjoint.sim.analysis.stability import frequency_response, linear_loop, margins, mimo_zeros
from fracjoint.sim.core.scenario import load_scenario

STABLE = ["controller.estimates.Jm=0.2", "controller.estimates.Bm=0.2",
          "controller.estimates.K=0.2"]  # the paper's stable start pose (fractional)

ONE_LINK = """name = "one_link"
gravity = 9.81
[links]
l = [0.75]
lc = [0.375]
m = [0.5]
I = [0.0234]
[actuators]
Jm = [0.02]
Bm = [5.0]
K = [1000.0]
km = [10.0]
R = [1.0]
L = [0.025]
kb = [1.0]
v_max = [24.0]
"""


def one_link(tmp_path: Path, *sets: str):
    (tmp_path / "one.toml").write_text(ONE_LINK)
    (tmp_path / "sc.toml").write_text('[model]\nfile = "one.toml"\n[trajectory]\nkind = "joint"'
                                      '\nq0 = 0.3\namplitude = 0.5\n[controller]\nkind = '
                                      '"integer"\n')
    return load_scenario(str(tmp_path / "sc.toml"), list(sets))


def test_loop_matrix_against_hand_derived_delta():
    """det(I + L) det(sI - A) is Δ up to the known scales, and both count the same zeros."""
    rng = np.random.default_rng(3)
    for trial in range(12):
        f = rng.uniform(0.2, 1.8, 3)
        g = np.exp(rng.normal(0, 1, 3))
        sc = load_scenario(None, [
            f"controller.estimates.Jm={f[0]}", f"controller.estimates.Bm={f[1]}",
            f"controller.estimates.K={f[2]}", f"controller.Kp={0.1 * g[0]}",
            f"controller.Ki={0.5 * g[1]}", f"controller.K1={2 * g[2]}",
            f"controller.kind={['fractional', 'integer'][trial % 2]}",
            f"controller.lambda1={rng.uniform(0.2, 1)}",
            f"controller.lambda2={rng.uniform(0.2, 1)}"])
        cl, ll = coupled_loop(sc), linear_loop(sc)
        assert cl.unstable_zeros() == mimo_zeros(ll).unstable_roots
        lam1, lam2 = ll.lambdas
        w = np.geomspace(1.0, 1e4, 9)
        s = 1j * w
        scale = s ** (2 * (lam1 + lam2)) * (1 + w**2) ** (-(5 + lam1 + lam2)) * (s + 1) ** 10
        ratio = cl.characteristic(w) * scale / frequency_response(ll, "delta", w)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-5)  # σ = 1e-6 rad/s off the axis


def test_siso_integer_loop_against_python_control(tmp_path):
    control = pytest.importorskip("control")
    sc = one_link(tmp_path, "controller.estimates.Jm=1.5", "controller.estimates.Bm=1.5",
                  "controller.estimates.K=1.5")
    cl = coupled_loop(sc)
    P0 = control.ss(cl.A, cl.B, cl.M0, 0)
    P1 = control.ss(cl.A, cl.B, cl.M1, 0)
    Kp, Ki = float(cl.Kp[0]), float(cl.Ki[0])
    C = control.tf([Kp, Ki], [1, 0])
    L = -(C * P0 + C * control.tf([1], [1, 0]) * P1)
    gm, pm, _, _, wgc, _ = control.stability_margins(L)
    ours = coupled_margins(cl)["loop"][0]
    assert ours["phase_deg"] == pytest.approx(pm, rel=1e-5)
    assert ours["crossover_rad_s"] == pytest.approx(wgc, rel=1e-5)
    assert ours["delay_s"] == pytest.approx(math.radians(pm) / wgc, rel=1e-5)
    assert ours["gain_upper"] == pytest.approx(gm, rel=1e-5)
    w = np.geomspace(1e-2, 1e5, 20000)
    alpha = control.disk_margins(L, w, skew=0.0)[0]
    assert ours["disk"] == pytest.approx(float(np.min(alpha)), rel=1e-4)


def test_decoupled_plant_gives_each_joints_own_margins():
    """With the cross-joint coupling of the linearised links removed, channel j with the
    others closed is joint j's loop taken alone (the hand-derived decoupled loop gain)."""
    sc = load_scenario(None, STABLE)
    cl = coupled_loop(sc)
    n = 2
    st = layout.state(n)
    loop = linear_loop(sc)
    plant = derive_plant(sc.model.structure)
    p = sc.model.params()
    D = np.asarray(plant.mass(loop.pose, p))
    eps = 1e-7
    G = np.column_stack([(np.asarray(plant.gravity(loop.pose + eps * e, p)).ravel()
                          - np.asarray(plant.gravity(loop.pose - eps * e, p)).ravel()) / (2 * eps)
                         for e in np.eye(n)])
    A = cl.A.copy()
    qd, q, th = st.slice("qdot"), st.slice("q"), st.slice("theta")
    A[qd] = 0.0
    K = np.asarray(sc.model.K)
    for j in range(n):
        A[qd.start + j, q.start + j] = -(K[j] + G[j, j]) / D[j, j]
        A[qd.start + j, th.start + j] = K[j] / D[j, j]
    ours = coupled_margins(replace(cl, A=A, poles=np.linalg.eigvals(A), modes=None))["loop"]
    theirs = margins(loop)
    for j in range(n):
        assert ours[j]["crossover_rad_s"] == pytest.approx(theirs[j]["crossover_rad_s"], rel=1e-6)
        assert ours[j]["phase_deg"] == pytest.approx(abs(theirs[j]["phase_margin_deg"]),
                                                     rel=1e-5)


def _channel(n: int, j: int | None, f):
    """Factors (N, n): f(s) in channel j (all channels when j is None), 1 elsewhere."""
    def factors(s):
        out = np.ones((s.size, n), complex)
        value = np.broadcast_to(f(s), s.shape)
        if j is None:
            out[:] = value[:, None]
        else:
            out[:, j] = value
        return out
    return factors


def _tight(cl, j, make, margin):
    """Stable with the perturbation at 0.97 x the margin, unstable at 1.03 x."""
    assert cl.unstable_zeros(_channel(cl.n, j, make(0.97 * margin))) == 0
    assert cl.unstable_zeros(_channel(cl.n, j, make(1.03 * margin))) > 0


@pytest.mark.parametrize("digital", [False, True])
def test_every_margin_is_tight(digital):
    sc = load_scenario(None, [*STABLE, "simulation.delay_steps=1"])
    cl = coupled_loop(sc, digital=digital)
    assert cl.unstable_zeros() == 0
    report = coupled_margins(cl)
    for j, m in [*enumerate(report["loop"]), (None, report["all"])]:
        values = cl.loops(np.array([m["disk_rad_s"], m["crossover_rad_s"]]))
        mu = values["all"] if j is None else values["loop"][:, [j]]
        # the disk: the direction of δ where the boundary is reached
        delta = 2 * (1 + mu[0]) / (1 - mu[0])
        direction = delta[np.argmin(np.abs(delta))] / np.min(np.abs(delta))
        _tight(cl, j, lambda a, d=direction: (lambda s: (1 + a * d / 2) / (1 - a * d / 2)),
               m["disk"])
        # the phase: the rotation -1/μ at the crossover
        crit = -1 / mu[1][np.argmin(np.abs(np.log(np.abs(mu[1]))))]
        sign = np.sign(np.angle(crit))
        _tight(cl, j, lambda a, sg=sign: (lambda s: np.exp(1j * sg * math.radians(a))),
               m["phase_deg"])
        _tight(cl, j, lambda a: (lambda s: a), m["gain_upper"])
        low = m["gain_lower"]
        if low is not None:  # closer to 1 is stable
            assert cl.unstable_zeros(_channel(cl.n, j, lambda s, g=low: g * 1.03)) == 0
            assert cl.unstable_zeros(_channel(cl.n, j, lambda s, g=low: g * 0.97)) > 0
        if not digital:  # a continuous delay is exact in the continuous loop
            _tight(cl, j, lambda a: (lambda s: np.exp(-(s - SIGMA) * a)), m["delay_s"])


def test_digital_analysis_converges_to_the_continuous_one():
    sc = load_scenario(None, STABLE)
    ref = coupled_margins(coupled_loop(sc))["all"]
    errors = []
    for dt in (1e-3, 1e-4, 1e-5):
        m = coupled_margins(coupled_loop(sc.updated({"simulation.dt": dt, "simulation.T": 1.0}),
                                         digital=True))["all"]
        errors.append(max(abs(m[k] / ref[k] - 1) for k in ("disk", "phase_deg", "delay_s",
                                                             "gain_upper")))
    assert errors[0] > errors[1] > errors[2] and errors[2] < 2e-3, errors


def test_floors_name_what_they_miss():
    sc = load_scenario(None, STABLE)
    m = coupled_margins(coupled_loop(sc))
    low = min(r["disk"] for r in [*m["loop"], m["all"]])
    assert Floors(disk=0.9 * low).shortfalls(m) == []
    miss = Floors(disk=1.1 * low, delay_s=1.0).shortfalls(m)
    assert [s["margin"] for s in miss] == ["disk", "delay_s"]
    assert miss[0]["value"] == pytest.approx(low)


@pytest.mark.needs_cc
def test_delay_steps_in_both_backends():
    """Both backends delay the voltage alike; the plant gets v d samples late (the voltages
    that hold the start first), and a delay past the digital delay margin destabilises the
    nonlinear loop as the analysis says."""
    from fracjoint.sim.analysis.agreement import HOLD, outcome
    from fracjoint.sim.core.simulate import simulate

    sc = load_scenario(None, ["simulation.T=1.0", "simulation.delay_steps=2"])
    a = simulate(sc, backend="casadi", progress=False)
    b = simulate(sc, backend="compiled", progress=False)
    for key in a.signals:
        np.testing.assert_allclose(a.signals[key], b.signals[key], rtol=0, atol=1e-9)
    u, v = a.signals["u"], a.signals["v"]
    np.testing.assert_array_equal(u[2:], v[:-2])  # |v| stays below v_max here
    model = sc.model
    i0 = a.signals["i"][0]
    np.testing.assert_allclose(u[:2], np.tile(np.asarray(model.R) * i0, (2, 1)), rtol=1e-12)
    base = load_scenario(None, [*STABLE, "simulation.delay_steps=1"])
    tau = coupled_margins(coupled_loop(base, digital=True))["all"]["delay_s"]
    beyond = math.ceil(tau / base.dt) + 2  # whole samples past the margin
    late = base.updated({"simulation.delay_steps": beyond, "operator.method": "gl"})
    assert coupled_loop(late, digital=True).unstable_zeros() > 0
    hold = {**HOLD, "simulation.T": 4.0, "operator.method": "gl"}
    assert outcome(simulate(base.updated(hold), backend="compiled", progress=False)) == "stable"
    assert outcome(simulate(late.updated(hold), backend="compiled", progress=False)) \
        == "unstable"


@pytest.mark.parametrize("digital", [False, True])
def test_floor_slack_vanishes_at_the_margins(digital):
    """The certificate's per-frequency slack stays positive for each floor at 0.97 x its
    margin and reaches zero for the floor at 1.03 x (negative for the disk, whose slack is
    signed; the others are distances, zero where the perturbed loop meets the critical
    point; on a fine grid, next to nothing)."""
    from fracjoint.sim.analysis.margins import floor_slack, worst

    sc = load_scenario(None, [*STABLE, "simulation.delay_steps=1"])
    cl = coupled_loop(sc, digital=digital)
    low = worst(coupled_margins(cl))
    w = np.geomspace(1e-3, cl.w_max, 200000)
    values = {"disk": low["disk"], "delay_s": low["delay_s"], "phase_deg": low["phase_deg"],
              "gain": min(low["gain_upper"], 1 / low["gain_lower"])}
    for key, value in values.items():
        def at(c, key=key, value=value):
            floor = 1 + c * (value - 1) if key == "gain" else c * value
            return float(np.min(floor_slack(cl, Floors(**{key: floor}), w)))
        inside, beyond = at(0.97), at(1.03)
        assert inside > 0, key
        assert beyond < (0 if key == "disk" else 0.05 * inside), (key, inside, beyond)


def test_digital_region_and_same_key_on_both_axes(tmp_path, capsys):
    """`stability region --digital` classifies the loop as it runs: with a long computation
    delay part of a gain map that is stable in continuous time turns unstable; the same key
    on both axes is refused (exit 2)."""
    import json

    from fracjoint.sim.cli import main

    axes = ["--x", "controller.Kp=0.05:0.3:3", "--y", "controller.Ki=0.1:1.0:3"]
    sets = [a for k in [*STABLE, "simulation.delay_steps=12"] for a in ("--set", k)]
    assert main(["stability", "region", *axes, *sets, "--out", str(tmp_path / "c"), "--json",
                 "--workers", "1"]) == 0
    cont = json.loads(capsys.readouterr().out)
    assert main(["stability", "region", *axes, *sets, "--digital", "--out",
                 str(tmp_path / "d"), "--json", "--workers", "1"]) == 0
    dig = json.loads(capsys.readouterr().out)
    assert dig["digital"] and not cont["digital"]
    assert dig["stable_fraction"] < cont["stable_fraction"]
    assert main(["stability", "region", "--x", "controller.Kp=0.05:0.3:3", "--y",
                 "controller.Kp=0.1:1.0:3", "--out", str(tmp_path / "e")]) == 2
    assert "controller.Kp: expected a key that is not on the x axis" in capsys.readouterr().err


@pytest.mark.parametrize("digital", [False, True])
def test_modal_loop_equals_the_solved_one(digital):
    """The loop in the plant's modes equals solving (sI - A) at every frequency (digital: the
    zero-order hold by one matrix exponential), filtered θ'' and integer law included."""
    from scipy.linalg import expm

    sc = load_scenario(None, ["controller.kind=integer", "controller.accel=filtered",
                              "simulation.delay_steps=2"])
    cl = coupled_loop(sc, digital=digital)
    assert cl.modes is not None
    nx, n = cl.A.shape[0], cl.n
    big = np.zeros((nx + n, nx + n))
    big[:nx, :nx], big[:nx, nx:] = cl.A, cl.B
    e = expm(big * sc.dt)
    solved = replace(cl, modes=None, Ad=e[:nx, :nx], Bd=e[:nx, nx:])
    w = np.geomspace(1e-4, cl.w_max, 400)
    a, b = cl.matrix(w), solved.matrix(w)
    scale = np.abs(b).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(a - b) / scale) < 1e-9
