"""Monte Carlo studies: distributions, per-sample seeds, verdicts, intervals, resume."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.stats import binomtest

from fracjoint.sim.analysis import montecarlo as mc
from fracjoint.sim.analysis.stability import check
from fracjoint.sim.cli import main
from fracjoint.sim.cli.syntax import parse_distributions
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

ESTIMATES = "controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K"
STUDY = ["--uniform", f"{ESTIMATES}=0.2:1.8", "--lognormal", "model.scale.m=1:0.25",
         "--set", "simulation.T=2", "--set", 'operator.method="oustaloup"']


def _study(linear_only=False, seed=3):
    sc = load_scenario(overrides=["simulation.T=2", 'operator.method="oustaloup"'])
    dists = parse_distributions({"uniform": [f"{ESTIMATES}=0.2:1.8"],
                                    "lognormal": ["model.scale.m=1:0.25"]})
    return mc.Study(sc, dists, seed, linear_only)


@pytest.mark.parametrize("n", [1, 7, 40, 1000])
def test_clopper_pearson_matches_scipy(n):
    for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
        if 0 <= k <= n:
            ci = binomtest(k, n).proportion_ci(0.95, method="exact")
            lo, hi = mc.clopper_pearson(k, n)
            assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high,
                                                                                 abs=1e-12)


@pytest.mark.parametrize(("flag", "text", "key"), [
    ("--normal", "controller.Kp=0.1:-0.01", "controller.Kp"),
    ("--normal", "controller.Kp=0.1:0", "controller.Kp"),
    ("--uniform", "controller.Ki=0.5:0.5", "controller.Ki"),
    ("--uniform", "controller.Ki=0.9:0.2", "controller.Ki"),
    ("--lognormal", "controller.K1=-1:0.2", "controller.K1"),
    ("--uniform", "controller.Kq=0.1:0.2", "controller.Kq"),
    ("--uniform", "controller.Kp+controller.nope=0.1:0.2", "controller.nope"),
    ("--uniform", "controller.Kp=a:b", "controller.Kp"),
])
def test_bad_distributions_exit_2_naming_the_key(tmp_path, capsys, flag, text, key):
    out = tmp_path / "mc"
    assert main(["montecarlo", "--samples", "5", flag, text, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert key in err and flag in err and "Traceback" not in err and err.count("\n") == 1
    assert not out.exists()


def test_a_draw_the_scenario_rejects_is_bad_input_before_anything_is_written(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    out = tmp_path / "mc"
    assert main(["montecarlo", "--samples", "200", "--normal", "controller.Kp=0.1:0.2",
                 "--linear-only", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "controller.Kp" in err and "sample" in err and "positive" in err
    assert not out.exists()
    assert main(["montecarlo", "--samples", "5", "--uniform", "controller.Kp=0.1:0.2",
                 "--normal", "controller.Kp=0.1:0.01", "--out", str(out)]) == 2
    assert "one distribution only" in capsys.readouterr().err


def test_samples_are_their_own_and_independent_of_chunks():
    study = _study(linear_only=True)
    seeds = [mc.sample_seed(study.seed, i) for i in range(50)]
    assert len(set(seeds)) == 50 and mc.sample_seed(4, 0) != seeds[0]
    values = np.array([mc.draw(study.distributions, s) for s in seeds])
    assert values[:, 0].min() >= 0.2 and values[:, 0].max() < 1.8
    assert np.all(values[:, 1] > 0)
    rows = mc.evaluate_chunk(study, [7, 2])
    assert rows == [mc.evaluate(study, 7), mc.evaluate(study, 2)]
    assert rows[0]["seed"] == seeds[7] and rows[0][ESTIMATES] == values[7, 0]


def test_uniform_and_lognormal_draws_have_their_distributions():
    from scipy.stats import kstest

    d = parse_distributions({"uniform": ["controller.Kp=0.1:0.3"],
                             "lognormal": ["controller.Ki=0.5:0.4"],
                             "normal": ["trajectory.radius=0.2:0.01"]})
    assert [x.kind for x in d] == ["uniform", "normal", "lognormal"]  # in this order
    x = np.array([mc.draw(d, mc.sample_seed(11, i)) for i in range(4000)])
    assert kstest(x[:, 0], "uniform", args=(0.1, 0.2)).pvalue > 1e-3
    assert kstest((x[:, 1] - 0.2) / 0.01, "norm").pvalue > 1e-3
    assert kstest(np.log(x[:, 2] / 0.5) / 0.4, "norm").pvalue > 1e-3


@pytest.mark.needs_cc
def test_a_sample_row_is_the_stability_check_and_a_simulation():
    study = _study()
    for i in range(3):
        row = mc.evaluate(study, i)
        sc = study.sample(i)[2]
        report = check(sc)
        margins = [j["phase_margin_deg"] for j in report["decoupled"]
                   if j["phase_margin_deg"] is not None]
        assert row["mimo_stable"] == report["stable"]
        assert row["unstable_roots"] == report["mimo"]["unstable_roots"]
        assert row["min_phase_margin_deg"] == pytest.approx(min(margins), rel=1e-9)
        m = simulate(sc, "compiled", progress=False).metrics
        assert {k: row[k] for k in mc.SIM_COLUMNS} == {k: m[k] for k in mc.SIM_COLUMNS}


def _read(path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


@pytest.mark.needs_cc
def test_study_writes_table_summary_and_figures(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    out = tmp_path / "mc"
    assert main(["montecarlo", "--samples", "24", *STUDY, "--seed", "3", "--out", str(out),
                 "--json", "--workers", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    table = _read(out / "samples.parquet")
    cols = {name: table.column(name).to_numpy() for name in table.column_names}
    assert list(cols["index"]) == list(range(24))
    expected = mc.evaluate_chunk(_study(), [0, 23])
    for row in expected:
        got = {name: cols[name][row["index"]].item() for name in row}
        assert got == row
    unstable = int((~cols["mimo_stable"]).sum())
    assert summary["p_unstable"]["count"] == unstable
    assert summary["p_unstable"]["ci95"] == list(mc.clopper_pearson(unstable, 24))
    assert summary["p_diverged"]["count"] == int(cols["diverged"].sum())
    assert summary["quantiles"]["e_max"]["q50"] == float(np.quantile(cols["e_max"], 0.5))
    agree = (~cols["mimo_stable"]) == cols["diverged"]
    assert summary["agreement"]["rate"] == float(agree.mean())
    assert summary == json.loads((out / "summary.json").read_text())
    assert set(summary["figures"]) == {"histograms.png", "e_max_vs_estimates_Jm_estimates_Bm_"
                                       "estimates_K.png", "e_max_vs_scale_m.png"}
    for name in summary["figures"]:
        assert (out / name).stat().st_size > 1000
    # an existing study is not overwritten, and a different one is not resumed
    assert main(["montecarlo", "--samples", "24", *STUDY, "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["montecarlo", "--samples", "24", *STUDY, "--seed", "4", "--out", str(out),
                 "--resume"]) == 2
    assert "seed" in capsys.readouterr().err
    before = (out / "samples.parquet").read_bytes()
    assert main(["montecarlo", "--samples", "24", *STUDY, "--seed", "3", "--out", str(out),
                 "--resume", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["computed"] == 0 and again["resumed"] == 24
    assert (out / "samples.parquet").read_bytes() == before


def test_linear_only_study(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    out = tmp_path / "mc"
    assert main(["montecarlo", "--samples", "6", *STUDY, "--linear-only", "--out", str(out),
                 "--json", "--workers", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["p_diverged"] is None and summary["agreement"] is None
    assert "e_max" not in _read(out / "samples.parquet").column_names
    assert "min_phase_margin_deg_vs_scale_m.png" in summary["figures"]


def test_montecarlo_without_pyarrow_exits_3(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert main(["montecarlo", "--samples", "2", *STUDY, "--out", str(tmp_path)]) == 3
    assert "pip install 'fracjoint[dask]'" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.needs_cc
def test_a_killed_study_resumes_to_the_same_table(tmp_path):
    """Killed (SIGKILL) once the table holds some samples, then --resume: the same
    samples.parquet, bytes and all, as an uninterrupted run, computing only the rest.
    Enough samples that the study runs on for seconds after its first write (with 160 it
    could finish within the poll's 50 ms)."""
    pytest.importorskip("pyarrow")
    samples = 1000
    args = ["montecarlo", "--samples", str(samples), *STUDY, "--seed", "5", "--json"]
    cli = [sys.executable, "-m", "fracjoint.sim.cli"]
    whole, part = tmp_path / "whole", tmp_path / "part"
    subprocess.run([*cli, *args, "--out", str(whole)], check=True, capture_output=True)
    proc = subprocess.Popen([*cli, *args, "--out", str(part)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        end = time.monotonic() + 300
        while not (part / "samples.parquet").exists() and proc.poll() is None:
            assert time.monotonic() < end, "no samples.parquet"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the study and its worker processes
        proc.wait(timeout=60)
    done = _read(part / "samples.parquet").num_rows
    assert 0 < done < samples
    assert not (part / "summary.json").exists()
    resumed = subprocess.run([*cli, *args, "--out", str(part), "--resume"], check=True,
                             capture_output=True, text=True)
    summary = json.loads(resumed.stdout)
    assert summary["computed"] == samples - done and summary["resumed"] == done
    a, b = _read(whole / "samples.parquet"), _read(part / "samples.parquet")
    assert a.equals(b, check_metadata=True)
    assert (whole / "samples.parquet").read_bytes() == (part / "samples.parquet").read_bytes()
    assert not math.isnan(summary["p_unstable"]["estimate"])
