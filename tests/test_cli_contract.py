"""The command line in a user's hands: every command answers bad input in one line with exit 2
(never a traceback), stops on Ctrl-C with exit 130, is quiet on a closed pipe, starts without
loading the heavy libraries, and writes files with the user's umask."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest

from fracjoint.sim.cli import main
from fracjoint.sim.cli.main import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "sympy", "matplotlib", "casadi", "dask", "pyarrow", "tqdm")

# Every command (stability by action), with the arguments it needs besides the flag under test.
WALK = {
    ("derive",): [],
    ("operator",): ["--method", "gl", "--alpha", "0.5"],
    ("simulate",): [],
    ("reproduce",): [],
    ("generate",): [],
    ("build",): [],
    ("bench",): [],
    ("stability", "check"): [],
    ("stability", "region"): ["--x", "controller.Ki=1:2:3", "--y", "controller.Kp=1:2:3"],
    ("stability", "sensitivity"): [],
    ("stability", "agreement"): [],
    ("tune",): [],
    ("certify",): ["--rigorous"],
    ("embed",): ["--target", "cortex-m4f"],
    ("export", "fmu"): [],
    ("montecarlo",): ["--samples", "3"],
    ("experiment",): [],
    ("identify",): ["--data", "log.csv"],
}


def _options(words: tuple[str, ...]) -> set[str]:
    """The option strings a (sub)command's parser accepts."""
    parser, _ = build_parser(words[0])
    for word in words:
        action = next(a for a in parser._actions if isinstance(a, type(parser._subparsers
                                                                       ._group_actions[0])))
        parser = action.choices[word]
        if parser._subparsers is None:
            break
    return set(parser._option_string_actions)


def _one_error_line(capsys, code: int, *names: str) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2, captured.err
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


def _run(words, *extra) -> int:
    try:
        return main([*words, *extra])
    except SystemExit as exc:  # argparse's own errors
        return exc.code


def test_the_walk_covers_every_command():
    assert {words[0] for words in WALK} == set(COMMANDS)
    assert {words[1] for words in WALK if words[0] == "stability"} == \
        {"check", "region", "sensitivity", "agreement"}


@pytest.mark.parametrize("words", [w for w in WALK if "--out" in _options(w)], ids=" ".join)
def test_an_unwritable_or_wrong_out_is_one_line_naming_it(words, tmp_path, capsys):
    file = tmp_path / "a_file"
    file.write_text("x")
    # a folder where a file goes
    wrong = tmp_path if words in (("export", "fmu"), ("experiment",)) else file
    for out in ("/proc/fracjoint/out", str(wrong)):
        _one_error_line(capsys, _run(words, *WALK[words], "--out", out), "--out", out)
    assert file.read_text() == "x" and not Path("/proc/fracjoint").exists()


def _input_flag(words: tuple[str, ...]) -> str | None:
    options = _options(words)
    return next((f for f in ("--scenario", "--model", "--generated") if f in options), None)


@pytest.mark.parametrize("words", [w for w in WALK if _input_flag(w)], ids=" ".join)
def test_a_missing_input_file_is_one_line_naming_it(words, tmp_path, capsys):
    options = _options(words)
    flag = _input_flag(words)
    missing = str(tmp_path / "missing.toml")
    out = ["--out", str(tmp_path / ("o.fmu" if words[0] == "export" else "o"))] \
        if "--out" in options else []
    _one_error_line(capsys, _run(words, *WALK[words], *out, flag, missing), missing)


@pytest.mark.parametrize("words", [w for w in WALK if "--set" in _options(w)], ids=" ".join)
def test_a_bad_set_value_is_one_line_naming_the_key(words, tmp_path, capsys):
    options = _options(words)
    out = ["--out", str(tmp_path / ("o.fmu" if words[0] == "export" else "o"))] \
        if "--out" in options else []
    _one_error_line(capsys, _run(words, *WALK[words], *out, "--set", "controller.Kp=oops"),
                    "controller.Kp")
    assert not (tmp_path / "o").exists()


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _as_from_a_shell() -> None:
    """In the child: Ctrl-C's default action, unblocked, as a shell starts a command (a test
    runner's worker may ignore or block SIGINT, and both are inherited across exec)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _interrupt(args: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, float, list]:
    """Start ``fracjoint ARGS``, wait until its worker processes run, send SIGINT to it
    alone (not to its workers), and time how long it takes to end."""
    proc = subprocess.Popen([sys.executable, "-m", "fracjoint.sim.cli", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_from_a_shell)
    deadline = time.monotonic() + 120
    while not _children(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert workers, "the batch never started its workers"
    time.sleep(1.0)  # the workers are busy
    proc.send_signal(signal.SIGINT)
    start = time.monotonic()
    try:
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    return subprocess.CompletedProcess(args, proc.returncode, out, err), \
        time.monotonic() - start, workers


def _gone(pids: list[int]) -> bool:
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z":
                return False
        except OSError:
            pass
    return True


@pytest.mark.slow
def test_ctrl_c_stops_a_sweep_at_once_with_exit_130(tmp_path):
    run, took, workers = _interrupt(["simulate", "--sweep", "controller.Ki=0.1:0.5:400",
                                     "--workers", "2", "--out", str(tmp_path / "sweep")],
                                    tmp_path)
    assert run.returncode == 130, run.stderr
    assert took < 5, took
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in run.stderr
    time.sleep(0.5)
    assert _gone(workers)
    assert not (tmp_path / "sweep" / "sweep.json").exists()


@pytest.mark.slow
def test_ctrl_c_keeps_a_montecarlo_study_for_resume(tmp_path):
    pytest.importorskip("pyarrow", reason="needs the [dask] extra")
    args = ["montecarlo", "--samples", "4000", "--linear-only", "--uniform",
            "controller.estimates.Jm=0.2:1.8", "--workers", "2", "--out", str(tmp_path / "mc")]
    run, took, _ = _interrupt(args, tmp_path)
    assert run.returncode == 130 and took < 5, (run.stderr, took)
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    if (tmp_path / "mc" / "samples.parquet").exists():
        assert "--resume" in run.stderr and "samples.parquet" in run.stderr


def test_a_closed_pipe_is_silent():
    read, write = os.pipe()
    os.close(read)  # the reader is gone before anything is written (`fracjoint derive | head`)
    run = subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", "derive"], stdout=write,
                         stderr=subprocess.PIPE, text=True)
    os.close(write)
    assert run.stderr == "" and run.returncode == 141


_IMPORTS = """
import json, sys
from fracjoint.sim.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("LOADED" + json.dumps(sorted({m.split(".")[0] for m in sys.modules} & set(%r))))
"""


@pytest.mark.parametrize("args, allowed", [
    (["--help"], set()), (["--version"], set()), (["nosuchcommand"], set()),
    (["derive", "--at"], set()), (["stability", "--help"], {"casadi"}),
    (["derive", "--at", "1"], {"casadi"}),  # the model is loaded to count its joints
    (["reproduce", "--set", "controller.Kp=oops"], {"casadi"}),
    (["montecarlo", "--samples", "2", "--set", "controller.Kp=oops"], {"casadi"}),
    (["simulate", "--sweep", "controller.Kp=1:2"], {"casadi"}),
    (["operator", "--method", "gl", "--alpha", "5", "--out", "/nonexistent/o"], {"casadi"}),
])
def test_help_version_and_bad_flags_load_no_heavy_library(args, allowed):
    run = subprocess.run([sys.executable, "-c", _IMPORTS % (HEAVY,), *args],
                         capture_output=True, text=True)
    loaded = set(json.loads(run.stdout.rsplit("LOADED", 1)[1]))
    assert loaded <= allowed, (args, loaded, run.stderr)


def test_version_is_the_installed_distribution(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"fracjoint {metadata.version('fracjoint')}"


def test_negative_numbers_are_values_not_flags(capsys):
    assert main(["derive", "--at", "-0.5,0.3", "--rate", "-1,-2e-1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["q"] == [-0.5, 0.3] and report["qdot"] == [-1.0, -0.2]


def test_a_huge_sweep_is_refused_before_anything_is_allocated(capsys):
    start = time.perf_counter()
    for sweep in (["controller.Ki=0.1:0.5:1000000000"],
                  ["controller.Ki=0.1:0.5:1000", "controller.Kp=1:2:1000"]):
        args = [a for s in sweep for a in ("--sweep", s)]
        _one_error_line(capsys, _run(["simulate"], *args), "--sweep", "100000")
    assert time.perf_counter() - start < 30  # a 1e9 grid would take minutes and gigabytes


def test_sweep_and_set_messages_point_at_the_mistake(capsys):
    line = _one_error_line(capsys, _run(["simulate"], "--sweep", "controller.Ki=1:0.5"),
                           "--sweep", "LO:HI:N")
    assert "paper.toml" not in line
    line = _one_error_line(capsys, _run(["simulate"], "--set", "controler.Ki=1"),
                           "did you mean controller.Ki")
    assert len(line) < 200


def test_outputs_follow_the_umask(tmp_path):
    for umask, mode in ((0o022, 0o644), (0o027, 0o640)):
        out = tmp_path / f"u{umask:o}"
        code = (f"import os, sys; os.umask({umask}); from fracjoint.sim.cli import main; "
                "sys.exit(main(sys.argv[1:]))")
        run = subprocess.run([sys.executable, "-c", code, "operator", "--method", "oustaloup",
                              "--alpha", "0.5", "--T", "1", "--out", str(out)],
                             capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        files = sorted(out.iterdir())
        assert {f.suffix for f in files} == {".csv", ".png", ".md"}
        assert {f.name: stat.S_IMODE(f.stat().st_mode) for f in files} == \
            {f.name: mode for f in files}


# ---- what the outputs say --------------------------------------------------------------------

def test_operator_plots_keep_their_labels_inside_the_image(tmp_path, capsys):
    import matplotlib.image as mpimg
    import numpy as np

    assert main(["operator", "--method", "oustaloup", "--alpha", "0.5", "--T", "1", "--out",
                 str(tmp_path)]) == 0
    for name in ("step", "relax", "bode"):
        ink = (mpimg.imread(tmp_path / f"{name}.png")[..., :3] < 0.5).any(axis=2)
        rows, cols = np.nonzero(ink)
        margin = min(rows.min(), cols.min(), ink.shape[0] - 1 - rows.max(),
                     ink.shape[1] - 1 - cols.max())
        assert margin >= 3, (name, margin)  # "t [s]" used to touch the bottom edge


def test_the_fig2_title_names_the_colour_the_reference_is_drawn_in():
    from matplotlib.colors import to_rgba

    from fracjoint.sim.studies.figures import DESIRED, FIGURES

    r, g, b, a = to_rgba(DESIRED["color"], DESIRED.get("alpha"))
    seen = [c * a + (1 - a) for c in (r, g, b)]  # on the white axes
    assert max(seen) - min(seen) < 0.05 and 0.3 < seen[0] < 0.9  # a grey, neither black nor white
    title = FIGURES["fig2_joint_angles.png"]
    assert "grey" in title and "black" not in title


def _design_units() -> dict[str, str]:
    """The metric units of docs/design.md section 5 (`| `key` | definition | unit |`)."""
    text = (ROOT / "docs" / "design.md").read_text().split("## 5. Metrics")[1].split("## 6.")[0]
    units = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`"):
            units[cells[0].strip("`")] = cells[2]
    return units


def test_report_tables_state_their_units():
    from fracjoint.sim.studies.operator_report import summary_table
    from fracjoint.sim.studies.reproduce import TABLE_KEYS, metrics_table

    units = _design_units()
    head = metrics_table({"cases": []}).splitlines()[0]
    for key in TABLE_KEYS:
        want = f"{key} [{units[key]}]" if units[key] not in ("", "bool") else key
        assert f"| {want} |" in head, (key, head)
    head = summary_table([]).splitlines()[0]
    columns = [c.strip() for c in head.strip("|").split("|")][2:]  # after method and alpha
    assert all("[" in c or "(" in c for c in columns), head


def test_embed_says_when_the_footprint_does_not_fit_the_part():
    from fracjoint.codegen.embed import TARGETS, fits

    m4f = TARGETS["cortex-m4f"]
    assert (m4f.flash_capacity, m4f.ram_capacity) == (1024 * 1024, 192 * 1024)  # STM32F407
    gl = fits(m4f, 95080, 1504888, None)  # full-memory gl, float (README's embed table)
    assert gl["flash"] and not gl["ram"]
    assert all(fits(m4f, 3902, 192, 272)[k] for k in ("flash", "ram"))  # oustaloup, float


@pytest.mark.slow
def test_not_needs_cc_runs_without_a_compiler(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "FRACJOINT_CACHE")}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m",
                          "not needs_cc", "tests/test_codegen.py"], cwd=ROOT,
                         env={**env, "PATH": str(tmp_path)}, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:]


def test_readme_says_how_the_bare_fracjoint_commands_run():
    text = (ROOT / "README.md").read_text()
    first_bare = min(i for i in (text.find("\nfracjoint "), text.find("`fracjoint ")) if i >= 0)
    assert ". .venv/bin/activate" in text[:first_bare]


def test_resuming_another_study_gives_advice_that_works(tmp_path, capsys):
    pytest.importorskip("pyarrow", reason="needs the [dask] extra")
    study = ["montecarlo", "--samples", "3", "--linear-only", "--uniform",
             "controller.estimates.Jm=0.2:1.8"]
    assert main([*study, "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    line = _one_error_line(capsys, main([*study, "--seed", "1", "--resume", "--out",
                                         str(tmp_path / "a")]), "seed")
    assert "drop --resume" not in line and "new --out" in line
    assert main([*study, "--seed", "1", "--out", str(tmp_path / "b")]) == 0


@pytest.mark.parametrize(("given", "seen"), [(None, "1"), ("4", "4")])
def test_the_command_line_runs_one_blas_thread_unless_told(given, seen):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given:
        env["OPENBLAS_NUM_THREADS"] = given
    code = ("import os, sys\nsys.argv = ['fracjoint', '--version']\n"
            "from fracjoint.sim.cli.main import run\ntry:\n    run()\nexcept SystemExit:\n"
            "    pass\nprint('numpy' in sys.modules, os.environ['OPENBLAS_NUM_THREADS'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[-2:] == ["False", seen]  # set before NumPy (and its OpenBLAS) loads
