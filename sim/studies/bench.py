"""`fracjoint bench`: closed-loop speed of the backends side by side, in one run.

Also the time of a 100 x 100 stability region.

The same paper scenario on the compiled backend, the CasADi backend and a plain NumPy
loop (the plant from the SymPy rendering of the same equations, numpy.linalg.solve for
the link accelerations), for the gl-short and oustaloup operators; plus the time to
generate and to build the C sources. Then long runs: full-memory ``gl``, fixed-memory
``gl-soe`` and ``oustaloup`` at dt = 1e-4 for T = 10 s and 100 s (compiled; the CasADi
backend at T = 10 s only, about 1e4 steps/s, and its growth from T = 10 s to 100 s at
dt = 1e-3), with the growth ratio of the run time, T = 100 over T = 10. Steps per second
come from the wall time of the loop (best of the repeats) and, beside it, from its
processor time, which a machine shared with other jobs disturbs less. Figures, not
pass/fail: speed is never asserted in tests.

Then "your robot": the 7-joint Panda of ``examples/panda`` (example-robot-data's URDF,
elastic joints, assumed actuators) through ``generate``, ``build``, the compiled closed loop
and ``stability check``, each beside the target of issue 14, and its 49 actuator values
identified from a 10 s log (skipped, saying why, when example-robot-data or the ``[urdf]``
extra is missing). Last, the identification of the two-joint robot's 14 actuator values
from a 10 s log at 1 kHz (:func:`identify_figures`),
Sobol indices of ten keys from a polynomial chaos (:func:`sobol_figures`) and a failure
probability near 1e-5 by subset simulation (:func:`rare_figures`).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import sympy as sp

from fracjoint.codegen.build import build, cache_dir
from fracjoint.codegen.generate import default_generated_dir, generate, render
from fracjoint.derive import layout
from fracjoint.derive.errors import EnvironmentFailure, require
from fracjoint.derive.gl import GLStream
from fracjoint.derive.methods import FIXED_MEMORY, FULL_MEMORY, REFERENCE_RATIONAL, SHORT_MEMORY
from fracjoint.derive.model import load_model
from fracjoint.derive.operators import GLOperator
from fracjoint.derive.render import symbolic_dynamics
from fracjoint.derive.tomlfile import read_toml
from fracjoint.derive.urdf import example_robot_urdf

from ..analysis.experiment import Experiment, run_experiment
from ..analysis.identify import FREE_ACTUATOR, identify, parse_params
from ..analysis.montecarlo import Distribution, Study, evaluate_chunk
from ..analysis.region import Axis
from ..analysis.stability import check
from ..analysis.uq import Event
from ..core.batch import map_chunks, run_metrics
from ..core.closed_loop import ClosedLoop, build_closed_loop
from ..core.io import write_csv
from ..core.logs import read_log
from ..core.scenario import load_scenario
from ..core.simulate import BACKENDS
from .region import region_study
from .uq import rare_study, sobol_study

METHODS = (SHORT_MEMORY, REFERENCE_RATIONAL)
LONG_METHODS = (FULL_MEMORY, FIXED_MEMORY, REFERENCE_RATIONAL)
LONG_DT, LONG_T = 1e-4, (10.0, 100.0)


def _steps_per_s(loop: ClosedLoop, backend: str, repeats: int) -> float:
    best = min(BACKENDS[backend](loop, False).wall_s for _ in range(repeats))
    return loop.scenario.steps / best


def _timed(method: str, T: float, dt: float, backend: str, repeats: int) -> dict:
    """Wall and processor steps per second of one long run (best of ``repeats``)."""
    loop = build_closed_loop(load_scenario(overrides=[
        f'operator.method="{method}"', f"simulation.T={T}", f"simulation.dt={dt}"]))
    traces = [BACKENDS[backend](loop, False) for _ in range(repeats)]
    steps = loop.scenario.steps
    return {"steps": steps, "wall_s": min(t.wall_s for t in traces),
            "cpu_s": min(t.cpu_s for t in traces),
            "steps_per_s": steps / min(t.wall_s for t in traces),
            "cpu_steps_per_s": steps / min(t.cpu_s for t in traces)}


def _growth(runs: dict) -> dict:
    return {"growth_100_over_10": runs["100"]["wall_s"] / runs["10"]["wall_s"],
            "cpu_growth_100_over_10": runs["100"]["cpu_s"] / runs["10"]["cpu_s"]}


def long_runs() -> dict:
    """The long runs of :data:`LONG_METHODS` at dt = 1e-4, T = 10 and 100 s; growth ratios.

    Returns
    -------
    dict
        Per backend and method, the runs' times and steps/s and the growth from T = 10 to
        100 s; CasADi's full-memory over rational run time at dt = 1e-3, T = 10 s.
    """
    out: dict = {"dt": LONG_DT, "compiled": {}, "casadi": {}, "casadi_dt_1e-3": {}}
    for method in LONG_METHODS:
        runs = {f"{T:g}": _timed(method, T, LONG_DT, "compiled", 3) for T in LONG_T}
        out["compiled"][method] = {**runs, **_growth(runs)}
        out["casadi"][method] = {"10": _timed(method, 10.0, LONG_DT, "casadi", 1)}
        slow = {f"{T:g}": _timed(method, T, 1e-3, "casadi", 1) for T in LONG_T}
        out["casadi_dt_1e-3"][method] = {**slow, **_growth(slow)}
    fast = out["casadi_dt_1e-3"]
    full, rational = fast[FULL_MEMORY]["10"], fast[REFERENCE_RATIONAL]["10"]
    out["casadi_gl_over_oustaloup_dt_1e-3_T_10"] = full["wall_s"] / rational["wall_s"]
    out["casadi_gl_over_oustaloup_dt_1e-3_T_10_cpu"] = full["cpu_s"] / rational["cpu_s"]
    return out


class NumpyLoop:
    """The closed loop in plain NumPy (one joint vector per array, no CasADi)."""

    def __init__(self, loop: ClosedLoop):
        self.loop, n = loop, loop.n
        eqs = symbolic_dynamics(n)
        q, dq = sp.symbols(f"q1:{n + 1}"), sp.symbols(f"dq1:{n + 1}")
        params = [sp.Symbol("g")] + [sp.Symbol(f"{k}{j + 1}") for k in layout.PLANT_BLOCKS
                                     for j in range(n)]
        self.D = sp.lambdify([q, params], eqs["D"], "numpy")
        self.h = sp.lambdify([q, dq, params], eqs["Cqd"] + eqs["g"], "numpy")
        p = loop.p
        self.params = list(p)
        blocks = layout.plant_params(n).split(p)
        self.K, self.Jm, self.Bm, self.km = blocks["K"], blocks["Jm"], blocks["Bm"], blocks["km"]
        self.R, self.L, self.kb = blocks["R"], blocks["L"], blocks["kb"]

    def ode(self, x, u):
        s = layout.state(self.loop.n).split(x)
        q, qd, th, thd, i = (s[name] for name in layout.STATE_BLOCKS)
        spring = self.K * (th - q)
        qdd = np.linalg.solve(np.array(self.D(q, self.params), float),
                              spring - np.array(self.h(q, qd, self.params), float).ravel())
        thdd = (self.km * i - self.Bm * thd - spring) / self.Jm
        return np.concatenate([qd, qdd, thd, thdd, (u - self.R * i - self.kb * thd) / self.L])

    def run(self, steps: int) -> float:
        """Wall time of ``steps`` closed-loop steps."""
        loop, n = self.loop, self.loop.n
        g = layout.controller_params(n).split(loop.k)
        Kp, Ki, K1, vmax = g["Kp"], g["Ki"], g["K1"], g["v_max"]
        Jh, Bh, Kh, kmh = g["Jm_hat"], g["Bm_hat"], g["K_hat"], g["km_hat"]
        ops = [_NumpyOperator(op, n) for op in loop.operators]
        x, h = loop.x0.copy(), loop.scenario.dt
        start = time.perf_counter()
        for step in range(steps):
            s = layout.state(n).split(x)
            q, th, thd, i = s["q"], s["theta"], s["thetadot"], s["i"]
            thdd = (self.km * i - self.Bm * thd - self.K * (th - q)) / self.Jm
            e = loop.reference.q[step] - q
            z1 = ops[0].output(e)
            i_d = (Jh * thdd + Bh * thd + Kh * th - Kh * (loop.reference.q[step] + K1 * z1)) / kmh
            i_e = i - i_d
            u = np.clip(Kp * i_e + Ki * ops[1].output(i_e), -vmax, vmax)
            k1 = self.ode(x, u)
            k2 = self.ode(x + h / 2 * k1, u)
            k3 = self.ode(x + h / 2 * k2, u)
            k4 = self.ode(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return time.perf_counter() - start


class _NumpyOperator:
    """Output and memory update of a sampled operator on numpy arrays."""

    def __init__(self, op, n: int):
        self.gl = isinstance(op, GLOperator)
        if self.gl:
            self.stream = GLStream(op.alpha, op.h, op.memory_rows + 1, n)
        else:
            self.ss, self.x = op.ss, np.zeros((op.memory_rows, n))

    def output(self, u):
        if self.gl:
            return self.stream.step(u)
        y = (self.ss.C @ self.x).ravel() + self.ss.D[0, 0] * u
        self.x = self.ss.A @ self.x + self.ss.B @ u[None, :]
        return y


BATCH_RUNS, BATCH_REPEATS, STUDY_SAMPLES = 400, 3, 1000


def batch_figures(runs: int = BATCH_RUNS, samples: int = STUDY_SAMPLES) -> dict:
    """Batches of compiled runs (paper scenario, oustaloup, dt = 1e-3, T = 10 s, Ki swept)
    through the batch layer: runs/s on 1 worker (this process) and on 2 local worker
    processes, from wall time and from processor time (this process and its workers), best
    of three alternating repeats each, the scaling 1 -> 2 against linear; and a Monte Carlo
    study (estimate factor and payload) in samples/s on all cores. The load average is
    recorded: on a machine shared with other jobs the wall-time figures say more about them
    than about the batch.

    Parameters
    ----------
    runs : int
        Runs in a batch.
    samples : int
        Samples of the Monte Carlo study.

    Returns
    -------
    dict
        The runs/s and samples/s figures, the scaling and the load average.
    """
    def cpu() -> float:
        own = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # workers, once reaped
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    sc = load_scenario(overrides=[f'operator.method="{REFERENCE_RATIONAL}"'])
    scenarios = [sc.updated({"controller.Ki": float(v)}) for v in np.linspace(0.3, 0.7, runs)]
    run_metrics(scenarios[:2], "compiled", workers=1, progress=False)  # library, kept pieces
    wall, proc = {1: math.inf, 2: math.inf}, {1: math.inf, 2: math.inf}
    for _ in range(BATCH_REPEATS):  # alternating, best of the repeats for each
        for workers in (1, 2):
            start, used = time.perf_counter(), cpu()
            run_metrics(scenarios, "compiled", workers=workers, progress=False, scheduler="")
            wall[workers] = min(wall[workers], time.perf_counter() - start)
            proc[workers] = min(proc[workers], cpu() - used)
    estimates = tuple(f"controller.estimates.{k}" for k in ("Jm", "Bm", "K"))
    study = Study(sc, (Distribution("uniform", estimates, 0.2, 1.8),
                       Distribution("lognormal", ("model.scale.m",), 1.0, 0.2)), seed=0)
    evaluate_chunk(study, [0])
    start = time.perf_counter()
    map_chunks(evaluate_chunk, study, list(range(samples)), progress=False, scheduler="")
    study_s = time.perf_counter() - start
    return {"runs": runs, "runs_per_s": {str(w): runs / t for w, t in wall.items()},
            "runs_per_cpu_s": {str(w): runs / t for w, t in proc.items()},
            "scaling_1_to_2": wall[1] / (2 * wall[2]),
            "cpu_efficiency_1_to_2": proc[1] / proc[2],
            "study_samples": samples, "study_s": study_s,
            "study_samples_per_s": samples / study_s, "load_average": os.getloadavg()[0]}


def batch_table(b: dict) -> list[str]:
    """The batch figures as Markdown.

    Parameters
    ----------
    b : dict
        What :func:`batch_figures` returns.

    Returns
    -------
    list of str
        The lines.
    """
    r, c = b["runs_per_s"], b["runs_per_cpu_s"]
    return [f"Batches ({b['runs']} compiled runs of the paper scenario with "
            f"{REFERENCE_RATIONAL}, dt = 1e-3, through the batch layer): {r['1']:.0f} runs/s "
            f"on one worker, {r['2']:.0f} on two local workers, "
            f"{100 * b['scaling_1_to_2']:.0f}% of linear scaling; per "
            f"processor-second {c['1']:.0f} runs on one worker and {c['2']:.0f} on two "
            f"({100 * b['cpu_efficiency_1_to_2']:.0f}%: what two workers cost beyond one). "
            f"Monte Carlo (linear verdict and compiled run per sample, {b['study_samples']} "
            f"samples on all cores): {b['study_samples_per_s']:.0f} samples/s, so a "
            f"10,000-sample study takes about {10000 / b['study_samples_per_s'] / 60:.1f} min. "
            f"Load average {b['load_average']:.1f} during the figures."]


#: The Panda example of a source checkout (model file, scenario) and, in example-robot-data,
#: the URDF it names.
PANDA_EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "panda"
PANDA_URDF = "panda_description/urdf/panda.urdf"
#: Issue 14's targets for the Panda: ``generate`` within 30 s, the compiled closed loop at
#: 2e5 steps/s or more, ``stability check`` within 10 s.
URDF_TARGETS = {"generate_s": 30.0, "steps_per_s": 2e5, "stability_check_s": 10.0}
URDF_FUNCTIONS = ("fj_plant_ode", "fj_plant_rk4", "fj_fk")
URDF_AMPLITUDE = 0.2  # rad on every joint: the joint path the speed is measured on


def urdf_figures(example: Path = PANDA_EXAMPLE, repeats: int = 7) -> dict:
    """The Panda of ``example`` with example-robot-data's URDF (copied into a temporary
    folder with the model file and scenario): ``generate`` time and operation counts, the
    build time, compiled steps/s on a joint path (the example's rest posture, every joint
    swinging by :data:`URDF_AMPLITUDE`; the C run only, best of ``repeats``) and the
    ``stability check`` time at the circle's start pose, in fresh processes (the first with
    the build cache as found, then warm).

    Parameters
    ----------
    example : Path
        The example's folder (``panda.toml``, ``circle.toml``).
    repeats : int
        Repeats of each compiled run (the best counts).

    Returns
    -------
    dict
        The figures and their targets, or ``{"skipped": why}`` when something is missing.
    """
    urdf = example_robot_urdf(PANDA_URDF)
    if urdf is None:
        return {"skipped": "example-robot-data is not installed (pip install example-robot-data)"}
    if not (example / "panda.toml").is_file():
        return {"skipped": f"the example {example} is missing (a source checkout has it)"}
    try:
        require("yourdfpy", "urdf")
    except EnvironmentFailure as exc:
        return {"skipped": str(exc)}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in ("panda.toml", "circle.toml"):
            shutil.copyfile(example / name, folder / name)
        shutil.copyfile(urdf, folder / read_toml(example / "panda.toml")["urdf"])
        return _urdf_run(folder, repeats)


def _urdf_run(folder: Path, repeats: int) -> dict:
    start = time.perf_counter()
    model = load_model(folder / "panda.toml")
    files = generate(model, folder / "generated")
    out: dict = {"robot": model.name, "joints": model.n, "targets": URDF_TARGETS,
                 "generate_s": time.perf_counter() - start}
    functions = json.loads(files["manifest.json"])["functions"]
    out["operations"] = {f["name"]: f["operations"] for f in functions
                         if f["name"] in URDF_FUNCTIONS}
    start = time.perf_counter()
    build(folder / "generated")  # into the build cache, where the compiled backend looks
    out["build_s"] = time.perf_counter() - start

    circle = load_scenario(folder / "circle.toml")
    path = circle.updated({"trajectory.kind": "joint",
                           "trajectory.q0": circle.value("trajectory.rest"),
                           "trajectory.amplitude": URDF_AMPLITUDE})
    out["amplitude_rad"], out["compiled"] = URDF_AMPLITUDE, {}
    for method in METHODS:
        loop = build_closed_loop(path.updated({"operator.method": method}))
        traces = [BACKENDS["compiled"](loop, False) for _ in range(repeats)]
        best = min(traces, key=lambda t: t.wall_s)
        out["compiled"][method] = {
            "steps": best.steps, "diverged": best.diverged,
            "steps_per_s": best.steps / best.wall_s,
            "cpu_steps_per_s": best.steps / min(t.cpu_s for t in traces)}

    cache, scenario = cache_dir() / "functions", str(folder / "circle.toml")
    before = set(cache.glob("*.so"))
    first, report = _fresh(_timed_check, scenario)
    cold = bool(set(cache.glob("*.so")) - before)  # this run compiled the loop functions
    out["stability_check"] = {"first_s": first, "first_cold": cold,
                              "warm_s": _fresh(_timed_check, scenario)[0],
                              "stable": report["stable"], "pose": report["pose"]}
    out["load_average"] = os.getloadavg()[0]
    out["identify"] = identify_figures(model, target_s=PANDA_IDENTIFY_TARGET_S)
    return out


def _timed_check(scenario_file: str) -> tuple[float, dict]:
    """Seconds to load a scenario and check its stability, and the report."""
    start = time.perf_counter()
    report = check(load_scenario(scenario_file))
    return time.perf_counter() - start, report


def _fresh(task, *args):
    """``task(*args)`` in a fresh interpreter (nothing derived or loaded yet, as a command)."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(task, *args).result()


def urdf_table(u: dict) -> list[str]:
    """The Panda figures as Markdown, each beside its target.

    Parameters
    ----------
    u : dict
        What :func:`urdf_figures` returns.

    Returns
    -------
    list of str
        The lines.
    """
    if "skipped" in u:
        return [f"Your robot (the Panda from its URDF): skipped: {u['skipped']}."]
    t, s = u["targets"], u["stability_check"]
    rows = [f"Your robot: the {u['joints']}-joint Panda from example-robot-data's URDF with "
            "elastic joints (actuator data assumed, `examples/panda`), in the same run, each "
            "figure beside the target of issue 14:", "",
            "| figure | measured | target | measured / target |", "|---|---:|---:|---:|",
            f"| `generate` (read the URDF, derive, write the C) | {u['generate_s']:.2f} s | "
            f"≤ {t['generate_s']:g} s | {u['generate_s'] / t['generate_s']:.2f} |"]
    for m in METHODS:
        c = u["compiled"][m]
        rows.append(f"| compiled closed loop, {m} ({c['steps']} steps"
                    f"{', diverged' if c['diverged'] else ''}) | {c['steps_per_s']:.3g} steps/s "
                    f"({c['cpu_steps_per_s']:.3g}) | ≥ {t['steps_per_s']:.3g} steps/s | "
                    f"{c['steps_per_s'] / t['steps_per_s']:.2f} |")
    limit = t["stability_check_s"]
    for label, key in ((f"first, {'cold' if s['first_cold'] else 'warm'}", "first_s"),
                       ("warm", "warm_s")):
        rows.append(f"| `stability check` at the start pose, {label} | {s[key]:.2f} s | "
                    f"≤ {limit:g} s | {s[key] / limit:.2f} |")
    i = u["identify"]
    rows.append(f"| `identify`: {i['free']} actuator values from a {i['rows']}-row chirp log, "
                f"{'cold' if i['cold'] else 'warm'} | {i['wall_s']:.0f} s | ≤ "
                f"{i['target_s']:g} s | {i['wall_s'] / i['target_s']:.2f} |")
    ops = ", ".join(f"`{name}` {count}" for name, count in u["operations"].items())
    return [*rows, "", f"Operations (manifest): {ops}. Building the C took {u['build_s']:.2f} "
            f"s. Steps/s from the wall time of the C run (from its processor time in brackets), "
            f"best of the repeats, on a joint path: the example's rest posture, every joint "
            f"swinging by {u['amplitude_rad']:g} rad. The stability check (load the scenario, "
            f"check it) runs in a fresh process, its start and imports not counted; cold: "
            f"that run built the compiled loop functions into the build cache, warm: they were "
            f"there. The loop is "
            f"{'stable' if s['stable'] else 'UNSTABLE'} at the start pose. The fit (a true "
            f"Panda 10–30% off the model file, per joint; encoder and current noise): "
            f"{i['iterations']} IPOPT iterations, largest error {100 * i['max_error']:.2g}% "
            f"of the true value, the truth inside {i['covered']} of the {i['free']} 95% "
            f"intervals; cold: the fit compiled its RK4 step and Jacobian (-O1, about a "
            f"minute), warm: they were in the build cache. Load average "
            f"{u['load_average']:.1f} during the figures."]


#: The "true" robot of the identification figures (here and in the README's chain): each
#: actuator value of the paper's model file times a factor, joint 1 and joint 2.
TRUE_FACTORS = {"Jm": (1.3, 0.8), "Bm": (0.75, 1.25), "K": (0.8, 1.2), "km": (1.15, 0.9),
                "R": (1.2, 0.85), "L": (0.8, 1.25), "kb": (1.1, 0.9)}
IDENTIFY_TARGET_S = 60.0  # issue 21: a two-joint 10 s log at 1 kHz, 14 free values
PANDA_IDENTIFY_TARGET_S = 600.0  # issue 21: the Panda, 10 s, its 49 actuator values


def true_robot(model=None):
    """A robot unlike its model file, to identify.

    Parameters
    ----------
    model : Model or SpatialModel, optional
        The model file's robot (default the paper's).

    Returns
    -------
    Model or SpatialModel
        ``model`` with every actuator value times :data:`TRUE_FACTORS` (joint 1's, joint
        2's, joint 1's again, ... on a longer chain).
    """
    model = model or load_model()
    return model.replace(name="true_robot", **{
        k: np.asarray(getattr(model, k)) * np.resize(f, model.n) for k, f in TRUE_FACTORS.items()})


def identify_figures(model=None, T: float = 10.0, target_s: float = IDENTIFY_TARGET_S) -> dict:
    """Identify the actuator values of a robot from a noisy ``T`` s chirp log at 1 kHz of
    :func:`true_robot` (written and read back as CSV), starting from the model file's values.

    Parameters
    ----------
    model : Model or SpatialModel, optional
        The model file's robot (default the paper's two-joint one).
    T : float
        The log's length in seconds.
    target_s : float
        The time to compare with.

    Returns
    -------
    dict
        ``wall_s``, ``cpu_s``, ``iterations``, ``free``, ``rows``, the largest relative error
        of an estimate (``max_error``), how many 95% intervals hold the truth (``covered``),
        whether the fit compiled its step (``cold``) and the ``target_s``.
    """
    model = model or load_model()
    truth = true_robot(model)
    cache = cache_dir() / "functions"
    before = set(cache.glob("*.so"))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.csv"
        write_csv(path, run_experiment(Experiment(T=T, seed=1), truth))
        start, cpu = time.perf_counter(), time.process_time()
        log = read_log(path, model.n)
        params = parse_params(model, list(FREE_ACTUATOR))
        result = identify(model, [log], params)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    true = np.array([getattr(truth, p.key)[p.joint] for p in params])
    ci = result.ci95()
    return {"wall_s": wall, "cpu_s": cpu, "iterations": result.iterations, "free": len(params),
            "rows": int(log.t.size), "max_error": float(np.max(np.abs(result.estimate / true
                                                                        - 1))),
            "covered": int(np.sum((ci[:, 0] <= true) & (true <= ci[:, 1]))),
            "cold": bool(set(cache.glob("*.so")) - before), "target_s": target_s,
            "load_average": os.getloadavg()[0]}


#: The Sobol figure's ten keys about the paper scenario (its gains, estimates 0.2 x true):
#: (kind, key, a, b) as ``montecarlo --uniform KEY=LO:HI`` / ``--lognormal KEY=MEDIAN:SIGMA``.
SOBOL_KEYS = (*(("uniform", f"controller.estimates.{k}", 0.15, 0.25) for k in ("Jm", "Bm", "K")),
              ("uniform", "controller.estimates.km", 0.9, 1.1),
              *(("lognormal", f"model.scale.{k}", 1.0, 0.1) for k in ("Jm", "K", "R", "L", "kb")),
              ("lognormal", "model.scale.m", 1.0, 0.25))
SOBOL_RUNS = 4096
SOBOL_TARGET = {"width": 0.05, "seconds": 600.0}  # issue 24: every 95% interval, 10 min


def _ten_keys():
    """The paper scenario (Oustaloup operator) and the distributions of :data:`SOBOL_KEYS`."""
    return (load_scenario(overrides=[f'operator.method="{REFERENCE_RATIONAL}"']),
            tuple(Distribution(kind, (key,), a, b) for kind, key, a, b in SOBOL_KEYS))


def sobol_figures(runs: int = SOBOL_RUNS) -> dict:
    """Sobol indices of :data:`SOBOL_KEYS` from a polynomial chaos on ``runs`` compiled runs
    of the paper scenario (Oustaloup operator), every output of ``montecarlo --sobol``.

    Parameters
    ----------
    runs : int
        Runs of the chaos's design.

    Returns
    -------
    dict
        ``runs``, ``wall_s``, the ``widest`` and ``median`` 95% interval over every index and
        output, Q² per output (``q2``), the chaos's ``warnings`` and the ``target``.
    """
    scenario, dists = _ten_keys()
    with tempfile.TemporaryDirectory() as tmp:
        report = sobol_study(scenario, dists, runs, 1, Path(tmp), method="pce", progress=False)
    widths = [hi - lo for output in report["outputs"].values() for index in output.values()
              for lo, hi in (index["S1_ci95"], index["ST_ci95"])]
    return {"runs": runs, "wall_s": report["wall_s"], "widest": max(widths),
            "median": float(np.median(widths)),
            "q2": {k: v["q2"] for k, v in report["surrogate"].items()},
            "warnings": report["warnings"], "target": SOBOL_TARGET,
            "load_average": os.getloadavg()[0]}


#: The rare event about the same ten keys: the arm loses the circle by more than 11 rad
#: (about 1.5e-5; its tail is a heavy payload on the paper's gains, which saturate the drive).
RARE_EVENT, RARE_LEVEL = Event("e_max", True, 11.0), 2000  # subset simulation: per level
RARE_TARGET = {"runs": 30000, "cov": 0.3}  # issue 24: a P near 1e-5 in so many runs, this CoV


def rare_figures(samples: int = RARE_LEVEL) -> dict:
    """P(:data:`RARE_EVENT`) over :data:`SOBOL_KEYS` by subset simulation (``montecarlo
    --rare``) on the paper scenario (Oustaloup operator), seed 1.

    Parameters
    ----------
    samples : int
        Points per level.

    Returns
    -------
    dict
        ``event``, ``estimate``, ``cov``, ``runs``, ``wall_s``, the design point's values
        (``design_point``) and the ``target``.
    """
    scenario, dists = _ten_keys()
    with tempfile.TemporaryDirectory() as tmp:
        report = rare_study(scenario, dists, RARE_EVENT, samples, 1, Path(tmp), progress=False)
    return {k: report[k] for k in ("event", "estimate", "cov", "runs", "wall_s",
                                   "design_point")} | {
        "samples": samples, "target": RARE_TARGET, "load_average": os.getloadavg()[0]}


def cli_startup(runs: int = 5) -> float:
    """Median wall time of ``fracjoint --help`` in a fresh process (what every command costs
    before it does anything).

    Parameters
    ----------
    runs : int
        Fresh processes to take the median of.

    Returns
    -------
    float
        Seconds.
    """
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", "--help"], check=True,
                       capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench(numpy_steps: int = 1000) -> dict:
    """Run every figure.

    Parameters
    ----------
    numpy_steps : int
        Steps of the plain NumPy loop per operator.

    Returns
    -------
    dict
        The JSON report of ``fracjoint bench --json``.
    """
    report: dict = {"cli_help_s": cli_startup(), "compiled_steps_per_s": {},
                    "casadi_steps_per_s": {}, "numpy_steps_per_s": {}}
    start = time.perf_counter()
    render(load_model())
    report["generate_s"] = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        build(default_generated_dir(), Path(tmp))
        report["build_s"] = time.perf_counter() - start
    for method in METHODS:
        loop = build_closed_loop(load_scenario(overrides=[f'operator.method="{method}"']))
        report["compiled_steps_per_s"][method] = _steps_per_s(loop, "compiled", 7)
        report["casadi_steps_per_s"][method] = _steps_per_s(loop, "casadi", 1)
        report["numpy_steps_per_s"][method] = numpy_steps / NumpyLoop(loop).run(numpy_steps)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        region_study(load_scenario(), Axis(("controller.Kp",), np.linspace(0.02, 0.6, 100)),
                     Axis(("controller.Ki",), np.linspace(0.05, 2.0, 100)), Path(tmp),
                     progress=False)  # timed as before: the map and its files
        report["region_100x100_s"] = time.perf_counter() - start
    report["compiled_over_casadi"] = {m: report["compiled_steps_per_s"][m]
                                      / report["casadi_steps_per_s"][m] for m in METHODS}
    report["compiled_over_numpy"] = {m: report["compiled_steps_per_s"][m]
                                     / report["numpy_steps_per_s"][m] for m in METHODS}
    report["long_runs"] = long_runs()
    report["batch"] = batch_figures()
    report["urdf"] = urdf_figures()
    report["identify"] = identify_figures()
    report["sobol"] = sobol_figures()
    report["rare"] = rare_figures()
    return report


def table(report: dict) -> str:
    """The figures as Markdown: the backends' table, then the long runs, batches and Panda.

    Parameters
    ----------
    report : dict
        What :func:`bench` returns.

    Returns
    -------
    str
        The Markdown text.
    """
    rows = ["| operator | compiled [steps/s] | CasADi [steps/s] | NumPy [steps/s] | "
            "compiled / CasADi | compiled / NumPy |", "|---|---:|---:|---:|---:|---:|"]
    for m in METHODS:
        rows.append(f"| {m} | {report['compiled_steps_per_s'][m]:.3g} | "
                    f"{report['casadi_steps_per_s'][m]:.3g} | {report['numpy_steps_per_s'][m]:.3g}"
                    f" | {report['compiled_over_casadi'][m]:.0f} | "
                    f"{report['compiled_over_numpy'][m]:.0f} |")
    rows.append("")
    rows.append(f"Generating the C sources took {report['generate_s']:.2f} s, building them "
                f"{report['build_s']:.2f} s; a 100 x 100 stability region (Kp x Ki) "
                f"{report['region_100x100_s']:.1f} s on all cores; `fracjoint --help` "
                f"{report['cli_help_s']:.2f} s (median of 5).")
    rows += ["", *long_table(report["long_runs"])]
    rows += ["", *batch_table(report["batch"])]
    rows += ["", *urdf_table(report["urdf"])]
    i = report["identify"]
    rows += ["", f"Identification (`fracjoint identify`): {i['free']} actuator values of the "
             f"two-joint robot from a {i['rows']}-row chirp log (1 kHz, encoder and current "
             f"noise), read from CSV and fitted in {i['wall_s']:.1f} s ({i['cpu_s']:.1f} s of "
             f"processor time, {i['iterations']} IPOPT iterations; target ≤ "
             f"{i['target_s']:g} s: {i['wall_s'] / i['target_s']:.2f} of it); largest error "
             f"{100 * i['max_error']:.2g}% of the true value. Load average "
             f"{i['load_average']:.1f}."]
    u = report["sobol"]
    q2 = ", ".join(f"{k} {v:.3f}" for k, v in u["q2"].items())
    rows += ["", f"Sobol indices (`montecarlo --sobol {u['runs']} --sobol-method pce`): ten "
             f"keys about the paper scenario, every output, in {u['wall_s']:.0f} s (target ≤ "
             f"{u['target']['seconds']:g} s); widest 95% interval {u['widest']:.3f} (target "
             f"≤ {u['target']['width']:g}), median {u['median']:.4f}; Q² {q2}"
             + (f"; {len(u['warnings'])} warning(s): Q² below 0.9" if u["warnings"] else "")
             + f". Load average {u['load_average']:.1f}."]
    r = report["rare"]
    mass = r["design_point"].get("model.scale.m") if r["design_point"] else None
    rows += ["", f"A rare failure (`montecarlo --rare '{r['event']}' --samples {r['samples']}`,"
             f" the same ten keys): P = {r['estimate']:.3g}, coefficient of variation "
             f"{r['cov']:.2f} (target ≤ {r['target']['cov']:g}), from {r['runs']} runs "
             f"(target ≤ {r['target']['runs']}) in {r['wall_s']:.0f} s"
             + (f"; the most probable failure carries {mass:.2f} x the payload" if mass else "")
             + f". Load average {r['load_average']:.1f}."]
    return "\n".join(rows) + "\n"


def long_table(long: dict) -> list[str]:
    """The long runs as Markdown rows (steps/s from wall time, processor time in brackets).

    Parameters
    ----------
    long : dict
        What :func:`long_runs` returns.

    Returns
    -------
    list of str
        The lines.
    """
    def fig(run: dict) -> str:
        return f"{run['steps_per_s']:.3g} ({run['cpu_steps_per_s']:.3g})"

    def growth(runs: dict) -> str:
        return f"{runs['growth_100_over_10']:.1f} ({runs['cpu_growth_100_over_10']:.1f})"

    rows = [f"Long runs at dt = {long['dt']:g} s: steps/s from the wall time of the loop (from "
            "its processor time in brackets), growth = run time at T = 100 s over T = 10 s "
            "(processor time in brackets):",
            "", "| operator | compiled, T = 10 s | compiled, T = 100 s | growth | "
            "CasADi, T = 10 s | CasADi at dt = 1e-3: T = 10 s | T = 100 s | growth |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in LONG_METHODS:
        c, a, b = long["compiled"][m], long["casadi"][m], long["casadi_dt_1e-3"][m]
        rows.append(f"| {m} | {fig(c['10'])} | {fig(c['100'])} | {growth(c)} | {fig(a['10'])} | "
                    f"{fig(b['10'])} | {fig(b['100'])} | {growth(b)} |")
    rows += ["", "The CasADi backend at dt = 1e-4 and T = 100 s (1e6 steps, about two minutes "
             f"per operator) is left out; its growth is shown at dt = 1e-3. CasADi {FULL_MEMORY} "
             f"over {REFERENCE_RATIONAL}, run time at dt = 1e-3, T = 10 s: "
             f"{long['casadi_gl_over_oustaloup_dt_1e-3_T_10']:.2f} (processor time "
             f"{long['casadi_gl_over_oustaloup_dt_1e-3_T_10_cpu']:.2f})."]
    return rows
