"""Sensitivity indices, rare-event probabilities and the randomised-robustness statement
(`fracjoint montecarlo --sobol / --rare / --epsilon`), against closed-form references."""

import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from fracjoint.derive.errors import InputError
from fracjoint.sim.analysis import uq
from fracjoint.sim.analysis.montecarlo import Distribution
from fracjoint.sim.cli import main
from fracjoint.sim.cli.syntax import parse_distributions
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

FAST = ["--set", "simulation.T=0.5", "--set", 'operator.method="oustaloup"']
KEYS = ["--uniform", "controller.estimates.Jm+controller.estimates.Bm=0.5:1.5",
        "--lognormal", "model.scale.m=1:0.2"]


# --- Sobol indices: the Ishigami function ----------------------------------------------------

A, B = 7.0, 0.1  # the usual Ishigami constants


def _ishigami_reference() -> dict[str, tuple[float, float]]:
    """Closed-form (S1, ST) of sin x1 + a sin² x2 + b x3⁴ sin x1, x_i uniform on [-π, π]."""
    v1 = 0.5 * (1 + B * math.pi**4 / 5) ** 2
    v2 = A**2 / 8
    v13 = B**2 * math.pi**8 * (1 / 18 - 1 / 50)
    var = v1 + v2 + v13
    return {"x1": (v1 / var, (v1 + v13) / var), "x2": (v2 / var, v2 / var),
            "x3": (0.0, v13 / var), "unused": (0.0, 0.0)}


def test_ishigami_indices_are_within_their_intervals():
    pytest.importorskip("SALib")
    names = ["x1", "x2", "x3", "unused"]
    dists = [Distribution("uniform", (n,), -math.pi, math.pi) for n in names]
    z = uq.sobol_design(2048, len(dists), seed=5)
    assert z.shape == (2048 * (len(dists) + 2), len(dists))
    x = np.column_stack([d.from_normal(z[:, i]) for i, d in enumerate(dists)])
    assert x.min() >= -math.pi and x.max() <= math.pi
    y = np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])
    got = uq.sobol_indices(y, names, seed=5)
    for name, (s1, st) in _ishigami_reference().items():
        for key, ref in (("S1", s1), ("ST", st)):
            lo, hi = got[name][key + "_ci95"]
            assert lo <= ref <= hi, (name, key, ref, got[name])
            assert lo <= got[name][key] <= hi and hi - lo < 0.15  # an interval that can miss
    lo, hi = got["unused"]["ST_ci95"]  # a key the output ignores: total index 0
    assert lo <= 0.0 <= hi and abs(got["unused"]["ST"]) < 1e-12



# --- Sobol indices from a polynomial chaos ---------------------------------------------------

def _within(got: dict, reference: dict, slack: float = 0.0) -> None:
    for name, (s1, st) in reference.items():
        for key, ref in (("S1", s1), ("ST", st)):
            lo, hi = got[name][key + "_ci95"]
            assert lo - slack <= ref <= hi + slack, (name, key, ref, got[name])
            assert lo <= got[name][key] <= hi


def test_pce_recovers_a_chaos_polynomial_exactly():
    """g = z1 + (z2² − 1) + √2 z1 z3 + √3 u4, z_i standard normal, u4 uniform on [-1, 1], z5
    unused: uncorrelated terms of variance 1, 2, 2 and 1 (V = 6), so S1 = (1, 2, 0, 1, 0)/6
    and ST = (3, 2, 2, 1, 0)/6 by hand."""
    names = ["z1", "z2", "z3", "u4", "z5"]
    uniform = [False, False, False, True, False]
    z = uq.pce_design(256, 5, seed=3)
    u4 = 2 * norm.cdf(z[:, 3]) - 1
    y = z[:, 0] + z[:, 1] ** 2 - 1 + math.sqrt(2) * z[:, 0] * z[:, 2] + math.sqrt(3) * u4
    fit = uq.pce_indices(z, {"g": y}, names, seed=3, uniform=uniform, resamples=50)["g"]
    assert fit["degree"] >= 2 and fit["q2"] == pytest.approx(1.0, abs=1e-12)
    reference = {"z1": (1 / 6, 3 / 6), "z2": (2 / 6, 2 / 6), "z3": (0.0, 2 / 6),
                 "u4": (1 / 6, 1 / 6), "z5": (0.0, 0.0)}
    for name, (s1, st) in reference.items():
        assert fit["indices"][name]["S1"] == pytest.approx(s1, abs=1e-9)
        assert fit["indices"][name]["ST"] == pytest.approx(st, abs=1e-9)
    _within(fit["indices"], reference, slack=1e-9)
    # the same polynomial read as if u4 were normal is no longer one of the chaos
    wrong = uq.pce_indices(z, {"g": y}, names, seed=3, resamples=50)["g"]
    assert wrong["q2"] < 1 - 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pce_ishigami_indices_are_within_their_intervals(seed):
    """A non-polynomial function: the chaos (Legendre in the uniform inputs) picks its degree
    by leave-one-out error and the closed-form indices fall in its intervals."""
    names = ["x1", "x2", "x3"]
    z = uq.pce_design(384, 3, seed)
    x = math.pi * (2 * norm.cdf(z) - 1)
    y = np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])
    fit = uq.pce_indices(z, {"y": y}, names, seed, uniform=[True] * 3, resamples=200)["y"]
    assert fit["degree"] >= 6 and fit["q2"] > 0.95
    reference = {k: v for k, v in _ishigami_reference().items() if k in names}
    _within(fit["indices"], reference)
    widths = [v[k][1] - v[k][0] for v in fit["indices"].values() for k in ("S1_ci95",
                                                                           "ST_ci95")]
    assert max(widths) < 0.08  # an interval that can miss


def test_pce_key_without_effect_and_intervals_shrink_with_runs():
    """g = exp(z1 / 2) + sin z2 + z1 z3 / 2 in Gaussian inputs, z4 unused: orthogonal parts of
    variance e^½ − e^¼, (1 − e⁻²)/2 and ¼. The closed-form indices are within the intervals,
    the unused key's total index is 0 within its interval, and the intervals narrow as the
    runs grow."""
    v1, v2, v13 = math.exp(0.5) - math.exp(0.25), (1 - math.exp(-2)) / 2, 0.25
    var = v1 + v2 + v13
    reference = {"z1": (v1 / var, (v1 + v13) / var), "z2": (v2 / var, v2 / var),
                 "z3": (0.0, v13 / var), "z4": (0.0, 0.0)}
    widest = []
    for n in (128, 512):
        z = uq.pce_design(n, 4, seed=1)
        y = np.exp(z[:, 0] / 2) + np.sin(z[:, 1]) + z[:, 0] * z[:, 2] / 2
        fit = uq.pce_indices(z, {"y": y}, list(reference), seed=1, resamples=200)["y"]
        assert fit["q2"] > 0.99
        _within(fit["indices"], reference)
        lo, hi = fit["indices"]["z4"]["ST_ci95"]
        assert lo <= 0.0 <= hi and fit["indices"]["z4"]["ST"] < 0.01
        widest.append(max(v[k][1] - v[k][0] for v in fit["indices"].values()
                          for k in ("S1_ci95", "ST_ci95")))
    assert widest[1] < 0.5 * widest[0] and widest[0] < 0.05, widest


def test_pce_needs_enough_runs():
    with pytest.raises(ValueError, match=">= 12"):
        uq.pce_indices(np.zeros((11, 3)), {"y": np.ones(11)}, ["a", "b", "c"], 0)
    assert uq.pce_min_runs(3) == 12
    alpha = uq.total_degree(3, 4)
    assert len(alpha) == math.comb(7, 4) and alpha.sum(axis=1).max() == 4
    assert len({tuple(a) for a in alpha}) == len(alpha)
    assert list(alpha.sum(axis=1)) == sorted(alpha.sum(axis=1))  # a lower degree: a prefix

# --- subset simulation: a linear limit state in Gaussian space ----------------------------

DIMS = 10


def _linear(beta: float):
    a = np.ones(DIMS) / math.sqrt(DIMS)
    return a, lambda z: z @ a - beta  # fails when a·z > beta: P = Φ(-β) exactly


@pytest.mark.parametrize("beta", [3.0, 4.75])
def test_subset_simulation_finds_the_closed_form_tail(beta):
    a, g = _linear(beta)
    r = uq.subset_simulation(g, DIMS, 2000, seed=11)
    exact = norm.cdf(-beta)
    assert abs(r.estimate / exact - 1) <= 2 * r.cov, (r.estimate, exact, r.cov)
    assert 0 < r.cov < 0.35
    assert r.runs == 2000 + 1800 * len(r.levels) and len(r.levels) <= -math.log10(exact) + 1
    # the most probable failure point of a linear limit state is β a
    assert np.linalg.norm(r.design_point) == pytest.approx(beta, rel=0.15)
    assert r.design_point @ a / np.linalg.norm(r.design_point) > 0.9


def test_subset_simulation_reports_its_own_spread():
    """Over independent seeds, the reported coefficient of variation is the estimates'."""
    _, g = _linear(3.0)
    runs = [uq.subset_simulation(g, DIMS, 1000, seed=s) for s in range(40)]
    est = np.array([r.estimate for r in runs])
    spread = est.std(ddof=1) / est.mean()
    reported = np.mean([r.cov for r in runs])
    assert 0.6 < spread / reported < 1.6, (spread, reported)
    assert abs(est.mean() / norm.cdf(-3.0) - 1) < 3 * spread / math.sqrt(est.size)


def test_a_common_failure_needs_one_level():
    _, g = _linear(-1.0)  # P = Φ(1) ≈ 0.84: plain Monte Carlo already
    r = uq.subset_simulation(g, DIMS, 500, seed=2)
    assert r.runs == 500 and r.levels == []
    assert r.estimate == pytest.approx(norm.cdf(1.0), abs=4 * math.sqrt(0.84 * 0.16 / 500))


# --- randomised robustness -------------------------------------------------------------------

@pytest.mark.parametrize(("epsilon", "delta", "n"), [(0.01, 0.05, 300), (0.001, 1e-6, 13816),
                                                      (0.5, 0.5, 2), (0.1, 0.01, 47)])
def test_robustness_sample_count(epsilon, delta, n):
    assert uq.robustness_samples(epsilon, delta) == n == math.ceil(math.log(1 / delta) / epsilon)
    # N failure-free samples are unlikely (<= δ) if P(failure) were ε
    assert (1 - epsilon) ** n <= delta
    assert uq.proven_epsilon(n, delta) <= epsilon


# --- events and outputs ----------------------------------------------------------------------

def test_events_parse_and_measure_severity():
    e = uq.parse_event("e_max>0.3", "--rare", continuous=True)
    assert (e.output, e.above, e.threshold, e.text) == ("e_max", True, 0.3, "e_max>0.3")
    assert list(e.severity([0.1, 0.5, math.nan])) == pytest.approx([-0.2, 0.2, math.inf])
    low = uq.parse_event("disk_margin < 0.25", "--rare", continuous=True)
    assert list(low.severity([0.1, 0.3])) == pytest.approx([0.15, -0.05])
    assert uq.parse_event("unstable", "--event").severity([1.0, 0.0])[0] > 0
    for text in ("e_max", "e_max>x", "e_max>inf", "gain>1", "unstable", "e_max=1"):
        with pytest.raises(InputError, match="--rare"):
            uq.parse_event(text, "--rare", continuous=True)


@pytest.mark.needs_cc
def test_outputs_are_the_simulation_and_margins_of_the_scenario():
    sc = load_scenario(overrides=["simulation.T=1", 'operator.method="oustaloup"',
                                  "simulation.record_every=7"])
    got = uq.evaluate(sc, tuple(uq.OUTPUTS))
    ref = simulate(sc.updated({"simulation.record_every": 1}), backend="casadi")
    assert got["e_max"] == pytest.approx(ref.metrics["e_max"], rel=1e-6)
    assert got["e_rms"] == pytest.approx(ref.metrics["e_rms"], rel=1e-6)
    assert got["u_max"] == pytest.approx(ref.metrics["u_max"], rel=1e-6)
    assert got["i_max"] == pytest.approx(np.abs(ref.signals["i"]).max(), rel=1e-6)
    assert got["diverged"] == 0.0 and got["unstable"] == 0.0
    assert uq.evaluate(sc, ("e_max", "e_rms", "u_max")) == {k: got[k] for k in
                                                             ("e_max", "e_rms", "u_max")}
    assert 0 < got["disk_margin"] < 2 and 0 < got["delay_margin"] < 1
    unstable = uq.evaluate(sc.updated({"controller.Ki": 50.0}), ("disk_margin", "unstable"))
    assert unstable == {"disk_margin": 0.0, "unstable": 1.0}


# --- the command line ------------------------------------------------------------------------

def _run(args, tmp_path, capsys, code=0):
    out = tmp_path / "uq"
    workers = [] if "--workers" in args or "--scheduler" in args else ["--workers", "2"]
    assert main(["montecarlo", *KEYS, *FAST, *args, "--out", str(out), "--json",
                 *workers]) == code
    return out, json.loads(capsys.readouterr().out)


@pytest.mark.needs_cc
def test_sobol_command_writes_its_schema(tmp_path, capsys):
    pytest.importorskip("SALib")
    # accel_tau is read by the filtered θ'' only (the scenario's is exact): no effect
    out, report = _run(["--sobol", "4", "--uniform", "controller.accel_tau=0.005:0.02"],
                       tmp_path, capsys)
    assert report == json.loads((out / "sobol.json").read_text())
    assert report["samples"] == 4 * (3 + 2)
    keys = ["controller.estimates.Jm+controller.estimates.Bm", "controller.accel_tau",
            "model.scale.m"]
    assert set(report["outputs"]) | set(report["skipped"]) == set(uq.CONTINUOUS)
    assert {"e_max", "e_rms", "i_max", "u_max", "disk_margin"} <= set(report["outputs"])
    for indices in report["outputs"].values():
        assert list(indices) == keys
        for v in indices.values():
            assert set(v) == {"S1", "S1_ci95", "ST", "ST_ci95"}
            assert v["S1_ci95"][0] <= v["S1"] <= v["S1_ci95"][1]
            assert v["ST_ci95"][0] <= v["ST"] <= v["ST_ci95"][1]
        ignored = indices["controller.accel_tau"]
        assert ignored["ST"] == 0 and ignored["ST_ci95"][0] <= 0 <= ignored["ST_ci95"][1]
    assert (out / "sobol.png").stat().st_size > 1000


@pytest.mark.needs_cc
def test_sobol_pce_command_writes_its_schema_without_salib(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "SALib", None)  # the chaos needs NumPy only
    out, report = _run(["--sobol", "48", "--sobol-method", "pce", "--uniform",
                        "controller.accel_tau=0.005:0.02"], tmp_path, capsys)
    assert report == json.loads((out / "sobol.json").read_text())
    assert report["samples"] == 48 and report["method"] == "pce" and report["base"] is None
    assert set(report["outputs"]) | set(report["skipped"]) == set(uq.CONTINUOUS)
    assert set(report["surrogate"]) == set(report["outputs"])
    for output, indices in report["outputs"].items():
        fit = report["surrogate"][output]
        assert 1 <= fit["degree"] and 3 * fit["terms"] <= 48 and fit["q2"] <= 1
        assert (fit["q2"] < uq.Q2_FLOOR) == any(w.startswith(output + ":")
                                                for w in report["warnings"])
        for v in indices.values():
            assert set(v) == {"S1", "S1_ci95", "ST", "ST_ci95"}
            assert v["S1_ci95"][0] <= v["S1"] <= v["S1_ci95"][1]
            assert v["ST_ci95"][0] <= v["ST"] <= v["ST_ci95"][1]
        lo, hi = indices["controller.accel_tau"]["ST_ci95"]
        assert lo <= 0 <= hi and indices["controller.accel_tau"]["ST"] < 0.05
    assert (out / "sobol.png").stat().st_size > 1000
    assert len((out / "sobol_points.csv").read_text().splitlines()) == 48 + 1


def test_a_poor_chaos_is_flagged():
    from fracjoint.sim.studies.uq import sobol_text, surrogate_summary

    fits = {"e_max": {"degree": 3, "terms": 286, "q2": 0.999, "indices": {}},
            "disk_margin": {"degree": 1, "terms": 11, "q2": 0.72, "indices": {}}}
    surrogate, warnings = surrogate_summary(fits)
    assert surrogate["disk_margin"] == {"degree": 1, "terms": 11, "q2": 0.72}
    assert len(warnings) == 1 and warnings[0].startswith("disk_margin: Q2 = 0.720 < 0.9")
    text = sobol_text({"outputs": {}, "skipped": {}, "method": "pce",
                       "surrogate": surrogate, "warnings": warnings})
    assert "Warning: disk_margin" in text and "e_max degree 3, 286 terms, Q² 0.9990" in text


@pytest.mark.needs_cc
def test_rare_command_writes_its_schema_and_a_scenario_that_fails(tmp_path, capsys):
    out, report = _run(["--rare", "e_max>0.1", "--samples", "40", "--seed", "2"], tmp_path,
                       capsys)
    assert report.pop("wall_s") > 0
    assert report == json.loads((out / "rare.json").read_text())
    assert set(report) == {"event", "estimate", "cov", "runs", "method", "design_point",
                           "scenario_file"}
    assert report["event"] == "e_max>0.1" and "subset simulation" in report["method"]
    assert 0 < report["estimate"] <= 1 and report["runs"] >= 40
    sc = load_scenario(out / report["scenario_file"])
    for key, value in report["design_point"].items():
        assert sc.value(key) == pytest.approx(value)
    assert simulate(sc, backend="compiled").metrics["e_max"] > 0.1


@pytest.mark.needs_cc
def test_epsilon_delta_passes_or_fails(tmp_path, capsys):
    out, report = _run(["--epsilon", "0.5", "--delta", "0.1", "--event", "e_max>100"],
                       tmp_path, capsys)
    assert report["samples"] == math.ceil(math.log(10) / 0.5) == 5
    assert report["passed"] and report["failures"] == 0
    assert report == json.loads((out / "robustness.json").read_text())
    assert "<= 0.4605" in report["statement"] and "confidence 0.9" in report["statement"]
    _, report = _run(["--samples", "3", "--delta", "0.1", "--event", "e_max>0"], tmp_path,
                     capsys, code=1)
    assert not report["passed"] and report["failures"] == 3 and report["samples"] == 3


@pytest.mark.parametrize(("args", "named"), [
    (["--sobol", "3"], "--sobol"),
    (["--sobol", "4", "--rare", "e_max>1"], "--rare"),
    (["--sobol", "4", "--samples", "10"], "--samples"),
    (["--sobol", "4", "--resume"], "--resume"),
    (["--sobol", "8", "--sobol-method", "pce"], "--sobol"),  # 2 keys: at least 9 runs
    (["--sobol", "16", "--sobol-method", "sobol"], "--sobol-method"),
    (["--samples", "5", "--sobol-method", "pce"], "--sobol-method"),
    (["--rare", "e_max"], "--rare"),
    (["--rare", "diverged"], "--rare"),
    (["--rare", "e_max>1", "--linear-only"], "--linear-only"),
    (["--epsilon", "0.1"], "--delta"),
    (["--epsilon", "0", "--delta", "0.1"], "--epsilon"),
    (["--epsilon", "0.1", "--delta", "1.5"], "--delta"),
    (["--epsilon", "0.1", "--delta", "0.1", "--samples", "5"], "--epsilon"),
    (["--epsilon", "0.1", "--delta", "0.1", "--event", "e_rms>>1"], "--event"),
    (["--event", "unstable", "--samples", "5"], "--event"),
    ([], "--samples"),
])
def test_bad_input_exits_2_naming_the_flag(tmp_path, capsys, args, named):
    out = tmp_path / "uq"
    assert main(["montecarlo", *KEYS, *FAST, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and err.count("\n") == 1
    assert not any(out.iterdir()) if out.exists() else True


def test_sobol_without_salib_exits_3(monkeypatch, capsys, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "SALib", None)
    assert main(["montecarlo", *KEYS, *FAST, "--sobol", "4", "--out", str(tmp_path)]) == 3
    assert "pip install 'fracjoint[uq]'" in capsys.readouterr().err


def test_distributions_map_standard_normal_coordinates():
    """from_normal is each distribution's quantile function at Φ(z)."""
    u, n, ln = parse_distributions({"uniform": ["model.scale.m=0.5:1.5"],
                                    "normal": ["controller.Kp=0.1:0.01"],
                                    "lognormal": ["controller.Ki=0.5:0.2"]})
    z = np.array([-2.0, 0.0, 1.3])
    assert u.from_normal(z) == pytest.approx(0.5 + norm.cdf(z))
    assert n.from_normal(z) == pytest.approx(norm(0.1, 0.01).ppf(norm.cdf(z)))
    assert ln.from_normal(z) == pytest.approx(0.5 * np.exp(0.2 * z))


@pytest.mark.slow
@pytest.mark.needs_cc
def test_rare_estimate_agrees_with_plain_monte_carlo_at_one_percent(tmp_path):
    """e_max > 0.163 rad (the 99% quantile of the two-key study at T = 0.5 s): subset
    simulation and 3000 plain samples agree within their intervals."""
    from fracjoint.sim.analysis.montecarlo import Study
    from fracjoint.sim.studies.uq import rare_study, robustness_study

    sc = load_scenario(overrides=["simulation.T=0.5", 'operator.method="oustaloup"'])
    dists = parse_distributions({"uniform": [KEYS[1]], "lognormal": [KEYS[3]]})
    event = uq.parse_event("e_max>0.163", "--rare", continuous=True)
    rare = rare_study(sc, dists, event, 500, 4, tmp_path / "rare", workers=2, progress=False)
    plain = robustness_study(Study(sc, dists, 9), event, 3000, 0.05, tmp_path / "plain",
                             workers=2, progress=False)
    lo, hi = plain["p_event"]["ci95"]
    assert 0.003 < plain["p_event"]["estimate"] < 0.03  # the event is at about 1e-2
    est, cov = rare["estimate"], rare["cov"]
    assert est * (1 - 2 * cov) <= hi and est * (1 + 2 * cov) >= lo, (est, cov, lo, hi)
    assert rare["runs"] < 1500 and 0 < cov < 0.5


@pytest.mark.needs_cc
def test_a_dask_cluster_gives_the_local_indices_and_estimate(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    pytest.importorskip("SALib")
    runs = [["--sobol", "2"], ["--rare", "e_max>0.1", "--samples", "20", "--seed", "2"]]
    local = [_run([*args, "--workers", "1"], tmp_path / f"l{i}", capsys)[1]
             for i, args in enumerate(runs)]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as lc:
        remote = [_run([*args, "--scheduler", lc.scheduler_address], tmp_path / f"r{i}",
                       capsys)[1] for i, args in enumerate(runs)]
    for a, b in zip(local, remote, strict=True):
        a.pop("wall_s"), b.pop("wall_s")
        assert a == b
