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
from fracjoint.derive.kinematics import rest_posture
from fracjoint.derive.operators import GLOperator, SampledOperator

from .closed_loop import ClosedLoop, Trace

_real_p = ctypes.POINTER(ctypes.c_double)


@lru_cache(maxsize=8)
def load_library(path: str) -> ctypes.CDLL:
    """The compiled library at ``path`` (loaded once per process), with its signatures."""
    lib = ctypes.CDLL(path)
    for name in ("fj_workspace_size", "fj_run", "fj_abi_problem", "fj_abi_operator"):
        getattr(lib, name).restype = ctypes.c_long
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


def operator_fields(op: SampledOperator) -> tuple[str, int, np.ndarray]:
    """(kind, rows, coefficients) of an operator as the C harness reads them."""
    kind = "gl" if isinstance(op, GLOperator) else "filter"
    return kind, op.memory_rows, np.ascontiguousarray(op.coefficients, dtype=float)


def run_compiled(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Run the loop in C; returns the same Trace as the CasADi backend."""
    sc, n = loop.scenario, loop.n
    b = library_for(n)
    lib = load_library(b.library)
    keep = []  # arrays the C side points into

    def ptr(a):
        a = np.ascontiguousarray(a, dtype=float)
        keep.append(a)
        return a.ctypes.data_as(_real_p)

    pb = ctypes_problem(n)()
    pb.steps, pb.dt = sc.steps, sc.dt
    pb.p, pb.k, pb.x0 = ptr(loop.p), ptr(loop.k), ptr(loop.x0)
    pb.q_ref = ptr(loop.reference.q)
    for field, op in (("outer", loop.controller.outer), ("inner", loop.controller.inner)):
        kind, rows, c = operator_fields(op)
        setattr(pb, field, ctypes_operator()(OPERATOR_KINDS[kind], rows, ptr(c)))
    pb.accel_filtered = int(loop.controller.accel == "filtered")
    work = np.zeros(lib.fj_workspace_size(ctypes.byref(pb)))
    row = layout.output_row(n)
    out = np.zeros((sc.steps + 1, row.size))
    diverged = ctypes.c_int(0)
    start = time.perf_counter()
    rows = lib.fj_run(ctypes.byref(pb), work.ctypes.data_as(_real_p),
                      out.ctypes.data_as(_real_p), ctypes.byref(diverged))
    wall = time.perf_counter() - start
    if rows < 0:
        raise RuntimeError("a generated function reported an error")
    cols = row.split(out[:rows].T)
    blocks = {name: cols[name].T for name in layout.OUTPUT_BLOCKS}
    x = np.hstack([cols[name].T for name in layout.STATE_BLOCKS])
    steps = rows if diverged.value else sc.steps
    return Trace(x=x, diverged=bool(diverged.value),
                 t_end=(rows * sc.dt) if diverged.value else sc.steps * sc.dt, steps=steps,
                 wall_s=wall, **blocks)


def trajectory_vector(scenario) -> np.ndarray:
    """The circle of a scenario as the generated reference reads it."""
    c = scenario.circle
    return layout.trajectory_params().pack({"center": c.center, "radius": c.radius,
                                            "period": c.period, "elbow": scenario.elbow})


def write_run_file(loop: ClosedLoop, path: Path) -> None:
    """A run file for the standalone ``fracjoint_sim`` (format: ``fj_sim_main.c``)."""
    sc = loop.scenario
    q0 = loop.reference.q[0]
    z0 = layout.reference_state(loop.n).pack({"q": q0, "lambda": 0.0,
                                              "q_rest": rest_posture(sc.model)})
    fields = [("steps", [sc.steps]), ("dt", [sc.dt]), ("p", loop.p), ("k", loop.k),
              ("x0", loop.x0), ("traj", trajectory_vector(sc)), ("z0", z0),
              ("accel_filtered", [int(loop.controller.accel == "filtered")])]
    lines = [f"{name} {len(values)} " + " ".join(repr(float(v)) for v in values)
             for name, values in fields]
    for name, op in (("outer", loop.controller.outer), ("inner", loop.controller.inner)):
        kind, rows, coef = operator_fields(op)
        lines.append(f"{name} {kind} {rows} {coef.size} "
                     + " ".join(repr(float(v)) for v in coef))
    Path(path).write_text("\n".join(lines) + "\n")
