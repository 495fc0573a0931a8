"""Closed-loop simulation: run a scenario on a backend, compute metrics, save results.

A backend takes a :class:`~fracjoint.sim.closed_loop.ClosedLoop` and returns a
:class:`~fracjoint.sim.closed_loop.Trace`: the samples it recorded (every
``simulation.record_every``-th and the last) up to the end or to divergence (non-finite
state or |x| > 1e6), and the metrics folded in at every sample. ``casadi`` steps the CasADi
Function in Python; the compiled backend runs the generated C. Both go in chunks, so a
long run holds its operators' memory and its recording only, and a run whose needs exceed
what the machine has is refused before it starts (:mod:`.resources`).
"""

from __future__ import annotations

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
from .compiled import run_compiled
from .io import write_atomic, write_json
from .record import Recording, Stats, progress_bar, recorded_rows, recorded_samples
from .resources import CHUNK, free_disk, record_every
from .scenario import Scenario

DIVERGENCE_LIMIT = 1e6
SIGNALS = ("q", "q_d", "qdot", "theta", "thetadot", "i", "i_d", "i_e", "u", "v", "e")
CSV_ROWS = 65536  # rows written per piece of result.csv


@dataclass
class SimResult:
    """A finished run: the recorded signals, the reference and the metrics (docs/design.md).

    ``t`` and the signals hold the recorded samples; the metrics (from ``stats``, folded in
    at every sample) do not depend on ``simulation.record_every``.
    """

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
    stats: dict
    metrics: dict = field(init=False)

    def __post_init__(self) -> None:
        s = self.stats
        self.metrics = {
            "diverged": bool(self.diverged),
            "t_end": float(self.t_end),
            "steps": int(self.steps),
            "e_rms": float(np.sqrt(s["e2_sum"] / s["samples"])),
            "e_max": float(s["e_max"]),
            "e_final": float(s["e_final"]),
            "task_max": float(s["task_max"]),
            "u_max": float(s["u_max"]),
            "ie_max": float(s["ie_max"]),
            "backend": self.backend,
            "wall_s": float(self.wall_s),
        }

    def _columns(self) -> dict[str, np.ndarray]:
        n = self.scenario.model.n
        columns = {"t": self.t}
        for name in SIGNALS:
            for j in range(n):
                columns[f"{name}_{j + 1}"] = self.signals[name][:, j]
        for name, xy in (("task", self.task), ("target", self.target)):
            for axis, values in zip("xyz", xy.T, strict=False):
                columns[f"{name}_{axis}"] = values
        return columns

    def save(self, out: Path) -> None:
        """``result.npz``, ``result.csv`` (one column per signal and joint), ``metrics.json``.

        Large results are written piece by piece; a folder without room for them is
        refused before anything is written.
        """
        out = Path(out)
        columns = self._columns()
        need = self.t.size * len(columns) * (8 + 25) + 4096
        free = free_disk(out)
        if need > free:
            raise InputError(out, "simulation.record_every", f"results that fit on disk: "
                             f"{self.t.size} recorded samples need about {need:.3g} bytes and "
                             f"{free:.3g} are free; record fewer samples",
                             self.scenario.value("simulation.record_every"))

        def csv(tmp: Path) -> None:
            with open(tmp, "w") as f:
                f.write(",".join(columns) + "\n")
                for start in range(0, self.t.size, CSV_ROWS):
                    piece = np.column_stack([v[start:start + CSV_ROWS] for v in columns.values()])
                    np.savetxt(f, piece, delimiter=",", fmt="%.17g")

        write_atomic(out / "result.csv", csv)
        arrays = {"t": self.t, "task": self.task, "target": self.target, **self.signals}
        write_atomic(out / "result.npz", lambda tmp: np.savez(tmp, **arrays))  # tmp ends .npz
        write_json(out / "metrics.json", self.metrics)


def run_casadi(loop: ClosedLoop, progress: bool = True) -> Trace:
    """Step the CasADi closed-loop Function sample by sample (the reference backend).

    Full-memory GL keeps its history outside the Function: a block convolution per operator
    (:meth:`ClosedLoop.history_streams`) gives each sample's history, which goes into the
    step with q_d (the step's memory holds it).
    """
    sc = loop.scenario
    n, steps, h, every = loop.n, sc.steps, sc.dt, record_every(sc)
    row = layout.output_row(n)
    nx = layout.state(n).size
    streams = [(stream, row.slice(signal)) for _, stream, signal in loop.history_streams()]
    # (x_next and the outputs in one column, x_next, the rest of the memory)
    step, rest = _packed(loop.step, [where for where, _, _ in loop.history_streams()])
    # CasADi's Python calls cost most in conversions: values stay DM from step to step, the
    # constant inputs are converted once, and q_d and the histories are one input.
    x, mem = ca.DM(loop.x0), ca.DM(loop.mem0[rest])
    p, gains, c1, c2, phi = (ca.DM(a) for a in (loop.p, loop.k, loop.c1, loop.c2, np.zeros(n)))
    recording, stats = Recording(n, loop.structure.task_dim, recorded_rows(steps, every)), Stats()
    fk = derive_plant(loop.structure).fk
    buf = np.empty((CHUNK, row.size))
    bar = progress_bar(steps, progress)
    diverged, last, wall, cpu_s, state = False, None, 0.0, 0.0, loop.x0.copy()
    for ref in loop.reference_chunks(CHUNK):
        start, cpu, filled = time.perf_counter(), time.thread_time(), 0
        q_d = None if streams else ca.DM(ref.q.T)
        for i in range(ref.q.shape[0]):
            k = ref.first + i
            if streams:
                q_in = np.concatenate([ref.q[i], *(stream.history() for stream, _ in streams)])
            else:
                q_in = q_d[:, i]
            packed, x_next, mem = step(x, mem, q_in, p, gains, c1, c2, phi, h)
            res = np.array(packed.nonzeros())
            r = buf[i]
            r[:nx] = state
            r[nx:] = res[nx:]
            filled = i + 1
            if k == steps:
                last = k
                break
            for stream, sl in streams:
                stream.push(r[sl])
            state = res[:nx]
            if not np.all(np.isfinite(state)) or np.abs(state).max() > DIVERGENCE_LIMIT:
                diverged, last = True, k
                break
            x = x_next
        wall += time.perf_counter() - start
        cpu_s += time.thread_time() - cpu
        chunk = buf[:filled]
        tip = np.asarray(fk(chunk[:, row.slice("q")].T, loop.p)).T
        stats.fold(chunk[:, row.slice("e")], chunk[:, row.slice("u")], chunk[:, row.slice("i_e")],
                   np.linalg.norm(tip - ref.x[:filled], axis=1))
        k = recorded_samples(ref.first, ref.first + filled, every, last)
        i = k - ref.first
        recording.append(k * h, chunk[i], ref.q[i], ref.x[i], tip[i])
        if bar is not None:
            bar.update(min(ref.first + filled, steps) - bar.n)
        if last is not None:
            break
    if bar is not None:
        bar.close()
    stats_dict = stats.as_dict()
    steps_taken = stats.samples if diverged else steps
    return Trace(**recording.columns(), stats=stats_dict, diverged=diverged,
                 t_end=steps_taken * h, steps=steps_taken, wall_s=wall, cpu_s=cpu_s)


def _packed(step: ca.Function, streamed: list[slice]) -> tuple[ca.Function, np.ndarray]:
    """``step`` as (x_next and the outputs in one column, x_next, mem_next) with q_d and the
    ``streamed`` slices of the memory (backend-computed histories) as one input ``q_in``.

    Returns the Function and the indices of the memory that still go in and out.
    """
    args = step.mx_in()
    nm, n = args[1].numel(), args[2].numel()
    keep = np.ones(nm, dtype=bool)
    for sl in streamed:
        keep[sl] = False
    rest = np.flatnonzero(keep)
    mem, q_in = ca.MX.sym("mem", rest.size), ca.MX.sym("q_in", n + nm - rest.size)
    parts, used, taken = [], 0, 0  # the memory in order, contiguous pieces of mem and q_in
    for start in range(nm):
        if start and keep[start] == keep[start - 1]:
            continue
        stop = start + 1
        while stop < nm and keep[stop] == keep[start]:
            stop += 1
        if keep[start]:
            parts.append(mem[used:used + stop - start])
            used += stop - start
        else:
            parts.append(q_in[n + taken:n + taken + stop - start])
            taken += stop - start
    out = step.call([args[0], ca.vertcat(*parts), q_in[:n], *args[3:]])
    rest_next = out[1][ca.DM(rest.tolist())] if rest.size < nm else out[1]
    f = ca.Function(f"{step.name()}_packed", [args[0], mem, q_in, *args[3:]],
                    [ca.vertcat(out[0], *[ca.vec(v) for v in out[2:]]), out[0], rest_next])
    return f, rest


BACKENDS: dict[str, Callable[[ClosedLoop, bool], Trace]] = {"casadi": run_casadi,
                                                             "compiled": run_compiled}
DEFAULT_BACKEND = "casadi"


def simulate(scenario: Scenario, backend: str = DEFAULT_BACKEND, progress: bool = True
             ) -> SimResult:
    """Run ``scenario`` on ``backend`` and return the result with its metrics.

    Raises :class:`InputError` before anything is built when the run needs more memory or
    disk than there is (:func:`~fracjoint.sim.core.resources.check_resources`).

    Parameters
    ----------
    scenario : Scenario
        What to run.
    backend : str
        ``"casadi"`` (the CasADi step) or ``"compiled"`` (the generated C through ctypes).
    progress : bool
        A progress bar on a terminal.

    Returns
    -------
    SimResult
        The recorded signals and the metrics.
    """
    if backend not in BACKENDS:
        raise InputError(None, "backend", "one of " + ", ".join(BACKENDS), backend)
    loop = build_closed_loop(scenario)  # refuses a run too large for this machine first
    return result_from_trace(scenario, backend, BACKENDS[backend](loop, progress))


def result_from_trace(scenario: Scenario, backend: str, trace: Trace) -> SimResult:
    """The :class:`SimResult` of a backend's trace."""
    n = scenario.model.n
    x = layout.state(n).split(trace.x.T)
    signals = {**{name: x[name].T for name in layout.STATE_BLOCKS},
               "q_d": trace.q_d, "u": trace.u, "v": trace.v, "e": trace.e,
               "i_d": trace.i_d, "i_e": trace.i_e}
    return SimResult(scenario=scenario, backend=backend, t=trace.t, signals=signals,
                     task=trace.task, target=trace.target, diverged=trace.diverged,
                     t_end=trace.t_end, steps=trace.steps, wall_s=trace.wall_s,
                     stats=trace.stats)
