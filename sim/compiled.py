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

from fracjoint.codegen.build import Build, build, find_build
from fracjoint.codegen.generate import default_generated_dir
from fracjoint.derive.errors import InputError
from fracjoint.derive.kinematics import rest_posture
from fracjoint.derive.operators import GLOperator, SampledOperator

from .closed_loop import ClosedLoop, Trace

_real_p = ctypes.POINTER(ctypes.c_double)


class _Operator(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("rows", ctypes.c_int), ("c", _real_p)]


@lru_cache(maxsize=8)
def _problem_type(n: int) -> type[ctypes.Structure]:
    class Problem(ctypes.Structure):
        _fields_ = [("steps", ctypes.c_long), ("dt", ctypes.c_double), ("p", _real_p),
                    ("k", _real_p), ("x0", _real_p), ("q_ref", _real_p),
                    ("traj", ctypes.c_double * 5), ("z0", ctypes.c_double * (2 * n + 2)),
                    ("outer", _Operator), ("inner", _Operator), ("accel_filtered", ctypes.c_int)]
    return Problem


@lru_cache(maxsize=8)
def _library(path: str) -> ctypes.CDLL:
    lib = ctypes.CDLL(path)
    lib.fj_workspace_size.restype = ctypes.c_long
    lib.fj_run.restype = ctypes.c_long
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


def operator_fields(op: SampledOperator) -> tuple[int, int, np.ndarray]:
    """(kind, rows, coefficients) of an operator as the C harness reads them."""
    kind = 0 if isinstance(op, GLOperator) else 1
    return kind, op.memory_rows, np.ascontiguousarray(op.coefficients, dtype=float)


def run_compiled(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Run the loop in C; returns the same Trace as the CasADi backend."""
    sc, n = loop.scenario, loop.n
    b = library_for(n)
    lib = _library(b.library)
    keep = []  # arrays the C side points into

    def ptr(a):
        a = np.ascontiguousarray(a, dtype=float)
        keep.append(a)
        return a.ctypes.data_as(_real_p)

    pb = _problem_type(n)()
    pb.steps, pb.dt = sc.steps, sc.dt
    pb.p, pb.k, pb.x0 = ptr(loop.p), ptr(loop.k), ptr(loop.x0)
    pb.q_ref = ptr(loop.reference.q)
    for field, op in (("outer", loop.controller.outer), ("inner", loop.controller.inner)):
        kind, rows, c = operator_fields(op)
        setattr(pb, field, _Operator(kind, rows, ptr(c)))
    pb.accel_filtered = int(loop.controller.accel == "filtered")
    work = np.zeros(lib.fj_workspace_size(ctypes.byref(pb)))
    out = np.zeros((sc.steps + 1, 10 * n))
    diverged = ctypes.c_int(0)
    start = time.perf_counter()
    rows = lib.fj_run(ctypes.byref(pb), work.ctypes.data_as(_real_p),
                      out.ctypes.data_as(_real_p), ctypes.byref(diverged))
    wall = time.perf_counter() - start
    if rows < 0:
        raise RuntimeError("a generated function reported an error")
    out = out[:rows]
    blocks = {name: out[:, (5 + j) * n:(6 + j) * n]
              for j, name in enumerate(("u", "e", "i_d", "i_e", "v"))}
    steps = rows if diverged.value else sc.steps
    return Trace(x=out[:, :5 * n], diverged=bool(diverged.value),
                 t_end=(rows * sc.dt) if diverged.value else sc.steps * sc.dt, steps=steps,
                 wall_s=wall, **blocks)


def write_run_file(loop: ClosedLoop, path: Path) -> None:
    """A run file for the standalone ``fracjoint_sim`` (format: ``fj_sim_main.c``)."""
    sc = loop.scenario
    c = sc.circle
    q0 = loop.reference.q[0]
    fields = [("steps", [sc.steps]), ("dt", [sc.dt]), ("p", loop.p), ("k", loop.k),
              ("x0", loop.x0),
              ("traj", [c.center[0], c.center[1], c.radius, c.period, sc.elbow]),
              ("z0", np.r_[q0, 0.0, 0.0, rest_posture(sc.model)]),
              ("accel_filtered", [int(loop.controller.accel == "filtered")])]
    lines = [f"{name} {len(values)} " + " ".join(repr(float(v)) for v in values)
             for name, values in fields]
    for name, op in (("outer", loop.controller.outer), ("inner", loop.controller.inner)):
        kind, rows, coef = operator_fields(op)
        lines.append(f"{name} {'gl' if kind == 0 else 'filter'} {rows} {coef.size} "
                     + " ".join(repr(float(v)) for v in coef))
    Path(path).write_text("\n".join(lines) + "\n")
