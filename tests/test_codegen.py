"""Code generation, building and the compiled backend."""

import ctypes
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fracjoint.codegen import generate as gen
from fracjoint.codegen.abi import OPERATOR_KINDS, ctypes_operator
from fracjoint.codegen.build import build, build_digest, find_build
from fracjoint.derive import load_model, packaged_model_path
from fracjoint.derive.gl import GL_BLOCK, block_memory_reals, gl_direct, gl_weights
from fracjoint.derive.methods import make_operator, operator_fields
from fracjoint.derive.operators import OperatorSpec
from fracjoint.sim.cli import main
from fracjoint.sim.core.compiled import library_for, load_library
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate

METHODS = ["gl", "gl-short", "gl-soe", "oustaloup", "oustaloup-refined", "matsuda"]


@pytest.fixture(scope="module")
def cache(build_cache):
    return build_cache


@pytest.fixture(scope="module")
def built(cache):
    """The packaged generated/ sources compiled with the strict flags of the project."""
    return build(gen.default_generated_dir(), cache / "default")


def test_committed_sources_are_current():
    result = gen.check(load_model(), gen.default_generated_dir())
    assert not result.stale, ("generated/ is stale: run `fracjoint generate` and commit "
                              f"(differs: {result.stale})")


def test_generation_is_deterministic_across_processes(tmp_path):
    a = gen.render(load_model())
    code = ("import sys; from fracjoint.codegen.generate import generate;"
            "from fracjoint.derive import load_model; generate(load_model(), sys.argv[1])")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "b")], check=True)
    b = {p.name: p.read_bytes() for p in (tmp_path / "b").iterdir()}
    assert a == b


def test_check_reports_an_edited_model(tmp_path, capsys):
    model = tmp_path / "edited.toml"
    model.write_text(packaged_model_path().read_text().replace("Jm    = [0.02, 0.01]",
                                                               "Jm    = [0.03, 0.01]"))
    assert main(["generate", "--check", "--model", str(model)]) == 1
    err = capsys.readouterr().err
    assert "manifest.json" in err and "to fix: fracjoint generate --model" in err
    assert "casadi 3.8.2" in err
    assert main(["generate", "--check"]) == 0


def test_check_ignores_bytecode_and_finds_missing_files(tmp_path):
    out = tmp_path / "gen"
    gen.generate(load_model(), out)
    (out / "__pycache__").mkdir()
    (out / "__pycache__" / "__init__.cpython-311.pyc").write_bytes(b"x")
    assert gen.check(load_model(), out).stale == []
    (out / "fj_config.h").unlink()
    (out / "extra.c").write_text("/* not generated */\n")
    assert gen.check(load_model(), out).stale == ["extra.c", "fj_config.h"]


def test_interrupted_generation_keeps_previous_output(tmp_path, monkeypatch):
    out = tmp_path / "gen"
    gen.generate(load_model(), out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    calls = {"n": 0}
    original = Path.write_bytes

    def failing(self, data):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        return original(self, data)

    monkeypatch.setattr(Path, "write_bytes", failing)
    with pytest.raises(OSError):
        gen.generate(load_model(packaged_model_path("three_link")), out)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["gen"]  # no temporary folders left


def test_manifest_describes_the_functions():
    m = json.loads((gen.default_generated_dir() / "manifest.json").read_text())
    assert m["model"]["links"] == 2 and m["model"]["sha256"] == load_model().digest()
    assert m["versions"]["casadi"] == "3.8.2"
    names = [f["name"] for f in m["functions"]]
    assert {"fj_plant_ode", "fj_plant_rk4", "fj_controller_exact", "fj_fk"} <= set(names)
    ctrl = next(f for f in m["functions"] if f["name"] == "fj_controller_exact")
    assert ctrl["operations"] > 0 and ctrl["work"]["sz_w"] >= 0
    assert [i["name"] for i in ctrl["inputs"]][:3] == ["y", "thdd", "q_d"]


@pytest.mark.needs_cc
def test_manifest_states_the_memory_of_the_full_history_operators(built):
    """gl-soe's fixed memory per operator, and what full-memory GL takes, as the C has it."""
    emb = json.loads((gen.default_generated_dir() / "manifest.json").read_text())[
        "embedded_controller"]
    soe = emb["per_operator_bytes"]["gl-soe, horizon 10 s"]
    op = make_operator(-0.5, 1e-3, OperatorSpec("gl-soe", horizon=10.0), 2)
    assert soe["states"] == op.memory_rows < 40 and soe["memory"] == 2 * op.memory_rows * 8
    lib = load_library(built.library)
    _, size = _run_c_operator(lib, op, np.ones((3, 2)))
    assert soe["memory"] == size * 8
    full = emb["gl_full_bytes_at_dt_1ms"]["10 s"]
    assert full["memory"] == block_memory_reals(10001, 2) * 8


@pytest.mark.needs_cc
def test_build_names_library_by_content_hash(built):
    assert re.fullmatch(r"libfracjoint-[0-9a-f]{16}\.so", Path(built.library).name)
    assert built.digest in built.library and Path(built.executable).is_file()


@pytest.mark.needs_cc
@pytest.mark.parametrize("method", METHODS)
def test_compiled_agrees_with_casadi(built, method):
    sc = load_scenario(overrides=[f'operator.method="{method}"'])
    a, b = simulate(sc, "casadi", progress=False), simulate(sc, "compiled", progress=False)
    assert b.metrics["backend"] == "compiled"
    for key in ("t_end", "steps", "e_rms", "e_max", "e_final", "task_max", "u_max", "ie_max"):
        assert b.metrics[key] == pytest.approx(a.metrics[key], rel=1e-9, abs=0), key
    for name, ref in a.signals.items():
        scale = np.abs(ref).max()
        assert np.abs(b.signals[name] - ref).max() <= 1e-9 * scale, name


def _run_c_operator(lib, op, u: np.ndarray) -> np.ndarray:
    """Stream ``u`` (samples x channels) through the harness's operator, history first."""
    real_p = ctypes.POINTER(ctypes.c_double)
    kind, rows, terms, c = operator_fields(op)
    st = ctypes_operator()(OPERATOR_KINDS[kind], rows, terms, c.ctypes.data_as(real_p))
    channels = u.shape[1]
    lib.fj_operator_memory_size.restype = ctypes.c_long
    lib.fj_operator_gain.restype = ctypes.c_double
    mem = np.full(lib.fj_operator_memory_size(ctypes.byref(st), channels), np.nan)
    head, hist, out = ctypes.c_long(-1), np.zeros(channels), np.empty_like(u)
    m = mem.ctypes.data_as(real_p)
    lib.fj_operator_reset(ctypes.byref(st), m, ctypes.byref(head), channels)
    gain = lib.fj_operator_gain(ctypes.byref(st))
    for k, uk in enumerate(np.ascontiguousarray(u)):
        lib.fj_operator_history(ctypes.byref(st), m, head, channels, hist.ctypes.data_as(real_p))
        out[k] = gain * uk + hist
        lib.fj_operator_update(ctypes.byref(st), m, ctypes.byref(head), channels,
                               uk.ctypes.data_as(real_p))
    return out, mem.size


@pytest.mark.needs_cc
@pytest.mark.parametrize("alpha", [-0.8, -0.5, 0.5])
def test_compiled_block_convolution_equals_direct_summation(built, alpha, rng):
    """The C FFT block convolution (every level, long FFTs depth first, an unpaired third
    channel) against direct summation, 1e-12 relative, at a length not a power of two."""
    n, h = 9001, 1e-3
    lib = load_library(built.library)
    op = make_operator(alpha, h, OperatorSpec("gl"), n)
    t = np.arange(n)
    u = np.column_stack([np.ones(n), rng.normal(size=n), np.sin(0.003 * t) + (t % 50) / 50])
    y, size = _run_c_operator(lib, op, u)
    assert size == block_memory_reals(n, 3, GL_BLOCK)  # the Python resource figure
    direct = gl_direct(alpha, u, h)
    for j in range(3):
        assert np.abs(y[:, j] - direct[:, j]).max() <= 1e-12 * np.abs(direct[:, j]).max(), j
    assert np.allclose(direct[:, 0], np.cumsum(gl_weights(alpha, n)) * h ** (-alpha),
                       rtol=1e-12)


@pytest.mark.needs_cc
def test_compiled_soe_operator_equals_python(built, rng):
    lib = load_library(built.library)
    op = make_operator(-0.5, 1e-3, OperatorSpec("gl-soe"), 4000)
    u = rng.normal(size=(4000, 2))
    y, size = _run_c_operator(lib, op, u)
    assert size == 2 * op.memory_rows
    assert np.allclose(y, op.apply(u), rtol=1e-12, atol=1e-12 * np.abs(y).max())


@pytest.mark.needs_cc
def test_the_backend_never_runs_a_build_of_other_sources(built, tmp_path, monkeypatch):
    """A newer build in the cache made from other sources (say, an older harness) is not
    the one the compiled backend loads: it wants the build of exactly these sources."""
    monkeypatch.setenv("FRACJOINT_CACHE", str(tmp_path))
    stale = tmp_path / "0123456789abcdef"
    stale.mkdir()
    record = json.loads((Path(built.library).parent / "build.json").read_text())
    record.update(library=str(stale / "libfracjoint-0123456789abcdef.so"),
                  digest="0123456789abcdef")
    Path(record["library"]).write_bytes(Path(built.library).read_bytes())
    (stale / "build.json").write_text(json.dumps(record))
    assert find_build(2, tmp_path).digest == "0123456789abcdef"  # the newest
    chosen = library_for(2)
    assert chosen.digest == build_digest(gen.default_generated_dir()) != "0123456789abcdef"


@pytest.mark.needs_cc
def test_compiled_reports_divergence_like_casadi(built):
    sc = load_scenario(overrides=["simulation.T=1.0", "controller.Kp=5.0",
                                  "controller.v_max=1e12", 'controller.kind="integer"'])
    a, b = simulate(sc, "casadi", progress=False), simulate(sc, "compiled", progress=False)
    assert a.diverged and b.diverged
    assert (a.steps, a.t_end) == (b.steps, b.t_end)


@pytest.mark.needs_cc
@pytest.mark.parametrize("method, T, every", [("oustaloup", 0.5, 1), ("gl", 10.0, 50),
                                               ("gl-soe", 2.0, 7)])
def test_standalone_executable_under_sanitizers(cache, tmp_path, capsys, method, T, every):
    out = cache / f"sanitized-{method}"
    keys = [f"simulation.T={T}", f'operator.method="{method}"', f"simulation.record_every={every}"]
    assert main(["build", "--sanitize", "--out", str(out), *(a for k in keys for a in ("--set", k))
                 ]) == 0
    capsys.readouterr()
    run = subprocess.run([str(out / "fracjoint_sim"), str(out / "run.txt"),
                          str(tmp_path / "r.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "runtime error" not in run.stderr and "AddressSanitizer" not in run.stderr
    rows = np.genfromtxt(tmp_path / "r.csv", delimiter=",", names=True)
    ref = simulate(load_scenario(overrides=keys), progress=False)
    steps = round(T / 1e-3)
    assert rows.size == steps // every + 1 + (steps % every != 0) == ref.t.size
    assert np.allclose(rows["t"], ref.t, rtol=1e-15)
    # the executable computes the circle reference in C: same run to round-off
    assert np.allclose(rows["q_1"], ref.signals["q"][:, 0], rtol=1e-9, atol=1e-12)
    assert np.allclose(rows["u_2"], ref.signals["u"][:, 1], rtol=1e-9, atol=1e-12)
    e_max = float(re.search(r"e_max (\S+)", run.stderr).group(1))
    assert e_max == pytest.approx(ref.metrics["e_max"], rel=1e-9)


@pytest.mark.needs_cc
def test_float_precision_sources_compile(cache, tmp_path):
    gen.generate(load_model(), tmp_path / "gen", precision="float")
    b = build(tmp_path / "gen", cache / "float")
    assert b.precision == "float" and Path(b.library).is_file()
    assert find_build(2, cache).precision == "double"  # never picked by the backend


@pytest.mark.needs_cc
def test_three_link_workflow(cache, tmp_path, capsys):
    """Edit a model (three links), generate, build, simulate --backend compiled."""
    model = tmp_path / "arm3.toml"
    model.write_text(packaged_model_path("three_link").read_text())
    scenario = tmp_path / "arm3_scenario.toml"
    scenario.write_text('[model]\nfile = "arm3.toml"\n[trajectory]\ncenter = [0.7, 0.6]\n'
                        '[operator]\nmethod = "oustaloup"\n[simulation]\nT = 1.0\n')
    assert main(["generate", "--model", str(model), "--out", str(tmp_path / "gen3")]) == 0
    assert main(["build", "--generated", str(tmp_path / "gen3"), "--out",
                 str(cache / "arm3"), "--scenario", str(scenario)]) == 0
    capsys.readouterr()
    assert main(["simulate", "--scenario", str(scenario), "--backend", "compiled",
                 "--json"]) == 0
    compiled = json.loads(capsys.readouterr().out)
    assert compiled["backend"] == "compiled" and not compiled["diverged"]
    assert main(["simulate", "--scenario", str(scenario), "--json"]) == 0
    reference = json.loads(capsys.readouterr().out)
    assert compiled["e_max"] == pytest.approx(reference["e_max"], rel=1e-9)
    run = subprocess.run([str(cache / "arm3" / "fracjoint_sim"), str(cache / "arm3" / "run.txt"),
                          str(tmp_path / "r3.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = np.genfromtxt(tmp_path / "r3.csv", delimiter=",", names=True)
    e = np.sqrt(rows["e_1"] ** 2 + rows["e_2"] ** 2 + rows["e_3"] ** 2)
    assert e.max() == pytest.approx(reference["e_max"], rel=1e-6)  # C Newton reference


def test_bad_model_exits_2_and_missing_compiler_exits_3(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "bad.toml"
    bad.write_text(packaged_model_path().read_text().replace("K     = [1000.0, 1000.0]",
                                                             "K     = [1000.0]"))
    assert main(["generate", "--model", str(bad), "--out", str(tmp_path / "g")]) == 2
    assert "actuators.K: expected a list of 2" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    assert main(["build", "--out", str(tmp_path / "b")]) == 3
    err = capsys.readouterr().err
    assert "no C compiler" in err and "apt-get install gcc" in err
    assert main(["build", "--generated", str(tmp_path), "--out", str(tmp_path / "b")]) == 2


def test_a_named_compiler_that_is_missing_exits_3(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc-4711")
    assert main(["build", "--out", str(tmp_path / "b")]) == 3
    assert "CC='no-such-cc-4711' was not found" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.needs_cc
def test_a_compiler_error_exits_3_with_its_message(tmp_path, capsys):
    gen.generate(load_model(), tmp_path / "gen")
    source = tmp_path / "gen" / "fj_model.c"
    source.write_text(source.read_text() + "\nint broken(void) { return }\n")
    assert main(["build", "--generated", str(tmp_path / "gen"), "--out", str(tmp_path / "b")]) == 3
    err = capsys.readouterr().err
    assert "failed on" in err and "fj_model.c" in err and "error" in err
