"""FMI export (fracjoint export fmu, FMI 2.0 and 3.0) checked with FMPy as the independent
client and the compiled backend as the reference."""

from __future__ import annotations

import ctypes
import hashlib
import re
import shutil
import sys
import zipfile

import numpy as np
import pytest

from fracjoint.derive.errors import EnvironmentFailure
from fracjoint.sim.cli.main import main
from fracjoint.sim.core.scenario import load_scenario

pytestmark = pytest.mark.needs_cc

KINDS = ("plant", "controller", "closed-loop")
VERSIONS = (2, 3)
MEASURED = [f"{b}_{j}" for b in ("q", "qdot", "theta", "thetadot", "i", "thetaddot")
            for j in (1, 2)]
CONTROL = [f"{b}_{j}" for b in ("u", "e", "i_d", "i_e", "v") for j in (1, 2)]


def _fmpy():
    return pytest.importorskip("fmpy", reason="fmpy is not installed: pip install "
                               "'fracjoint[fmu]' to run the FMI export tests")


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """One FMU of each kind and FMI version for the paper scenario (T shortened to 2 s)."""
    _fmpy()
    from fracjoint.sim.studies.fmu import export_fmu

    folder = tmp_path_factory.mktemp("fmu")
    sc = load_scenario(None, ["simulation.T=2.0"])
    return sc, {(fmi, kind): export_fmu(kind, sc, folder / f"{kind}-{fmi}.fmu", fmi)
                for fmi in VERSIONS for kind in KINDS}


@pytest.fixture(scope="module")
def compiled(fmus):
    """The reference: fracjoint simulate --backend compiled on the same scenario."""
    from fracjoint.sim.core.simulate import simulate

    return simulate(fmus[0], backend="compiled", progress=False)._columns()


class Slave:
    """One instance through FMPy's instance API, FMU2Slave or FMU3Slave, by the file's
    version; errors are FMPy's FMICallException, messages go to ``messages``."""

    def __init__(self, path, name: str, messages: list | None = None):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(str(path))
        self.fmi = int(md.fmiVersion[0])
        self.fmu = (FMU2Slave if self.fmi == 2 else FMU3Slave)(
            guid=md.guid, unzipDirectory=extract(str(path)),
            modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.outputs = [v.name for v in md.modelVariables if v.causality == "output"]
        self.messages = [] if messages is None else messages

    def instantiate(self, **options):
        if self.fmi == 2:
            self.fmu.instantiate(callbacks=_callbacks2(self.messages), loggingOn=True,
                                 **options)
        else:
            def log(env, status, category, message):
                self.messages.append((status, message.decode()))

            self.fmu.instantiate(loggingOn=True, logMessage=log, **options)

    def start(self, stop: float):
        """Instantiated and in initialization mode."""
        self.instantiate()
        if self.fmi == 2:
            self.fmu.setupExperiment(startTime=0.0, stopTime=stop)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=0.0, stopTime=stop)
        return self

    def run(self, stop: float):
        self.start(stop)
        self.fmu.exitInitializationMode()
        return self

    def get(self, names) -> list[float]:
        vrs = [self.vr[n] for n in names]
        return self.fmu.getReal(vrs) if self.fmi == 2 else self.fmu.getFloat64(vrs)

    def set(self, names, values):
        vrs = [self.vr[n] for n in names]
        (self.fmu.setReal if self.fmi == 2 else self.fmu.setFloat64)(vrs, list(values))

    def step(self, t: float, h: float):
        self.fmu.doStep(t, h)

    def serialize(self, state) -> bytes:
        return (self.fmu.serializeFMUstate if self.fmi == 2 else
                self.fmu.serializeFMUState)(state)

    def deserialize(self, data: bytes):
        return (self.fmu.deSerializeFMUstate if self.fmi == 2 else
                self.fmu.deserializeFMUState)(data)

    def close(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


def _callbacks2(messages):
    from fmpy.fmi2 import (
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )
    from fmpy.logging import addLoggerProxy

    def log(env, instance, status, category, message):
        messages.append((status, message.decode()))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(log)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(lambda n, s: None)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(lambda p: None)
    addLoggerProxy(ctypes.byref(cb))
    return cb


@pytest.mark.parametrize("fmi", VERSIONS)
@pytest.mark.parametrize("kind", KINDS)
def test_validate_fmu_reports_no_problems(fmus, kind, fmi):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus[1][fmi, kind])) == []


@pytest.mark.parametrize("fmi", VERSIONS)
def test_closed_loop_fmu_equals_compiled_backend(fmus, compiled, fmi):
    from fmpy import simulate_fmu

    sc, paths = fmus
    path = str(paths[fmi, "closed-loop"])
    r = simulate_fmu(path, stop_time=sc.T, output_interval=sc.dt)
    assert r.shape[0] == compiled["t"].size == sc.steps + 1
    names = [n for n in r.dtype.names if n != "time"]
    assert set(names) == set(compiled) - {"t"}  # every result.csv column, nothing else
    for name in names:
        np.testing.assert_allclose(r[name], compiled[name], rtol=0, atol=1e-9, err_msg=name)
    # one communication step over the whole run ends in the same last sample
    one = simulate_fmu(path, stop_time=sc.T, output_interval=sc.T)
    for name in names:
        assert abs(one[name][-1] - compiled[name][-1]) <= 1e-9, name


@pytest.mark.parametrize("fmi", VERSIONS)
def test_parameters_through_fmi_equal_the_retuned_scenario(fmus, fmi):
    """One FMU serves every tuning: gains, estimates, orders and plant parameters set
    through FMI give the run of the scenario with those values."""
    from fmpy import simulate_fmu

    from fracjoint.codegen.fmu import plant_layout
    from fracjoint.derive import layout
    from fracjoint.sim.core.closed_loop import build_closed_loop
    from fracjoint.sim.core.simulate import simulate

    sc, paths = fmus
    tuned = sc.updated({"controller.Kp": [0.2, 0.1], "controller.lambda1": 0.7,
                        "model.scale.m": 1.1, "controller.estimates.Jm": 0.5})
    loop = build_closed_loop(tuned)
    k, p = layout.controller_params(2).split(loop.k), plant_layout(tuned.model).split(loop.p)
    start = {"Kp_1": 0.2, "lambda1": 0.7, "m_1": float(p["m"][0]), "m_2": float(p["m"][1]),
             "Jm_hat_1": float(k["Jm_hat"][0]), "Jm_hat_2": float(k["Jm_hat"][1])}
    r = simulate_fmu(str(paths[fmi, "closed-loop"]), stop_time=sc.T, output_interval=sc.dt,
                     start_values=start)
    cols = simulate(tuned, backend="compiled", progress=False)._columns()
    for name in ("q_1", "q_2", "u_1", "i_e_2", "task_x"):
        np.testing.assert_allclose(r[name], cols[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("fmi", VERSIONS)
def test_model_description_and_c_side_agree(fmus, tmp_path, fmi):
    """Names, value references, causality and start values: the XML and the table compiled
    into the library come from one description; both are read back here."""
    from fmpy import read_model_description

    from fracjoint.codegen.fmu import PLATFORM, plant_layout
    from fracjoint.derive import layout

    causality = {0: ("parameter", "fixed"), 1: ("parameter", "tunable"), 2: ("input", None),
                 3: ("output", None), 4: ("independent", "continuous")}
    sc, paths = fmus
    for kind in KINDS:
        path = paths[fmi, kind]
        md = read_model_description(str(path))
        assert md.fmiVersion == f"{fmi}.0"
        with zipfile.ZipFile(path) as z:
            so = next(n for n in z.namelist() if n.endswith(".so"))
            assert so == f"binaries/{PLATFORM[fmi]}/{md.coSimulation.modelIdentifier}.so"
            z.extract(so, tmp_path / kind)
        lib = ctypes.CDLL(str(tmp_path / kind / so))
        lib.fj_fmu_variable_name.restype = ctypes.c_char_p
        lib.fj_fmu_variable_start.restype = ctypes.c_double
        assert lib.fj_fmu_variable_count() == len(md.modelVariables)
        assert sorted(v.valueReference for v in md.modelVariables) == \
            list(range(len(md.modelVariables)))
        for v in md.modelVariables:
            assert v.type in ("Real", "Float64")
            assert lib.fj_fmu_variable_name(v.valueReference).decode() == v.name
            c, var = causality[lib.fj_fmu_variable_causality(v.valueReference)]
            assert v.causality == c and (var is None or v.variability == var), v.name
            assert v.unit and v.description
            if v.causality in ("parameter", "input"):
                assert float(v.start) == lib.fj_fmu_variable_start(v.valueReference), v.name
        assert [v.name for v in md.modelVariables if v.causality == "independent"] == ["time"]
        names = {v.name for v in md.modelVariables}
        if kind == "closed-loop":
            # every model parameter, gain, order and estimate is a parameter
            assert {n.replace("[0]", "_1").replace("[1]", "_2")
                    for n in plant_layout(sc.model).names() + layout.controller_params(2).names()
                    } | {"lambda1", "lambda2"} <= names


def _declared(fmi: int) -> set[str]:
    """The functions FMPy's fmi<v>Functions.h declares that a Co-Simulation FMU has: FMI 3
    all of them (the others return fmi3Error), FMI 2 all but Model Exchange's."""
    from fracjoint.codegen.fmu import fmi_headers

    text = (fmi_headers() / f"fmi{fmi}Functions.h").read_text()
    if fmi == 2:
        me = text.index("Functions for FMI2 for Model Exchange")
        text = text[:me] + text[text.index("Functions for FMI2 for Co-Simulation", me):]
    return set(re.findall(rf"#define\s+(fmi{fmi}\w+)\s+fmi{fmi}FullName", text))


@pytest.mark.parametrize("fmi", VERSIONS)
def test_every_function_of_the_standard_is_exported(fmus, tmp_path, fmi):
    import subprocess

    with zipfile.ZipFile(fmus[1][fmi, "plant"]) as z:
        so = next(n for n in z.namelist() if n.endswith(".so"))
        z.extract(so, tmp_path)
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm is not installed")
    out = subprocess.run([nm, "-D", "--defined-only", str(tmp_path / so)], check=True,
                         capture_output=True, text=True).stdout
    exported = {line.split()[-1] for line in out.splitlines() if line.strip()}
    declared = _declared(fmi)
    assert len(declared) > (40 if fmi == 3 else 30)
    assert declared <= exported, sorted(declared - exported)


@pytest.mark.parametrize("fmi", VERSIONS)
def test_fmu_archive_is_deterministic(fmus, tmp_path, fmi):
    from fracjoint.sim.studies.fmu import export_fmu

    sc, paths = fmus
    again = export_fmu("closed-loop", sc, tmp_path / "again.fmu", fmi)
    assert hashlib.sha256(again.read_bytes()).digest() == \
        hashlib.sha256(paths[fmi, "closed-loop"].read_bytes()).digest()
    assert again.read_bytes() != paths[5 - fmi, "closed-loop"].read_bytes()
    with zipfile.ZipFile(again) as z:
        names = z.namelist()
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in z.infolist())
        md = z.read("modelDescription.xml").decode()
        build = z.read("sources/buildDescription.xml").decode() if fmi == 3 else ""
    units = ("fj_model.c", "fj_operator.c", "fj_closed_loop.c", "fj_fmu_extra.c",
             "fj_fmu_core.c", f"fj_fmu{fmi}.c")
    assert f"sources/fmi{fmi}Functions.h" in names and "sources/fj_fmu_core.h" in names
    assert {n for n in names if n.endswith(".c")} == {f"sources/{u}" for u in units}
    listed = md if fmi == 2 else build
    tag = "File" if fmi == 2 else "SourceFile"
    assert re.findall(rf'<{tag} name="([^"]+)"/>', listed) == list(units)
    if fmi == 3:
        assert "<SourceFiles>" not in md and 'instantiationToken="{' in md


@pytest.mark.parametrize("fmi", VERSIONS)
def test_fmpy_builds_the_fmu_from_its_sources(fmus, compiled, tmp_path, fmi):
    """Another platform compiles sources/ (FMPy's CMake build from the SourceFiles of FMI 2
    or the buildDescription.xml of FMI 3); the library it builds runs the closed loop."""
    from fmpy import extract, simulate_fmu
    from fmpy.build import build_platform_binary

    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed (FMPy builds from sources with it)")
    sc, paths = fmus
    unzipped = extract(str(paths[fmi, "closed-loop"]), str(tmp_path / "fmu"))
    for so in (tmp_path / "fmu" / "binaries").rglob("*.so"):
        so.unlink()  # only what FMPy compiles is left to run
    (tmp_path / "build").mkdir()
    build_platform_binary(unzipped, tmp_path / "build")
    assert list((tmp_path / "fmu" / "binaries").rglob("*.so"))
    r = simulate_fmu(unzipped, stop_time=sc.T, output_interval=sc.dt)
    for name in ("q_1", "u_2", "e_1", "task_y"):
        np.testing.assert_allclose(r[name], compiled[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("fmi", VERSIONS)
def test_plant_and_controller_fmus_reproduce_the_closed_loop(fmus, compiled, fmi):
    """A Gauss-Seidel master through FMPy's instance API: measurements to the controller,
    its voltage to the plant, then both step by dt; equals the compiled closed loop."""
    from fracjoint.sim.core.closed_loop import build_closed_loop

    sc, paths = fmus
    plant = Slave(paths[fmi, "plant"], "plant").run(sc.T)
    ctrl = Slave(paths[fmi, "controller"], "controller").run(sc.T)
    q_d = build_closed_loop(sc).reference.q
    rows = {name: [] for name in (*MEASURED, *CONTROL, "task_x")}
    for k in range(sc.steps + 1):
        y = plant.get(MEASURED)
        ctrl.set([*MEASURED, "q_d_1", "q_d_2"], [*y, *q_d[k]])
        u = ctrl.get(CONTROL)
        for name, value in zip((*MEASURED, *CONTROL), (*y, *u), strict=True):
            rows[name].append(value)
        rows["task_x"].append(plant.get(["task_x"])[0])
        if k == sc.steps:
            break
        plant.set(["u_1", "u_2"], u[:2])
        ctrl.step(k * sc.dt, sc.dt)
        plant.step(k * sc.dt, sc.dt)
    assert abs(plant.get(["time"])[0] - sc.T) < 1e-12
    for f in (plant, ctrl):
        f.close()
    for name, values in rows.items():
        if name.startswith("thetaddot"):
            continue
        np.testing.assert_allclose(values, compiled[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("fmi", VERSIONS)
@pytest.mark.parametrize("kind", KINDS)
def test_state_rolls_back(fmus, compiled, kind, fmi):
    """Step, save the state, step on, restore it and step again: the same outputs, from
    the saved state and from its serialized bytes; the closed loop's are the compiled
    backend's samples."""
    sc, paths = fmus
    fmu = Slave(paths[fmi, kind], kind).run(sc.T)
    inputs = [n for n in (*MEASURED, "q_d_1", "q_d_2", "u_1", "u_2", "phi_1", "phi_2")
              if n in fmu.vr and n not in fmu.outputs]
    scale = {"u_1": 2.0, "u_2": 2.0, "phi_1": 0.1, "phi_2": 0.1}

    def run(k0, m):
        out = []
        for k in range(k0, k0 + m):
            if inputs:
                fmu.set(inputs, [scale.get(n, 1.0) * np.sin(i + 0.01 * k)
                                 for i, n in enumerate(inputs)])
            fmu.step(k * sc.dt, sc.dt)
            out.append(fmu.get([*fmu.outputs, "time"]))
        return np.array(out)

    k0 = 37
    run(0, k0)
    state = fmu.fmu.getFMUState()
    first = run(k0, 30)
    fmu.fmu.setFMUState(state)
    second = run(k0, 30)
    data = fmu.serialize(state)
    fmu.fmu.freeFMUState(state)
    restored = fmu.deserialize(data)
    fmu.fmu.setFMUState(restored)
    third = run(k0, 30)
    fmu.fmu.freeFMUState(restored)
    fmu.close()
    assert np.array_equal(first, second) and np.array_equal(first, third)
    assert np.ptp(first[:, 0]) > 0  # the state moves
    np.testing.assert_allclose(first[:, -1], (np.arange(k0, k0 + 30) + 1) * sc.dt, atol=1e-12)
    if kind == "closed-loop":
        for j, name in enumerate(fmu.outputs):
            np.testing.assert_allclose(first[:, j], compiled[name][k0 + 1:k0 + 31], rtol=0,
                                       atol=1e-9, err_msg=name)


@pytest.mark.parametrize("fmi", VERSIONS)
def test_state_restored_after_a_failed_step(fmus, compiled, fmi):
    """A failed step (here a communication step that is no multiple of dt) leaves the FMU
    refusing to step; the state saved before it brings it back, on the reference run."""
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu = Slave(paths[fmi, "closed-loop"], "loop").run(sc.T)
    fmu.step(0.0, 10 * sc.dt)
    state = fmu.fmu.getFMUState()
    with pytest.raises(FMICallException):
        fmu.step(10 * sc.dt, 1.5 * sc.dt)
    with pytest.raises(FMICallException):
        fmu.step(10 * sc.dt, sc.dt)
    assert any("multiple of dt" in m for _, m in fmu.messages), fmu.messages
    fmu.fmu.setFMUState(state)
    fmu.fmu.freeFMUState(state)
    fmu.step(10 * sc.dt, 5 * sc.dt)
    np.testing.assert_allclose(fmu.get(["q_1", "u_2"]),
                               [compiled["q_1"][15], compiled["u_2"][15]], rtol=0, atol=1e-9)
    fmu.close()


@pytest.mark.parametrize("fmi", VERSIONS)
@pytest.mark.parametrize("name, value", [("Jm_1", -0.5), ("I_2", -1.0), ("Kp_1", float("nan")),
                                         ("Ki_2", float("inf")), ("lambda1", 0.0)])
def test_invalid_parameter_is_an_fmi_error_with_a_message(fmus, name, value, fmi):
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu = Slave(paths[fmi, "closed-loop"], "loop").start(sc.T)
    with pytest.raises(FMICallException) as err:
        fmu.set([name], [value])
    assert err.value.status == 3  # fmi2Error / fmi3Error
    assert any(s == 3 and name in m and "invalid" in m for s, m in fmu.messages), fmu.messages
    # the FMU still runs with its valid values: no NaN anywhere
    fmu.fmu.exitInitializationMode()
    fmu.step(0.0, 0.1)
    assert np.all(np.isfinite(fmu.get(list(fmu.vr))))
    fmu.close()


@pytest.mark.parametrize("fmi", VERSIONS)
def test_tunable_parameter_rejected_during_the_run(fmus, fmi):
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu = Slave(paths[fmi, "plant"], "plant").run(sc.T)
    fmu.step(0.0, sc.dt)
    with pytest.raises(FMICallException):
        fmu.set(["R_1"], [-2.0])
    with pytest.raises(FMICallException):
        fmu.set(["q0_1"], [0.1])  # fixed after initialization
    with pytest.raises(FMICallException):
        fmu.set(["q_1"], [0.1])  # an output
    fmu.step(sc.dt, sc.dt)
    assert np.all(np.isfinite(fmu.get(list(fmu.vr))))
    assert any("R_1" in m for _, m in fmu.messages)
    assert any("q0_1" in m and "fixed" in m for _, m in fmu.messages)
    fmu.close()


def test_fmi3_refuses_what_it_does_not_have(fmus):
    """No event mode, no Model Exchange: instantiation fails with a message; unsupported
    calls are fmi3Error with a message."""
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu = Slave(paths[3, "controller"], "ctrl")
    with pytest.raises(Exception, match="instantiate"):
        fmu.instantiate(eventModeUsed=True)
    assert any("event mode" in m for _, m in fmu.messages), fmu.messages
    fmu.messages.clear()
    fmu.start(sc.T)
    fmu.fmu.exitInitializationMode()
    for call in (fmu.fmu.enterEventMode, fmu.fmu.enterStepMode):
        with pytest.raises(FMICallException):
            call()
    assert any("fmi3EnterEventMode" in m and "not supported" in m for _, m in fmu.messages)
    with pytest.raises(FMICallException):
        fmu.fmu.getFloat64([fmu.vr["u_1"]], nValues=2)  # scalar: one value per reference
    fmu.close()


def test_cli_exports_both_versions(tmp_path, capsys):
    _fmpy()
    from fmpy import read_model_description

    for fmi in VERSIONS:
        out = tmp_path / f"plant{fmi}.fmu"
        assert main(["export", "fmu", "--kind", "plant", "--fmi", str(fmi),
                     "--set", "simulation.T=1.0", "--out", str(out)]) == 0
        assert read_model_description(str(out)).fmiVersion == f"{fmi}.0"
        assert f"FMI {fmi}.0 Co-Simulation" in capsys.readouterr().out
    assert main(["export", "fmu", "--fmi", "4", "--out", str(tmp_path / "x.fmu")]) == 2
    assert "2 or 3" in capsys.readouterr().err
    assert main(["export", "fmu", "--set", "controller.Kp=-x", "--out",
                 str(tmp_path / "y.fmu")]) == 2


def test_without_fmpy_export_exits_3_with_the_install_command(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "fmpy", None)  # import fmpy raises ImportError
    with pytest.raises(EnvironmentFailure):
        from fracjoint.codegen.fmu import fmi_headers
        fmi_headers()
    assert main(["export", "fmu", "--fmi", "3", "--out", str(tmp_path / "z.fmu")]) == 3
    assert "pip install 'fracjoint[fmu]'" in capsys.readouterr().err
    assert shutil.which("cc") or shutil.which("gcc")
