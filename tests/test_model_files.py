"""Model-file validation: every rule has a malformed file, checked through the CLI."""

import subprocess
import sys

import pytest

from fracjoint.derive import load_model, packaged_model_path
from fracjoint.sim.cli import main

GOOD = packaged_model_path().read_text()


def _edit(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


# (id, file text, key named in the message, words of the expectation)
CASES = [
    ("missing-top", _edit('name = "two_link_paper"', ""), "name", "missing"),
    ("missing-link-key", _edit("m  = [0.5, 0.5]", ""), "links.m", "missing"),
    ("missing-actuator-key", _edit("R     = [1.0, 1.0]", ""), "actuators.R", "missing"),
    ("missing-table", GOOD[: GOOD.index("[actuators]")], "actuators", "missing"),
    ("unknown-top", _edit("gravity = 9.81", "gravity = 9.81\ncolour = 'red'"), "colour",
     "known key"),
    ("unknown-link-key", _edit("m  = [0.5, 0.5]", "m  = [0.5, 0.5]\nmass = [1, 1]"), "links.mass",
     "known key"),
    ("unknown-actuator-key", _edit("kb    = [1.0, 1.0]", "kb    = [1.0, 1.0]\nkt = [1, 1]"),
     "actuators.kt", "known key"),
    ("table-type", GOOD[: GOOD.index("[actuators]")].replace("gravity = 9.81", "gravity = 9.81\n"
     "actuators = 3"), "actuators", "a table"),
    ("name-type", _edit('name = "two_link_paper"', "name = 3"), "name", "non-empty string"),
    ("gravity-type", _edit("gravity = 9.81", 'gravity = "9.81"'), "gravity", "finite"),
    ("gravity-negative", _edit("gravity = 9.81", "gravity = -9.81"), "gravity", "nonnegative"),
    ("list-type", _edit("l  = [0.75, 0.75]", 'l  = "0.75"'), "links.l", "non-empty list"),
    ("empty-chain", _edit("l  = [0.75, 0.75]", "l  = []"), "links.l", "non-empty list"),
    ("element-type", _edit("Jm    = [0.02, 0.01]", 'Jm    = [0.02, "x"]'), "actuators.Jm[1]",
     "finite positive number"),
    ("element-bool", _edit("Jm    = [0.02, 0.01]", "Jm    = [0.02, true]"), "actuators.Jm[1]",
     "finite positive number"),
    ("length-actuator", _edit("Jm    = [0.02, 0.01]", "Jm    = [0.02]"), "actuators.Jm",
     "list of 2"),
    ("length-link", _edit("lc = [0.375, 0.375]", "lc = [0.375, 0.375, 0.3]"), "links.lc",
     "list of 2"),
    ("mass-zero", _edit("m  = [0.5, 0.5]", "m  = [0.5, 0.0]"), "links.m[1]", "positive"),
    ("inertia-negative", _edit("I  = [0.0234, 0.0234]", "I  = [-0.0234, 0.0234]"), "links.I[0]",
     "positive"),
    ("length-zero", _edit("l  = [0.75, 0.75]", "l  = [0.75, 0]"), "links.l[1]", "positive"),
    ("rotor-inertia-zero", _edit("Jm    = [0.02, 0.01]", "Jm    = [0.0, 0.01]"),
     "actuators.Jm[0]", "positive"),
    ("stiffness-zero", _edit("K     = [1000.0, 1000.0]", "K     = [1000.0, 0.0]"),
     "actuators.K[1]", "positive"),
    ("resistance-negative", _edit("R     = [1.0, 1.0]", "R     = [-1.0, 1.0]"), "actuators.R[0]",
     "positive"),
    ("inductance-zero", _edit("L     = [0.025, 0.025]", "L     = [0.025, 0]"), "actuators.L[1]",
     "positive"),
    ("km-zero", _edit("km    = [10.0, 10.0]", "km    = [0.0, 10.0]"), "actuators.km[0]",
     "positive"),
    ("damping-negative", _edit("Bm    = [5.0, 4.0]", "Bm    = [5.0, -4.0]"), "actuators.Bm[1]",
     "nonnegative"),
    ("backemf-negative", _edit("kb    = [1.0, 1.0]", "kb    = [-1.0, 1.0]"), "actuators.kb[0]",
     "nonnegative"),
    ("vmax-zero", _edit("v_max = [24.0, 24.0]", "v_max = [24.0, 0.0]"), "actuators.v_max[1]",
     "positive"),
    ("non-finite", _edit("K     = [1000.0, 1000.0]", "K     = [inf, 1000.0]"), "actuators.K[0]",
     "finite"),
    ("nan", _edit("m  = [0.5, 0.5]", "m  = [nan, 0.5]"), "links.m[0]", "finite"),
    ("lc-above-l", _edit("lc = [0.375, 0.375]", "lc = [0.375, 0.8]"), "links.lc[1]",
     "[0, l[1]]"),
    ("lc-negative", _edit("lc = [0.375, 0.375]", "lc = [-0.1, 0.375]"), "links.lc[0]",
     "nonnegative"),
    ("syntax", _edit("[links]", "[links"), "(syntax)", "valid TOML"),
]


@pytest.mark.parametrize(("text", "key", "expected"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_malformed_model_file(tmp_path, capsys, text, key, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["derive", "--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and f"{key}: expected" in err and expected in err
    assert "Traceback" not in err


def test_missing_file(tmp_path, capsys):
    assert main(["derive", "--model", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml: (file): expected an existing TOML file" in capsys.readouterr().err


def test_console_script_reports_without_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(_edit("m  = [0.5, 0.5]", "m  = [0.5, -1]"))
    run = subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", "derive", "--model",
                          str(path)], capture_output=True, text=True)
    assert run.returncode == 2
    assert "links.m[1]: expected a finite positive number, got -1" in run.stderr
    assert "Traceback" not in run.stderr and run.stdout == ""


def test_packaged_models_load():
    two = load_model()
    assert two.n == 2 and two.params().size == 23 and two.Jm == (0.02, 0.01)
    three = load_model(packaged_model_path("three_link"))
    assert three.n == 3 and three.params().size == 34
