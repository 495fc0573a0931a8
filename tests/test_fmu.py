"""FMI export (fracjoint export fmu) checked with FMPy as the independent client."""

from __future__ import annotations

import ctypes
import hashlib
import shutil
import sys
import zipfile

import numpy as np
import pytest

from fracjoint.derive.errors import EnvironmentFailure
from fracjoint.sim.cli.main import main
from fracjoint.sim.core.scenario import load_scenario

pytestmark = pytest.mark.needs_cc


def _fmpy():
    return pytest.importorskip("fmpy", reason="fmpy is not installed: pip install "
                               "'fracjoint[fmu]' to run the FMI export tests")


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """One FMU of each kind for the paper scenario (T shortened to 2 s)."""
    _fmpy()
    from fracjoint.codegen.fmu import export_fmu

    folder = tmp_path_factory.mktemp("fmu")
    sc = load_scenario(None, ["simulation.T=2.0"])
    return sc, {kind: export_fmu(kind, sc, folder / f"{kind}.fmu")
                for kind in ("plant", "controller", "closed-loop")}


def _compiled(sc):
    from fracjoint.sim.core.simulate import simulate

    return simulate(sc, backend="compiled", progress=False)._columns()


@pytest.mark.parametrize("kind", ["plant", "controller", "closed-loop"])
def test_validate_fmu_reports_no_problems(fmus, kind):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus[1][kind])) == []


def test_closed_loop_fmu_equals_compiled_backend(fmus):
    from fmpy import simulate_fmu

    sc, paths = fmus
    r = simulate_fmu(str(paths["closed-loop"]), stop_time=sc.T, output_interval=sc.dt)
    cols = _compiled(sc)
    assert r.shape[0] == cols["t"].size == sc.steps + 1
    names = [n for n in r.dtype.names if n != "time"]
    assert set(names) == set(cols) - {"t"}  # every result.csv column, nothing else
    for name in names:
        np.testing.assert_allclose(r[name], cols[name], rtol=0, atol=1e-9, err_msg=name)
    # one communication step over the whole run ends in the same last sample
    one = simulate_fmu(str(paths["closed-loop"]), stop_time=sc.T, output_interval=sc.T)
    for name in names:
        assert abs(one[name][-1] - cols[name][-1]) <= 1e-9, name


def test_parameters_through_fmi_equal_the_retuned_scenario(fmus):
    """One FMU serves every tuning: gains, estimates, orders and plant parameters set
    through FMI give the run of the scenario with those values."""
    from fmpy import simulate_fmu

    sc, paths = fmus
    tuned = sc.updated({"controller.Kp": [0.2, 0.1], "controller.lambda1": 0.7,
                        "model.scale.m": 1.1, "controller.estimates.Jm": 0.5})
    from fracjoint.sim.core.closed_loop import build_closed_loop

    loop = build_closed_loop(tuned)
    from fracjoint.derive import layout

    k, p = layout.controller_params(2).split(loop.k), layout.plant_params(2).split(loop.p)
    start = {"Kp_1": 0.2, "lambda1": 0.7, "m_1": float(p["m"][0]), "m_2": float(p["m"][1]),
             "Jm_hat_1": float(k["Jm_hat"][0]), "Jm_hat_2": float(k["Jm_hat"][1])}
    r = simulate_fmu(str(paths["closed-loop"]), stop_time=sc.T, output_interval=sc.dt,
                     start_values=start)
    cols = _compiled(tuned)
    for name in ("q_1", "q_2", "u_1", "i_e_2", "task_x"):
        np.testing.assert_allclose(r[name], cols[name], rtol=0, atol=1e-9, err_msg=name)


def test_model_description_and_c_side_agree(fmus, tmp_path):
    """Names, value references, causality and start values: the XML and the table compiled
    into the library come from one description; both are read back here."""
    from fmpy import read_model_description

    causality = {0: ("parameter", "fixed"), 1: ("parameter", "tunable"), 2: ("input", None),
                 3: ("output", None)}
    for kind, path in fmus[1].items():
        md = read_model_description(str(path))
        with zipfile.ZipFile(path) as z:
            so = next(n for n in z.namelist() if n.endswith(".so"))
            assert so == f"binaries/linux64/{md.coSimulation.modelIdentifier}.so"
            z.extract(so, tmp_path / kind)
        lib = ctypes.CDLL(str(tmp_path / kind / so))
        lib.fj_fmu_variable_name.restype = ctypes.c_char_p
        lib.fj_fmu_variable_start.restype = ctypes.c_double
        assert lib.fj_fmu_variable_count() == len(md.modelVariables)
        for v in md.modelVariables:
            assert lib.fj_fmu_variable_name(v.valueReference).decode() == v.name
            c, var = causality[lib.fj_fmu_variable_causality(v.valueReference)]
            assert v.causality == c and (var is None or v.variability == var), v.name
            assert v.unit and v.description
            if v.causality != "output":
                assert float(v.start) == lib.fj_fmu_variable_start(v.valueReference), v.name
        names = {v.name for v in md.modelVariables}
        if kind == "closed-loop":
            from fracjoint.derive import layout

            # every model parameter, gain, order and estimate is a parameter
            assert {n.replace("[0]", "_1").replace("[1]", "_2")
                    for n in layout.plant_params(2).names() + layout.controller_params(2).names()
                    } | {"lambda1", "lambda2"} <= names


def test_fmu_archive_is_deterministic(fmus, tmp_path):
    from fracjoint.codegen.fmu import export_fmu

    sc, paths = fmus
    again = export_fmu("closed-loop", sc, tmp_path / "again.fmu")
    assert hashlib.sha256(again.read_bytes()).digest() == \
        hashlib.sha256(paths["closed-loop"].read_bytes()).digest()
    with zipfile.ZipFile(again) as z:
        names = z.namelist()
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in z.infolist())
        md = z.read("modelDescription.xml").decode()
    assert "sources/fj_fmu2.c" in names and "sources/fmi2Functions.h" in names
    for unit in ("fj_model.c", "fj_operator.c", "fj_closed_loop.c", "fj_fmu2.c"):
        assert f'<File name="{unit}"/>' in md


def _instance(path, name):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(path))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    return fmu, {v.name: v.valueReference for v in md.modelVariables}


def _callbacks(messages):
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


def test_plant_and_controller_fmus_reproduce_the_closed_loop(fmus):
    """A Gauss-Seidel master through FMPy's instance API: measurements to the controller,
    its voltage to the plant, then both step by dt; equals the compiled closed loop."""
    from fracjoint.sim.core.closed_loop import build_closed_loop

    sc, paths = fmus
    plant, pv = _instance(paths["plant"], "plant")
    ctrl, cv = _instance(paths["controller"], "controller")
    q_d = build_closed_loop(sc).reference.q
    for f in (plant, ctrl):
        f.instantiate()
        f.setupExperiment(startTime=0.0, stopTime=sc.T)
        f.enterInitializationMode()
        f.exitInitializationMode()
    meas = [f"{b}_{j}" for b in ("q", "qdot", "theta", "thetadot", "i", "thetaddot")
            for j in (1, 2)]
    outs = [f"{b}_{j}" for b in ("u", "e", "i_d", "i_e", "v") for j in (1, 2)]
    rows = {name: [] for name in (*meas, *outs, "task_x")}
    for k in range(sc.steps + 1):
        y = plant.getReal([pv[m] for m in meas])
        ctrl.setReal([cv[m] for m in meas] + [cv["q_d_1"], cv["q_d_2"]], [*y, *q_d[k]])
        u = ctrl.getReal([cv[o] for o in outs])
        for name, value in zip((*meas, *outs), (*y, *u), strict=True):
            rows[name].append(value)
        rows["task_x"].append(plant.getReal([pv["task_x"]])[0])
        if k == sc.steps:
            break
        plant.setReal([pv["u_1"], pv["u_2"]], u[:2])
        ctrl.doStep(k * sc.dt, sc.dt)
        plant.doStep(k * sc.dt, sc.dt)
    for f in (plant, ctrl):
        f.terminate()
        f.freeInstance()
    cols = _compiled(sc)
    for name, values in rows.items():
        if name.startswith("thetaddot"):
            continue
        np.testing.assert_allclose(values, cols[name], rtol=0, atol=1e-9, err_msg=name)


def test_controller_state_rolls_back(fmus):
    sc, paths = fmus
    ctrl, cv = _instance(paths["controller"], "controller")
    ctrl.instantiate()
    ctrl.setupExperiment(startTime=0.0, stopTime=sc.T)
    ctrl.enterInitializationMode()
    ctrl.exitInitializationMode()
    rng = np.random.default_rng(1)
    inputs = [cv[f"{b}_{j}"] for b in ("q", "qdot", "theta", "thetadot", "i", "thetaddot",
                                        "q_d") for j in (1, 2)]
    u = [cv["u_1"], cv["u_2"], cv["e_1"]]

    def run(k0, m):
        out = []
        for k in range(k0, k0 + m):
            ctrl.setReal(inputs, list(np.sin(np.arange(len(inputs)) + 0.01 * k)))
            out.append(ctrl.getReal(u))
            ctrl.doStep(k * sc.dt, sc.dt)
        return np.array(out)

    k0 = int(rng.integers(20, 40))
    run(0, k0)
    state = ctrl.getFMUstate()
    first = run(k0, 30)
    ctrl.setFMUstate(state)
    second = run(k0, 30)
    ctrl.freeFMUstate(state)
    ctrl.terminate()
    ctrl.freeInstance()
    assert np.array_equal(first, second)
    assert np.ptp(first[:, 0]) > 0  # the memory is exercised


@pytest.mark.parametrize("name, value", [("Jm_1", -0.5), ("I_2", -1.0), ("Kp_1", float("nan")),
                                         ("Ki_2", float("inf")), ("lambda1", 0.0)])
def test_invalid_parameter_is_an_fmi_error_with_a_message(fmus, name, value):
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu, vr = _instance(paths["closed-loop"], "loop")
    messages: list = []
    fmu.instantiate(callbacks=_callbacks(messages), loggingOn=True)
    fmu.setupExperiment(startTime=0.0, stopTime=sc.T)
    fmu.enterInitializationMode()
    with pytest.raises(FMICallException):
        fmu.setReal([vr[name]], [value])
    assert any(name in m and "invalid" in m for _, m in messages), messages
    # the FMU still runs with its valid values: no NaN anywhere
    fmu.exitInitializationMode()
    fmu.doStep(0.0, 0.1)
    out = fmu.getReal(list(vr.values()))
    assert np.all(np.isfinite(out))
    fmu.terminate()
    fmu.freeInstance()


def test_tunable_parameter_rejected_during_the_run(fmus):
    from fmpy.fmi1 import FMICallException

    sc, paths = fmus
    fmu, vr = _instance(paths["plant"], "plant")
    messages: list = []
    fmu.instantiate(callbacks=_callbacks(messages))
    fmu.setupExperiment(startTime=0.0, stopTime=sc.T)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.doStep(0.0, sc.dt)
    with pytest.raises(FMICallException):
        fmu.setReal([vr["R_1"]], [-2.0])
    with pytest.raises(FMICallException):
        fmu.setReal([vr["q0_1"]], [0.1])  # fixed after initialization
    fmu.doStep(sc.dt, sc.dt)
    assert np.all(np.isfinite(fmu.getReal(list(vr.values()))))
    assert any("R_1" in m for _, m in messages)
    fmu.terminate()
    fmu.freeInstance()


def test_cli_exports_and_refuses_fmi3(tmp_path, capsys):
    _fmpy()
    out = tmp_path / "loop.fmu"
    assert main(["export", "fmu", "--kind", "plant", "--set", "simulation.T=1.0",
                 "--out", str(out)]) == 0
    assert out.is_file()
    assert main(["export", "fmu", "--fmi", "3", "--out", str(tmp_path / "x.fmu")]) == 2
    assert "not supported yet" in capsys.readouterr().err
    assert main(["export", "fmu", "--set", "controller.Kp=-x", "--out",
                 str(tmp_path / "y.fmu")]) == 2


def test_without_fmpy_export_exits_3_with_the_install_command(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "fmpy", None)  # import fmpy raises ImportError
    with pytest.raises(EnvironmentFailure):
        from fracjoint.codegen.fmu import fmi_headers
        fmi_headers()
    assert main(["export", "fmu", "--out", str(tmp_path / "z.fmu")]) == 3
    assert "pip install 'fracjoint[fmu]'" in capsys.readouterr().err
    assert shutil.which("cc") or shutil.which("gcc")
