"""The ``compiled`` backend: the closed loop run by the generated C through ctypes.

It runs the same :class:`~fracjoint.sim.closed_loop.ClosedLoop` as the CasADi backend (the
reference table, parameters and operator coefficients come from it), so the two agree to
round-off. The library is found in the build cache (``fracjoint build``); for the default
two-link structure it is built from the packaged ``generated/`` sources on first use.
"""

from __future__ import annotations

import ctypes
import json
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from fracjoint.codegen.abi import OPERATOR_KINDS, ctypes_operator, ctypes_problem
from fracjoint.codegen.build import Build, build, find_build
from fracjoint.codegen.generate import default_generated_dir
from fracjoint.derive import layout
from fracjoint.derive.errors import InputError
from fracjoint.derive.gl import GL_BLOCK
from fracjoint.derive.kinematics import rest_posture
from fracjoint.derive.operators import GLOperator, SampledOperator, SOEOperator

from .closed_loop import CHUNK, ClosedLoop, Trace
from .record import STATS, Recording, progress_bar, recorded_rows, recorded_samples

_real_p = ctypes.POINTER(ctypes.c_double)
METRICS = (*STATS, "diverged", "finished")  # fj_metrics, in order (FJ_METRIC_NAMES)


@lru_cache(maxsize=8)
def load_library(path: str) -> ctypes.CDLL:
    """The compiled library at ``path`` (loaded once per process), with its signatures."""
    lib = ctypes.CDLL(path)
    for name in ("fj_workspace_size", "fj_run", "fj_abi_problem", "fj_abi_operator",
                 "fj_state_size", "fj_advance", "fj_max_rows"):
        getattr(lib, name).restype = ctypes.c_long
    lib.fj_advance.argtypes = [ctypes.c_void_p, ctypes.c_void_p, _real_p, ctypes.c_long, _real_p,
                               _real_p]
    return lib


def library_for(n: int) -> Build:
    """A build for ``n`` links: the newest in the cache, or one made now for two links."""
    found = find_build(n)
    if found is not None:
        return found
    generated = default_generated_dir()
    links = json.loads((generated / "manifest.json").read_text())["model"]["links"]
    if links != n:
        raise InputError("--backend compiled", "model", f"a build for {n} links: run "
                         "`fracjoint generate --model FILE --out DIR` and `fracjoint build "
                         "--generated DIR` first", f"no build in the cache for {n} links")
    return build(generated)


def operator_fields(op: SampledOperator) -> tuple[str, int, int, np.ndarray]:
    """(kind, rows, terms, coefficients) of an operator as the C harness reads them."""
    c = np.ascontiguousarray(op.coefficients, dtype=float)
    if isinstance(op, GLOperator):
        return ("gl_full", op.memory_rows, GL_BLOCK, c) if op.full else \
            ("gl", op.memory_rows, 0, c)
    if isinstance(op, SOEOperator):
        return "gl_soe", op.window - 1, op.terms, c
    return "filter", op.memory_rows, 0, c


def run_compiled(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Run the loop in C, chunk by chunk; returns the same Trace as the CasADi backend."""
    sc, n = loop.scenario, loop.n
    every = int(sc.value("simulation.record_every") or 1)
    lib = load_library(library_for(n).library)
    keep = []  # arrays the C side points into

    def ptr(a):
        a = np.ascontiguousarray(a, dtype=float)
        keep.append(a)
        return a.ctypes.data_as(_real_p)

    pb = ctypes_problem(n)()
    pb.steps, pb.dt, pb.record_every = sc.steps, sc.dt, every
    pb.p, pb.k, pb.x0 = ptr(loop.p), ptr(loop.k), ptr(loop.x0)
    for i, v in enumerate(trajectory_vector(sc)):
        pb.traj[i] = v
    for field, op in zip(("outer", "inner"), loop.operators, strict=True):
        kind, rows, terms, c = operator_fields(op)
        setattr(pb, field, ctypes_operator()(OPERATOR_KINDS[kind], rows, terms, ptr(c)))
    pb.accel_filtered = int(loop.controller.accel == "filtered")
    work = np.zeros(lib.fj_workspace_size(ctypes.byref(pb)))
    state = ctypes.create_string_buffer(lib.fj_state_size())
    row = layout.output_row(n)
    out = np.zeros((CHUNK // every + 2, row.size))
    tips = np.zeros((out.shape[0], 2))
    metrics = np.zeros(len(METRICS))
    recording = Recording(n, recorded_rows(sc.steps, every))
    bar = progress_bar(sc.steps, progress)
    wall = cpu_s = 0.0
    lib.fj_begin(ctypes.byref(pb), state, work.ctypes.data_as(_real_p))
    for ref in loop.reference_chunks(CHUNK):
        q_ref = np.ascontiguousarray(ref.q)
        pb.q_ref, pb.ref_first = q_ref.ctypes.data_as(_real_p), ref.first
        start = time.perf_counter()
        cpu = time.thread_time()
        rows = lib.fj_advance(ctypes.byref(pb), state, work.ctypes.data_as(_real_p),
                              q_ref.shape[0], out.ctypes.data_as(_real_p),
                              tips.ctypes.data_as(_real_p))
        wall += time.perf_counter() - start
        cpu_s += time.thread_time() - cpu
        if rows < 0:
            raise RuntimeError("a generated function reported an error")
        lib.fj_metrics(state, metrics.ctypes.data_as(_real_p))
        done, finished = int(metrics[0]), bool(metrics[-1])
        k = recorded_samples(ref.first, done, every, done - 1 if finished else None)
        if k.size != rows:
            raise RuntimeError(f"the harness recorded {rows} rows where {k.size} were due")
        recording.append(k * sc.dt, out[:rows], ref.q[k - ref.first], ref.x[k - ref.first],
                         tips[:rows])
        if bar is not None:
            bar.update(min(done, sc.steps) - bar.n)
        if finished:
            break
    if bar is not None:
        bar.close()
    stats = dict(zip(METRICS, metrics.tolist(), strict=True))
    diverged = bool(stats.pop("diverged"))
    stats.pop("finished")
    stats["samples"] = int(stats["samples"])
    steps = stats["samples"] if diverged else sc.steps
    cols = recording.columns()
    return Trace(**cols, stats=stats, diverged=diverged, t_end=steps * sc.dt, steps=steps,
                 wall_s=wall, cpu_s=cpu_s)
def trajectory_vector(scenario) -> np.ndarray:
    """The circle of a scenario as the generated reference reads it."""
    c = scenario.circle
    return layout.trajectory_params().pack({"center": c.center, "radius": c.radius,
                                            "period": c.period, "elbow": scenario.elbow})


def write_run_file(loop: ClosedLoop, path: Path) -> None:
    """A run file for the standalone ``fracjoint_sim`` (format: ``fj_sim_main.c``)."""
    sc = loop.scenario
    q0 = next(loop.reference_chunks(1)).q[0]
    z0 = layout.reference_state(loop.n).pack({"q": q0, "lambda": 0.0,
                                              "q_rest": rest_posture(sc.model)})
    fields = [("steps", [sc.steps]), ("dt", [sc.dt]), ("p", loop.p), ("k", loop.k),
              ("x0", loop.x0), ("traj", trajectory_vector(sc)), ("z0", z0),
              ("accel_filtered", [int(loop.controller.accel == "filtered")]),
              ("record_every", [int(sc.value("simulation.record_every") or 1)])]
    lines = [f"{name} {len(values)} " + " ".join(repr(float(v)) for v in values)
             for name, values in fields]
    for name, op in zip(("outer", "inner"), loop.operators, strict=True):
        kind, rows, terms, coef = operator_fields(op)
        lines.append(f"{name} {kind} {rows} {terms} {coef.size} "
                     + " ".join(repr(float(v)) for v in coef))
    Path(path).write_text("\n".join(lines) + "\n")
