"""Property-based: whatever model table, scenario table or --set/--sweep/--box string a user
writes, the command line answers exit 0, or exit 2 with one line; never a traceback."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fracjoint.derive.errors import InputError
from fracjoint.derive.model import packaged_model_path
from fracjoint.derive.tomlfile import read_toml
from fracjoint.sim.cli import main
from fracjoint.sim.core.io import toml_text
from fracjoint.sim.core.scenario import KEYS, PAPER_SCENARIO, load_scenario

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])
SHORT = ["--set", "simulation.T=0.004", "--set", "simulation.dt=0.001"]  # 4 steps
# Keys whose valid values may make a run long (steps, memory): left to the tests of resources.
SLOW_KEYS = {"simulation.T", "simulation.dt", "simulation.record_every", "operator.order",
             "operator.memory", "operator.horizon", "operator.tolerance"}

numbers = st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, 1, -1, 0.5, 1e-300, 1e300, 2]))
leaves = st.one_of(numbers, st.booleans(), st.text(max_size=8),
                   st.lists(numbers, max_size=4))
toml_values = st.one_of(
    numbers.map(lambda v: repr(v) if isinstance(v, float) else str(v)),
    st.sampled_from(['"gl"', '"integer"', "[1, 2]", "[0.1, -0.2]", "true", "[]", '"x"', "{}",
                     "[1e308, 1e308]", "nan", "-inf"]),
    st.text(max_size=12))


def _answer(capsys, code: int) -> None:
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err, captured.err
    assert code in (0, 2), (code, captured.err)
    if code == 2:
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and ": error: " in lines[0], captured.err


def _run(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as exc:
        return exc.code


def _mutated(table: dict, draw, depth: int = 0) -> dict:
    """A table with some leaves replaced, removed or added."""
    out = {}
    for key, value in table.items():
        action = draw(st.sampled_from(["keep"] * 6 + ["drop", "replace"]))
        if action == "drop":
            continue
        if isinstance(value, dict):
            out[key] = _mutated(value, draw, depth + 1)
        else:
            out[key] = draw(leaves) if action == "replace" else value
    if draw(st.booleans()) and draw(st.booleans()):
        out[draw(st.sampled_from(["extra", "l", "m", "kind"]))] = draw(leaves)
    return out


def _toml(table: dict) -> str:
    try:
        return toml_text(table)  # floats as repr: nan and inf are TOML too
    except TypeError:  # a value TOML cannot hold (a table in a list)
        return ""


@st.composite
def model_tables(draw) -> str:
    base = read_toml(packaged_model_path("two_link_paper"))
    return _toml(_mutated(base, draw))


@SETTINGS
@given(text=model_tables())
def test_any_model_table(tmp_path, capsys, text):
    path = tmp_path / "model.toml"
    path.write_text(text)
    _answer(capsys, _run(["derive", "--model", str(path), "--at", "0.1,-0.2", "--json"]))


@st.composite
def scenario_tables(draw) -> str:
    base = read_toml(PAPER_SCENARIO)
    base.pop("model", None)  # the packaged model, found from this folder
    table = _mutated(base, draw)
    for key in SLOW_KEYS:  # a valid long run is not what this is about
        section, leaf = key.split(".")
        if isinstance(table.get(section), dict):
            table[section].pop(leaf, None)
    return _toml(table)


@SETTINGS
@given(text=scenario_tables())
def test_any_scenario_table(tmp_path, capsys, text):
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    _answer(capsys, _run(["simulate", "--scenario", str(path), *SHORT, "--json"]))


keys = st.one_of(st.sampled_from(sorted(set(KEYS) - SLOW_KEYS)), st.text(max_size=15),
                 st.sampled_from(["controller.kp", "controler.Ki", "simulation", ".", "=",
                                  "controller.estimates", "model.scale"]))


@SETTINGS
@given(key=keys, value=toml_values, sep=st.sampled_from(["=", "", "==", " = "]))
def test_any_set_string(capsys, key, value, sep):
    _answer(capsys, _run(["simulate", "--set", f"{key}{sep}{value}", *SHORT, "--json"]))


counts = st.one_of(st.sampled_from(["1", "2", "0", "-1", "1e3", "x", "", "1000000000000"]),
                   st.integers(-3, 10**13).map(str))
ends = st.one_of(st.sampled_from(["0.1", "-1", "nan", "inf", "", "a", "1e400"]),
                 st.floats(-10, 10, allow_nan=False).map(repr))


@SETTINGS
@given(key=st.sampled_from(["controller.Kp", "controller.Ki", "controller.lambda1",
                            "controller.kind", "nosuch.key", "controller.estimates.Jm"]),
       lo=ends, hi=ends, n=counts, form=st.sampled_from(["range", "list", "short", "empty"]))
def test_any_sweep_string(capsys, key, lo, hi, n, form):
    spec = {"range": f"{lo}:{hi}:{n}", "list": f"{lo},{hi}", "short": f"{lo}:{hi}",
            "empty": ""}[form]
    if form == "range" and n.isdigit() and 2 < int(n) <= 100_000:
        n = "2"  # a valid grid runs: two runs are enough to show it
        spec = f"{lo}:{hi}:{n}"
    _answer(capsys, _run(["simulate", "--sweep", f"{key}={spec}", "--workers", "1", *SHORT,
                          "--json"]))


@SETTINGS
@given(texts=st.lists(st.builds(lambda k, lo, hi, sep: f"{k}={lo}{sep}{hi}",
                                st.one_of(st.sampled_from(["controller.estimates.Jm",
                                                           "model.scale.m",
                                                           "controller.estimates.K+"
                                                           "controller.estimates.Bm",
                                                           "controller.Kp", "x", ""]),
                                          st.text(max_size=10)),
                                ends, ends, st.sampled_from([":", ",", "", "::"])),
                      max_size=3))
def test_any_box_string(texts):
    """What `tune --box` reads: a box, or one InputError line naming the range or key."""
    from fracjoint.sim.analysis.uncertainty import make_box

    scenario = load_scenario()
    try:
        box = make_box(texts, "--box", scenario)
    except InputError as exc:
        assert "\n" not in str(exc)
    else:
        assert len(box.ranges) == len(texts)


@pytest.mark.parametrize("args", [
    ["--set", 'operator.method="gl-short"', "--set", "operator.memory=1e308"],
    ["--set", 'operator.method="gl-soe"', "--set", "operator.horizon=1e300"],
    ["--set", "simulation.record_every=1000000000000000000000"],
])
def test_values_found_by_the_properties(capsys, args):
    """Huge memory, horizon and decimation used to end in OverflowError, TypeError and
    IndexError tracebacks."""
    _answer(capsys, _run(["simulate", *SHORT, *args, "--json"]))
