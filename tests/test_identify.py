"""Identification from logs: recovery of a simulated truth, interval coverage over noise
seeds, an unidentifiable setup named, and bad logs (exit 2 naming the column)."""

import numpy as np
import pytest

from fracjoint.derive.model import load_model
from fracjoint.sim.analysis.experiment import Experiment, run_experiment
from fracjoint.sim.analysis.identify import identify, parse_params
from fracjoint.sim.cli.main import main
from fracjoint.sim.core.io import write_csv
from fracjoint.sim.core.logs import Log, read_log

ACTUATORS = ["Jm", "Bm", "K", "km", "R", "L", "kb"]
# The "true" robot: every actuator value of the model file off by 10-30%.
FACTORS = {"Jm": (1.3, 0.8), "Bm": (0.7, 1.2), "K": (1.25, 0.85), "km": (0.9, 1.1),
           "R": (1.2, 0.9), "L": (0.8, 1.3), "kb": (1.1, 0.75)}
NOISE = {"q": 1e-4, "theta": 1e-4, "i": 1e-2}


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.fixture(scope="module")
def truth(model):
    return model.replace(**{k: np.array(getattr(model, k)) * f for k, f in FACTORS.items()})


def as_log(columns: dict) -> Log:
    n = sum(k.startswith("u_") for k in columns)
    return Log("test", columns["t"], np.column_stack([columns[f"u_{j + 1}"] for j in range(n)]),
               {k: v for k, v in columns.items() if k != "t" and not k.startswith("u_")})


def true_values(truth, params) -> np.ndarray:
    return np.array([getattr(truth, p.key)[p.joint] for p in params])


@pytest.mark.needs_cc  # the fit compiles its step
def test_noise_free_recovery(model, truth):
    """Exact data from the perturbed robot: all 14 actuator values to 1e-6 relative,
    starting from the model file's values."""
    log = as_log(run_experiment(Experiment(T=1.0, noise={}), truth))
    params = parse_params(model, ACTUATORS)
    result = identify(model, [log], params)
    err = np.abs(result.estimate / true_values(truth, params) - 1)
    assert err.max() < 1e-6, dict(zip([p.name for p in params], err, strict=True))
    assert result.identifiable and not result.warnings()


@pytest.mark.needs_cc  # the fit compiles its step
def test_recovery_from_a_start_far_off(model, truth):
    """The model file's K, Jm and R a factor 4-6 from the truth (both ways): multiple shooting
    on the measured states still reaches the truth from this one start."""
    far = model.replace(K=np.array([5000.0, 200.0]), Jm=np.array([0.1, 0.002]),
                        R=np.array([4.0, 0.25]))
    log = as_log(run_experiment(Experiment(T=0.5, noise={}), truth))
    params = parse_params(far, ACTUATORS)
    result = identify(far, [log], params)
    err = np.abs(result.estimate / true_values(truth, params) - 1)
    assert err.max() < 1e-6, dict(zip([p.name for p in params], err, strict=True))


def coverage(model, truth, seeds):
    """Per seed: whether each parameter's 95% interval holds the truth, and its z-score."""
    params = parse_params(model, ACTUATORS)
    tv = true_values(truth, params)
    hits, z = [], []
    for seed in seeds:
        log = as_log(run_experiment(Experiment(T=1.0, noise=NOISE, seed=seed), truth))
        r = identify(model, [log], params)
        lo, hi = r.ci95().T
        hits.append((lo <= tv) & (tv <= hi))
        z.append(np.log(r.estimate / tv) / r.sd_log)
        for c, sd in r.noise.items():  # the noise SD is estimated, not assumed
            assert sd == pytest.approx(NOISE[c.split("_")[0]], rel=0.15)
    return np.array(hits), np.array(z)


@pytest.mark.needs_cc  # the fit compiles its step
def test_interval_coverage_few_seeds(model, truth):
    """4 seeds x 14 parameters: at least 50 of the 56 intervals cover (95% expected)."""
    hits, _ = coverage(model, truth, range(4))
    assert hits.sum() >= 50, hits.sum(axis=0)


@pytest.mark.slow
@pytest.mark.needs_cc  # the fit compiles its step
def test_interval_coverage_20_seeds(model, truth):
    """20 seeds x 14 parameters: at least 90% of the 280 intervals cover (95% expected;
    266 +- 3.6), each parameter in at least 15 of 20. (With 14 parameters,
    one at 16 of 20 is a 1-in-5 event for exact intervals: the issue's 17 for each is not
    asserted.) Unbiased within the standard error: every mean z-score below 1."""
    hits, z = coverage(model, truth, range(100, 120))
    assert hits.sum() >= 252 and np.all(hits.sum(axis=0) >= 15), hits.sum(axis=0)
    assert np.all(np.abs(z.mean(axis=0)) < 1), z.mean(axis=0)


@pytest.mark.needs_cc  # the fit compiles its step
def test_unidentifiable_without_current(model, truth):
    """No current measured, km, R, L and kb free: i -> i/c with (km, R, L) -> c (km, R, L)
    leaves every output unchanged, so one direction per joint is named, kb in none."""
    log = as_log(run_experiment(Experiment(T=0.5, noise={}, measure=("q", "theta")), truth))
    result = identify(model, [log], parse_params(model, ["km", "R", "L", "kb"]))
    assert not result.identifiable and len(result.nullspace) == 2
    named = {k for d in result.nullspace for k in d}
    assert named == {f"actuators.{k}[{j}]" for k in ("km", "R", "L") for j in (0, 1)}
    for d in result.nullspace:  # equal log-weights on km, R and L of each joint
        for j in (0, 1):
            c = [d[f"actuators.{k}[{j}]"] for k in ("km", "R", "L")]
            assert np.ptp(c) < 1e-3 * np.abs(c).max(), d
    assert any("not identifiable" in w and "km[0]" in w for w in result.warnings())
    assert np.all(np.isnan(result.sd_log[:6])) and np.all(np.isfinite(result.sd_log[6:]))


@pytest.fixture(scope="module")
def good_log(tmp_path_factory, truth):
    path = tmp_path_factory.mktemp("logs") / "log.csv"
    write_csv(path, run_experiment(Experiment(T=0.1), truth))
    return path


def broken(tmp_path, good_log, edit) -> str:
    lines = good_log.read_text().splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    header, rows = edit(header, rows)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
    return str(path)


def set_cell(col, row, value):
    def edit(header, rows):
        rows[row][header.index(col)] = value
        return header, rows
    return edit


def drop(prefix):
    def edit(header, rows):
        keep = [k for k, h in enumerate(header) if not h.startswith(prefix)]
        return [header[k] for k in keep], [[r[k] for k in keep] for r in rows]
    return edit


def rename(old, new):
    def edit(header, rows):
        return [new if h == old else h for h in header], rows
    return edit


@pytest.mark.parametrize("edit, names", [
    (set_cell("theta_2", 7, "nan"), "theta_2 (line 9)"),
    (set_cell("t", 20, "0.0205"), "t (line 22)"),
    (drop("u_2"), "u_2"),
    (drop(("q_", "theta_", "i_")), "columns"),
    (rename("i_2", "i_3"), "i_3"),
    (lambda header, rows: (header, rows[:20]), "t (line 21)"),  # 19 ms < L/R = 25 ms
])
def test_bad_logs_exit_2(tmp_path, good_log, capsys, edit, names):
    path = broken(tmp_path, good_log, edit)
    assert main(["identify", "--data", path]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and path in err and f": {names}: expected" in err, err


@pytest.mark.needs_cc  # the fit compiles its step
def test_log_round_trip_and_outputs(tmp_path, good_log, truth):
    """A written log reads back as simulated; identify's files load as a model and a
    scenario whose box tune accepts."""
    from fracjoint.sim.analysis.uncertainty import make_box
    from fracjoint.sim.core.scenario import load_scenario

    log = read_log(good_log, truth.n)
    assert log.u.shape == (101, 2) and set(log.measured) == {"q_1", "q_2", "theta_1",
                                                             "theta_2", "i_1", "i_2"}
    out = tmp_path / "out"
    assert main(["identify", "--data", str(good_log), "--free", "K,km",
                 "--fixed", "L=0.025", "--out", str(out)]) == 0
    identified = load_model(out / "identified.toml")
    assert identified.n == 2 and identified.L == (0.025, 0.025)
    scenario = load_scenario(out / "uncertainty.toml")
    assert scenario.model.K == identified.K
    assert make_box(scenario.value("robust.box"), "test", scenario).dim == 2
    report = (out / "report.md").read_text()  # every free parameter, every figure
    assert all(f"| actuators.{k}[{j}] |" in report for k in ("K", "km") for j in (0, 1))
    assert all(f"]({f})" in report and (out / f).stat().st_size > 5000
               for f in ("fit.png", "residuals.png", "intervals.png"))



@pytest.mark.needs_cc  # the fit compiles its step
def test_profile_likelihood_agrees_with_the_fisher_interval(model):
    """Joint 1's K and Jm free, the rest of the model right, a noisy log: at each end of K's
    Fisher 95% interval the profile likelihood (Jm and the initial state refitted, the noise
    SDs estimated: -2 log L = Σ n_c log SSE_c) has risen by chi-square(1) 3.84 within 30%,
    so the profile interval's half-widths are the Fisher ones within about 14%."""
    from fracjoint.sim.analysis.identify import with_values

    both = parse_params(model, ["K[0]", "Jm[0]"])
    truth = with_values(model, both, [1250.0, 0.026])
    log = as_log(run_experiment(Experiment(T=0.5, noise=NOISE, seed=3), truth))
    full = identify(model, [log], both)

    def m2ll(result):
        return sum(y.size * np.log(np.sum((y - fit) ** 2))
                   for trace in result.traces for _, y, fit in trace.values())

    jm = parse_params(model, ["Jm[0]"])
    for end in full.ci95()[0]:
        rise = m2ll(identify(with_values(model, both[:1], [end]), [log], jm)) - m2ll(full)
        assert 0.7 * 3.84 < rise < 1.3 * 3.84, (end, rise)
