"""The ``compiled`` backend: the closed loop run by the generated C through ctypes.

It runs the same :class:`~fracjoint.sim.closed_loop.ClosedLoop` as the CasADi backend (the
reference table, parameters and operator coefficients come from it), so the two agree to
round-off. The library is found in the build cache (``fracjoint build``); for the default
two-link structure it is the build of exactly the packaged ``generated/`` sources and this
harness, made on first use.
"""

from __future__ import annotations

import ctypes
import json
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from fracjoint.codegen.abi import (
    OPERATOR_FIELDS,
    OPERATOR_KINDS,
    ctypes_operator,
    ctypes_problem,
    problem_fields,
    trajectory_vector,
)
from fracjoint.codegen.build import (
    Build,
    build,
    build_digest,
    cache_dir,
    find_build,
)
from fracjoint.codegen.generate import default_generated_dir
from fracjoint.derive import layout
from fracjoint.derive.errors import InputError
from fracjoint.derive.kinematics import Circle, rest_posture
from fracjoint.derive.methods import operator_fields

from .closed_loop import ClosedLoop, Trace, hold_voltage
from .record import STATS, Recording, progress_bar, recorded_rows, recorded_samples
from .resources import CHUNK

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


def library_for(structure: layout.Structure | int) -> Build:
    """A build of the current harness for a chain structure (an int: planar n links).

    The packaged sources' structure (two planar links): the cache's build of exactly these
    sources, made now if there is none, so a build of an older harness is never run. Other
    chains: the newest build in the cache, which must have the ABI of this fracjoint (else:
    rebuild it).
    """
    s = layout.as_structure(structure)
    generated = default_generated_dir()
    model = json.loads((generated / "manifest.json").read_text())["model"]
    if layout.Structure(model.get("kind", "planar"), model["links"]) == s:
        record = cache_dir() / build_digest(generated) / "build.json"
        found = Build(**json.loads(record.read_text())) if record.is_file() else None
        if found is None or not Path(found.library).is_file() or not abi_matches(found):
            found = build(generated)
        return found
    found, what = find_build(s), f"{s.n} {s.kind} joints"
    if found is None:
        raise InputError(cache_dir(), "model", f"a build for {what}: run "
                         "`fracjoint generate --model FILE --out DIR` and `fracjoint build "
                         "--generated DIR` first", f"no build in the cache for {what}")
    if not abi_matches(found):
        raise InputError(cache_dir(), "model", f"a build for {what} made by this "
                         "fracjoint: run `fracjoint generate --model FILE --out DIR` and "
                         "`fracjoint build --generated DIR` again", f"{found.library} has "
                         "another ABI")
    return found


def abi_matches(b: Build) -> bool:
    """Whether the library's structs are laid out as this fracjoint's ctypes binding."""
    lib = load_library(b.library)
    if not hasattr(lib, "fj_state_size"):
        return False
    for fields, struct, export in ((problem_fields(b.structure), ctypes_problem(b.structure),
                                    lib.fj_abi_problem),
                                   (OPERATOR_FIELDS, ctypes_operator(), lib.fj_abi_operator)):
        offsets = (ctypes.c_long * len(fields))()
        if export(offsets) != ctypes.sizeof(struct) or list(offsets) != [
                getattr(struct, f.name).offset for f in fields]:
            return False
    return True


class _Problem:
    """The ``fj_problem`` of a loop and the arrays it points into (alive as long as it is)."""

    def __init__(self, loop: ClosedLoop, every: int):
        sc = loop.scenario
        self.keep: list[np.ndarray] = []
        pb = ctypes_problem(loop.structure)()
        pb.steps, pb.dt, pb.record_every = sc.steps, sc.dt, every
        pb.p, pb.k, pb.x0 = self._ptr(loop.p), self._ptr(loop.k), self._ptr(loop.x0)
        for i, v in enumerate(trajectory_vector(sc)):
            pb.traj[i] = v
        for field, op in zip(("outer", "inner"), loop.operators, strict=True):
            kind, rows, terms, c = operator_fields(op)
            setattr(pb, field,
                    ctypes_operator()(OPERATOR_KINDS[kind], rows, terms, self._ptr(c)))
        pb.accel_filtered = int(loop.controller.accel == "filtered")
        pb.delay_steps = sc.delay_steps
        pb.u_hold = self._ptr(hold_voltage(loop))
        self.pb = pb

    def _ptr(self, a: np.ndarray):
        a = np.ascontiguousarray(a, dtype=float)
        self.keep.append(a)
        return a.ctypes.data_as(_real_p)


def _stats(metrics: np.ndarray) -> tuple[dict, bool]:
    """(full-rate stats, diverged) from ``fj_metrics``."""
    stats = dict(zip(METRICS, metrics.tolist(), strict=True))
    diverged = bool(stats.pop("diverged"))
    stats.pop("finished")
    stats["samples"] = int(stats["samples"])
    return stats, diverged


@lru_cache(maxsize=4)
def process_library(structure: layout.Structure | int) -> ctypes.CDLL:
    """The library of a structure, found once per process (every run of a batch uses it)."""
    return load_library(library_for(structure).library)


def run_compiled_metrics(loop: ClosedLoop, lib: ctypes.CDLL | None = None) -> Trace:
    """The run's metrics only: one C call for the whole run (per reference piece when the
    reference is too large to hold), nothing recorded; the Trace's arrays are empty.

    The metrics are those of :func:`run_compiled` (the harness folds them in at every
    sample either way).
    """
    sc, n = loop.scenario, loop.n
    lib = lib or process_library(loop.structure)
    pb = (prob := _Problem(loop, sc.steps + 1)).pb  # records samples 0 and the last only
    work = np.zeros(lib.fj_workspace_size(ctypes.byref(pb)))
    w = work.ctypes.data_as(_real_p)
    state = ctypes.create_string_buffer(lib.fj_state_size())
    out = np.zeros((3, layout.output_row(n).size))
    metrics = np.zeros(len(METRICS))
    wall = cpu_s = 0.0
    lib.fj_begin(ctypes.byref(pb), state, w)
    for ref in loop.reference_chunks(sc.steps + 1):
        q_ref = np.ascontiguousarray(ref.q)
        pb.q_ref, pb.ref_first = q_ref.ctypes.data_as(_real_p), ref.first
        start, cpu = time.perf_counter(), time.thread_time()
        rows = lib.fj_advance(ctypes.byref(pb), state, w, q_ref.shape[0],
                              out.ctypes.data_as(_real_p), None)
        wall += time.perf_counter() - start
        cpu_s += time.thread_time() - cpu
        if rows < 0:
            raise RuntimeError("a generated function reported an error")
        lib.fj_metrics(state, metrics.ctypes.data_as(_real_p))
        if metrics[-1]:  # finished
            break
    del prob
    stats, diverged = _stats(metrics)
    steps = stats["samples"] if diverged else sc.steps
    empty = Recording(n, loop.structure.task_dim, 0).columns()
    return Trace(**empty, stats=stats, diverged=diverged, t_end=steps * sc.dt, steps=steps,
                 wall_s=wall, cpu_s=cpu_s)


def run_compiled(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Run the loop in C, chunk by chunk; returns the same Trace as the CasADi backend."""
    sc, n = loop.scenario, loop.n
    every = int(sc.value("simulation.record_every") or 1)
    lib = load_library(library_for(loop.structure).library)
    pb = (prob := _Problem(loop, every)).pb
    work = np.zeros(lib.fj_workspace_size(ctypes.byref(pb)))
    state = ctypes.create_string_buffer(lib.fj_state_size())
    row = layout.output_row(n)
    out = np.zeros((CHUNK // every + 2, row.size))
    tips = np.zeros((out.shape[0], loop.structure.task_dim))
    metrics = np.zeros(len(METRICS))
    recording = Recording(n, loop.structure.task_dim, recorded_rows(sc.steps, every))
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
    del prob
    stats, diverged = _stats(metrics)
    steps = stats["samples"] if diverged else sc.steps
    cols = recording.columns()
    return Trace(**cols, stats=stats, diverged=diverged, t_end=steps * sc.dt, steps=steps,
                 wall_s=wall, cpu_s=cpu_s)


def write_run_file(loop: ClosedLoop, path: Path) -> None:
    """A run file for the standalone ``fracjoint_sim`` (format: ``fj_sim_main.c``)."""
    sc = loop.scenario
    q0 = next(loop.reference_chunks(1)).q[0]
    if not isinstance(sc.trajectory, Circle):
        raise InputError(sc.source, "trajectory.kind", "'circle' for the standalone "
                         "fracjoint_sim (it computes the reference itself)", "joint")
    z0 = layout.reference_state(loop.structure).pack({"q": q0, "lambda": 0.0,
                                              "q_rest": rest_posture(sc.model, sc.rest)})
    fields = [("steps", [sc.steps]), ("dt", [sc.dt]), ("p", loop.p), ("k", loop.k),
              ("x0", loop.x0), ("traj", trajectory_vector(sc)), ("z0", z0),
              ("accel_filtered", [int(loop.controller.accel == "filtered")]),
              ("record_every", [int(sc.value("simulation.record_every") or 1)]),
              ("delay_steps", [sc.delay_steps]), ("u_hold", hold_voltage(loop))]
    lines = [f"{name} {len(values)} " + " ".join(repr(float(v)) for v in values)
             for name, values in fields]
    for name, op in zip(("outer", "inner"), loop.operators, strict=True):
        kind, rows, terms, coef = operator_fields(op)
        lines.append(f"{name} {kind} {rows} {terms} {coef.size} "
                     + " ".join(repr(float(v)) for v in coef))
    Path(path).write_text("\n".join(lines) + "\n")
