"""Closed-loop simulation: run a scenario on a backend, compute metrics, save results.

A backend takes a :class:`~fracjoint.sim.closed_loop.ClosedLoop` and returns the sampled
signals up to the end or to divergence (non-finite state or |x| > 1e6). ``casadi`` steps
the CasADi Function in Python; the compiled backend runs the generated C.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant
from fracjoint.derive.errors import InputError

from .closed_loop import ClosedLoop, Trace, build_closed_loop
from .io import write_atomic, write_csv, write_json
from .scenario import Scenario

DIVERGENCE_LIMIT = 1e6
SIGNALS = ("q", "q_d", "qdot", "theta", "thetadot", "i", "i_d", "i_e", "u", "v", "e")


@dataclass
class SimResult:
    """A finished run: the signals, the reference and the metrics (docs/design.md)."""

    scenario: Scenario
    backend: str
    t: np.ndarray
    signals: dict[str, np.ndarray]
    task: np.ndarray  # FK(q_k)
    target: np.ndarray  # x_d(t_k)
    diverged: bool
    t_end: float
    steps: int
    wall_s: float
    metrics: dict = field(init=False)

    def __post_init__(self) -> None:
        e = self.signals["e"]
        norms = np.linalg.norm(e, axis=1)
        self.metrics = {
            "diverged": bool(self.diverged),
            "t_end": float(self.t_end),
            "steps": int(self.steps),
            "e_rms": float(np.sqrt(np.mean(norms**2))),
            "e_max": float(norms.max()),
            "e_final": float(norms[-1]),
            "task_max": float(np.linalg.norm(self.task - self.target, axis=1).max()),
            "u_max": float(np.abs(self.signals["u"]).max()),
            "ie_max": float(np.abs(self.signals["i_e"]).max()),
            "backend": self.backend,
            "wall_s": float(self.wall_s),
        }

    def save(self, out: Path) -> None:
        """``result.npz``, ``result.csv`` (one column per signal and joint), ``metrics.json``."""
        n = self.scenario.model.n
        columns = {"t": self.t}
        for name in SIGNALS:
            for j in range(n):
                columns[f"{name}_{j + 1}"] = self.signals[name][:, j]
        for name, xy in (("task", self.task), ("target", self.target)):
            columns[f"{name}_x"], columns[f"{name}_y"] = xy[:, 0], xy[:, 1]
        write_csv(out / "result.csv", columns)
        arrays = {"t": self.t, "task": self.task, "target": self.target, **self.signals}
        write_atomic(out / "result.npz", lambda tmp: np.savez(tmp, **arrays))  # tmp ends .npz
        write_json(out / "metrics.json", self.metrics)


def run_casadi(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Step the CasADi closed-loop Function sample by sample (the reference backend)."""
    sc = loop.scenario
    n, steps, h = loop.n, sc.steps, sc.dt
    fun = loop.step
    q_d = loop.reference.q
    x = np.empty((steps + 1, layout.state(n).size))
    out = {k: np.empty((steps + 1, n)) for k in ("u", "e", "i_d", "i_e", "v")}
    x[0], mem = loop.x0, ca.DM(loop.mem0)
    # Convert the constant inputs once: numpy -> DM conversion would dominate each call.
    p, gains, c1, c2, phi = (ca.DM(a) for a in (loop.p, loop.k, loop.c1, loop.c2, np.zeros(n)))
    bar = _progress(steps, progress)
    diverged, last = False, steps
    start = time.perf_counter()
    for k in range(steps + 1):
        res = fun(x[k], mem, q_d[k], p, gains, c1, c2, phi, h)
        for name, value in zip(("u", "e", "i_d", "i_e", "v"), res[2:], strict=True):
            out[name][k] = np.asarray(value).ravel()
        if k == steps:
            break
        nxt = np.asarray(res[0]).ravel()
        if not np.all(np.isfinite(nxt)) or np.abs(nxt).max() > DIVERGENCE_LIMIT:
            diverged, last = True, k
            break
        x[k + 1], mem = nxt, res[1]
        if bar is not None and k % 200 == 0:
            bar.update(min(200, steps - bar.n))
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()
    t_end = (last + 1) * h if diverged else steps * h
    keep = slice(0, last + 1)
    return Trace(x=x[keep], diverged=diverged, t_end=t_end, steps=last + 1 if diverged else steps,
                 wall_s=wall, **{k: v[keep] for k, v in out.items()})


def _run_compiled(loop: ClosedLoop, progress: bool = True) -> Trace:
    from .compiled import run_compiled

    return run_compiled(loop, progress)


BACKENDS: dict[str, Callable[[ClosedLoop, bool], Trace]] = {"casadi": run_casadi,
                                                             "compiled": _run_compiled}
DEFAULT_BACKEND = "casadi"


def simulate(scenario: Scenario, backend: str = DEFAULT_BACKEND, progress: bool = True
             ) -> SimResult:
    """Run ``scenario`` on ``backend`` and return the result with its metrics."""
    if backend not in BACKENDS:
        raise InputError(None, "backend", "one of " + ", ".join(BACKENDS), backend)
    loop = build_closed_loop(scenario)
    trace = BACKENDS[backend](loop, progress)
    n = scenario.model.n
    samples = trace.x.shape[0]
    t = np.arange(samples) * scenario.dt
    x = layout.state(n).split(trace.x.T)
    signals = {**{name: x[name].T for name in layout.STATE_BLOCKS},
               "q_d": loop.reference.q[:samples], "u": trace.u, "v": trace.v, "e": trace.e,
               "i_d": trace.i_d, "i_e": trace.i_e}
    task = np.asarray(derive_plant(n).fk(x["q"], loop.p)).T
    return SimResult(scenario=scenario, backend=backend, t=t, signals=signals, task=task,
                     target=loop.reference.x[:samples], diverged=trace.diverged,
                     t_end=trace.t_end, steps=trace.steps, wall_s=trace.wall_s)


def _progress(total: int, enabled: bool):
    """A tqdm bar on a terminal, shown only once a run has lasted a second."""
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, delay=1.0, unit="step", leave=False, file=sys.stderr)
