"""Controller and closed-loop simulation against the paper's algebra and invariants."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from fracjoint.derive import layout
from fracjoint.derive.controller import build_controller
from fracjoint.derive.dynamics import derive_plant
from fracjoint.sim.cli import main
from fracjoint.sim.core import record, resources
from fracjoint.sim.core.closed_loop import build_closed_loop, closed_loop_step, operators
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import run_casadi, simulate
from fracjoint.sim.studies.figures import paper_figures

SIMULATE = sys.modules["fracjoint.sim.core.simulate"]  # the module (its name is a function too)

SHORT = ["simulation.T=2.0"]


def _estimates(f):
    return [f"controller.estimates.{p}={f}" for p in ("Jm", "Bm", "K")]


def _run(*overrides, backend="casadi"):
    return simulate(load_scenario(overrides=[*SHORT, *overrides]), backend, progress=False)


@pytest.mark.parametrize("method", ["gl", "oustaloup"])
@pytest.mark.parametrize("factor", [1.0, 0.2, 1.8])
def test_loop_equation_16_holds(method, factor):
    """e + K1 D^-λ1 e - K̂⁻¹ k̂m i_e + δ1 = 0 at every sample, with the same operator."""
    res = _run(f'operator.method="{method}"', *_estimates(factor))
    sc, s = res.scenario, res.signals
    model, est, n = sc.model, sc.controller.estimates, sc.model.n
    outer, _ = operators(sc)
    z1 = outer.apply(s["e"])
    x = np.column_stack([s["q"], s["qdot"], s["theta"], s["thetadot"], s["i"]])
    thdd = np.asarray(derive_plant(n).ode(x.T, 0, model.params(), 0)).T[:, 3 * n:4 * n]
    Jm, Bm, K, km = (np.asarray(getattr(model, k)) for k in ("Jm", "Bm", "K", "km"))
    Jh, Bh, Kh, kmh = Jm * est["Jm"], Bm * est["Bm"], K * est["K"], km * est["km"]
    dJ, dB, dK = Jm / km - Jh / kmh, Bm / km - Bh / kmh, K / km - Kh / kmh   # (15)
    delta1 = kmh / Kh * (dJ * thdd + dB * s["thetadot"] + dK * (s["theta"] - s["q"]))  # (14)
    residual = s["e"] + sc.controller.K1 * z1 - kmh / Kh * s["i_e"] + delta1
    scale = np.abs(s["e"]).max() + np.abs(kmh / Kh * s["i_e"]).max()
    assert np.abs(residual).max() < 1e-11 * scale
    if factor == 1.0:
        assert np.abs(delta1).max() < 1e-12


def test_unit_order_fractional_path_equals_integer_controller():
    frac = _run("controller.lambda1=1.0", "controller.lambda2=1.0")
    integer = _run('controller.kind="integer"')
    for name in ("q", "theta", "i", "u", "e", "i_e"):
        a, b = frac.signals[name], integer.signals[name]
        assert np.allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max()), name


def test_saturation_is_exercised_and_respected():
    res = _run("controller.v_max=0.5")
    u, v = res.signals["u"], res.signals["v"]
    assert np.abs(u).max() <= 0.5
    assert np.any(np.abs(v) > 0.5)  # the saturation branch (19) was taken
    active = np.abs(v) > 0.5
    assert np.allclose(u[active], 0.5 * np.sign(v[active]))
    assert np.array_equal(u[~active], v[~active])


def test_initial_condition_is_static_equilibrium():
    res = _run()
    sc = res.scenario
    model, n = sc.model, sc.model.n
    x0 = np.concatenate([res.signals[k][0] for k in ("q", "qdot", "theta", "thetadot", "i")])
    xdot = np.asarray(derive_plant(n).ode(x0, 0, model.params(), 0)).ravel()
    assert np.allclose(xdot[:4 * n], 0, atol=1e-10)  # link and motor at rest and in balance
    assert np.allclose(res.signals["e"][0], 0) and np.allclose(res.signals["q"][0],
                                                               res.signals["q_d"][0])


@pytest.mark.slow
def test_halving_dt_changes_e_max_by_less_than_2_percent():
    coarse = simulate(load_scenario(), progress=False).metrics["e_max"]
    fine = simulate(load_scenario(overrides=["simulation.dt=5e-4"]), progress=False)
    assert abs(fine.metrics["e_max"] - coarse) / coarse < 0.02


def test_diverging_run_is_reported_and_plotted(tmp_path):
    """Kp above R makes the current loop unstable; without a voltage limit the state blows up."""
    res = _run("controller.Kp=5.0", "controller.v_max=1e12", 'controller.kind="integer"')
    assert res.diverged and res.metrics["diverged"]
    assert 0 < res.t_end < 2.0 and res.steps == round(res.t_end / res.scenario.dt)
    assert np.all(np.isfinite(res.signals["q"]))
    ok = _run()
    written = paper_figures([("case", [ok, res])], tmp_path)
    assert len(written) == 5 and all(p.stat().st_size > 0 for p in written)
    res.save(tmp_path / "diverged")
    assert (tmp_path / "diverged" / "metrics.json").exists()


def test_filtered_acceleration_tracks_close_to_exact():
    exact = _run()
    filt = _run('controller.accel="filtered"', "controller.accel_tau=0.002")
    assert not filt.diverged
    assert filt.metrics["e_max"] < 2 * exact.metrics["e_max"]


@pytest.mark.slow
def test_reproduce_writes_figures_metrics_and_report(tmp_path, capsys):
    from fracjoint.sim.cli import main

    assert main(["reproduce", "--out", str(tmp_path), "--set", 'operator.method="oustaloup"',
                 "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert [c["factor"] for c in metrics["cases"]] == [0.2, 1.8, 1.0]
    for case in metrics["cases"]:
        assert {"fractional", "integer"} <= case.keys()
        assert case["fractional"]["steps"] == 10000
    for name in ("fig2_joint_angles", "fig3_task_space", "fig4_error_norm", "fig5_voltage",
                 "fig6_current_error"):
        assert (tmp_path / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    report = (tmp_path / "report.md").read_text()
    assert "The paper claims the fractional controller tracks better." in report
    assert report.count("| fractional |") == 3 and report.count("| integer |") == 3


def _direct_summation_loop(loop):
    """The same loop with GL's plain shift-register step: the history by direct summation."""
    n = loop.n
    outer, inner = loop.operators
    ctrl = build_controller(n, outer, inner, loop.controller.accel)
    x0 = layout.state(n).split(loop.x0)
    return dataclasses.replace(loop, controller=ctrl, step=closed_loop_step(n, ctrl.step),
                               mem0=ctrl.initial_memory(x0["thetadot"]))


@pytest.mark.needs_cc
@pytest.mark.parametrize("backend", ["casadi", "compiled"])
def test_gl_closed_loop_equals_direct_summation(backend):
    """Full-memory GL by block convolution (Python or C) inside the loop, against the loop
    whose history is summed directly: e_max and e_rms equal to 1e-10 relative."""
    sc = load_scenario(overrides=["simulation.T=4.5"])
    reference = run_casadi(_direct_summation_loop(build_closed_loop(sc)), False)
    res = simulate(sc, backend, progress=False)
    e_rms = np.sqrt(reference.stats["e2_sum"] / reference.stats["samples"])
    assert res.metrics["e_max"] == pytest.approx(reference.stats["e_max"], rel=1e-10)
    assert res.metrics["e_rms"] == pytest.approx(e_rms, rel=1e-10)
    assert np.abs(res.signals["u"] - reference.u).max() <= 1e-10 * np.abs(reference.u).max()


@pytest.mark.needs_cc
@pytest.mark.parametrize("backend", ["casadi", "compiled"])
def test_record_every_keeps_full_rate_metrics(backend):
    full = _run('operator.method="gl-soe"', "simulation.record_every=1", backend=backend)
    every = _run('operator.method="gl-soe"', "simulation.record_every=7", backend=backend)
    for key in ("e_max", "e_rms", "e_final", "task_max", "u_max", "ie_max", "steps", "t_end"):
        assert every.metrics[key] == full.metrics[key], key
    k = np.r_[np.arange(0, 2001, 7), 2000]  # every 7th sample and the last
    assert np.array_equal(every.t, full.t[k])
    for name, signal in full.signals.items():
        assert np.array_equal(every.signals[name], signal[k]), name
    # the metrics are those of the full-rate signals (docs/design.md)
    norms = np.linalg.norm(full.signals["e"], axis=1)
    assert full.metrics["e_rms"] == pytest.approx(np.sqrt(np.mean(norms**2)), rel=1e-13)
    assert full.metrics["task_max"] == pytest.approx(
        np.linalg.norm(full.task - full.target, axis=1).max(), rel=1e-13)


def test_a_large_recording_streams_to_a_temporary_file(monkeypatch, tmp_path):
    small = _run("simulation.record_every=3")
    monkeypatch.setattr(record, "IN_MEMORY_BYTES", 4096)
    spilled = _run("simulation.record_every=3")
    assert isinstance(spilled.signals["e"].base, np.memmap) or isinstance(
        spilled.signals["e"], np.memmap)
    assert spilled.metrics == {**small.metrics, "wall_s": spilled.metrics["wall_s"]}
    for name, signal in small.signals.items():
        assert np.array_equal(spilled.signals[name], signal), name
    monkeypatch.setattr(SIMULATE, "CSV_ROWS", 100)  # written in pieces
    spilled.save(tmp_path / "a")
    small.save(tmp_path / "b")
    csv = [(tmp_path / f / "result.csv").read_text() for f in ("a", "b")]
    assert csv[0] == csv[1]


def test_a_run_too_large_for_memory_is_refused_at_once(capsys):
    assert main(["simulate", "--set", "simulation.T=1e9"]) == 2
    err = capsys.readouterr().err
    assert "simulation.T" in err and "TiB" in err and "Traceback" not in err
    assert err.count("\n") == 1


def test_a_recording_too_large_for_disk_is_refused_before_it_starts(monkeypatch, capsys):
    monkeypatch.setattr(resources, "free_disk", lambda folder: 10**6)
    monkeypatch.setattr(record, "IN_MEMORY_BYTES", 10**5)
    monkeypatch.setattr(resources, "IN_MEMORY_BYTES", 10**5)
    monkeypatch.setattr(sys.modules["fracjoint.sim.core.closed_loop"], "operators",
                        lambda sc: pytest.fail("the run was being built"))
    assert main(["simulate", "--set", 'operator.method="oustaloup"']) == 2
    err = capsys.readouterr().err
    assert "simulation.record_every" in err and "MiB" in err and "free" in err


@pytest.mark.slow
@pytest.mark.needs_cc
def test_a_million_steps_decimated_keeps_metrics_in_bounded_memory():
    """1e6 steps (full-memory GL, compiled) recorded every 100th sample: the metrics of the
    undecimated run, and the process stays below 1 GB."""
    code = ("import json, resource, sys; from fracjoint.sim.cli import main; "
            "rc = main(sys.argv[1:]); print(json.dumps({'rc': rc, 'rss': "
            "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))")
    keys = ["simulation.T=100", "simulation.dt=1e-4"]
    runs = {}
    for every in (100, 1):
        args = ["simulate", "--backend", "compiled", "--json"]
        for key in [*keys, f"simulation.record_every={every}"]:
            args += ["--set", key]
        out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                             text=True, check=True).stdout.splitlines()
        runs[every] = json.loads(out[0]), json.loads(out[-1])
    (decimated, usage), (full, _) = runs[100], runs[1]
    assert usage["rc"] == 0 and decimated["steps"] == 10**6
    assert decimated["e_max"] == full["e_max"] and decimated["e_rms"] == full["e_rms"]
    assert usage["rss"] < 1e9
