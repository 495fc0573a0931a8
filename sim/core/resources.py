"""What a run needs in memory and on disk, checked before it starts.

A run needs its operators' memory (full-memory GL: the whole history and its FFT work,
about (2n + 16) reals per sample in C), the reference table when it is kept whole, and
its recording: in memory up to a limit, else in a temporary file. A run that cannot get
that fails with an :class:`InputError` naming the key and the figures, before anything is
built or written.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from fracjoint.derive.errors import InputError
from fracjoint.derive.methods import METHODS

from .record import IN_MEMORY_BYTES, recorded_rows, recording_bytes, row_width
from .scenario import Scenario

CHUNK = 4096  # samples per chunk of a run
REFERENCE_CHUNK = 65536  # samples per evaluation of the reference
REFERENCE_BYTES = 256 * 2**20  # the whole run's reference is kept up to this size
MEMORY_FRACTION = 0.8  # of what the system reports available
C_INT_MAX = 2**31 - 1  # fj_operator.rows is an int


@dataclass(frozen=True)
class Need:
    """Bytes a run needs, by part."""

    operators: int
    reference: int
    recording: int  # in memory
    spill: int  # on disk (temporary file)
    scratch: int

    @property
    def memory(self) -> int:
        return self.operators + self.reference + self.recording + self.scratch


def reference_bytes(scenario: Scenario) -> int:
    """Bytes of the whole run's reference table (q and x)."""
    return (scenario.steps + 1) * (scenario.model.n + scenario.model.structure.task_dim) * 8


def record_every(scenario: Scenario) -> int:
    return int(scenario.value("simulation.record_every") or 1)


def operator_bytes(scenario: Scenario) -> int:
    """Both operators' memory and coefficients, the larger of the two backends' figures."""
    spec = scenario.operator
    if scenario.controller.kind == "integer":
        return 0
    return 2 * METHODS[spec.method].memory_bytes(spec, scenario.steps + 1, scenario.dt,
                                                 scenario.model.n)


def run_need(scenario: Scenario) -> Need:
    n, steps, every = scenario.model.n, scenario.steps, record_every(scenario)
    d = scenario.model.structure.task_dim
    rec = recording_bytes(steps, every, n, d)
    ref = reference_bytes(scenario)
    scratch = 8 * CHUNK * (row_width(n, d) + 3 * n) + 8 * REFERENCE_CHUNK * (3 * n + 3) * 4
    return Need(operators=operator_bytes(scenario), reference=ref if ref <= REFERENCE_BYTES else 0,
                recording=rec if rec <= IN_MEMORY_BYTES else 0,
                spill=0 if rec <= IN_MEMORY_BYTES else rec, scratch=scratch)


def available_memory() -> int | None:
    """Bytes of memory this process can still take (MemAvailable, capped by a cgroup)."""
    figures = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                figures.append(int(line.split()[1]) * 1024)
    except OSError:
        pass
    for limit, used in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                        ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                         "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            cap = Path(limit).read_text().strip()
            if cap != "max" and int(cap) < 2**62:
                figures.append(int(cap) - int(Path(used).read_text().strip()))
        except (OSError, ValueError):
            continue
    return min(figures) if figures else None


def free_disk(folder: str | Path) -> int:
    """Free bytes on the file system of ``folder`` (or its nearest existing parent)."""
    path = Path(folder).resolve()
    while not path.exists():
        path = path.parent
    return shutil.disk_usage(path).free


def _bytes(b: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if b < 1024 or unit == "PiB":
            return f"{b:.3g} {unit}"
        b /= 1024
    return f"{b:.3g} PiB"  # pragma: no cover


def check_resources(scenario: Scenario, spill_dir: str | None = None) -> Need:
    """Raise :class:`InputError` unless the run's memory and disk needs can be met."""
    need = run_need(scenario)
    source, method = scenario.source, scenario.operator.method
    alternative = METHODS[method].fixed_memory_alternative
    avail = available_memory()
    if avail is not None and need.memory > MEMORY_FRACTION * avail:
        what = (f"the {method} operators' history {_bytes(need.operators)}"
                if need.operators >= need.memory / 2 else
                f"operators {_bytes(need.operators)}, recording {_bytes(need.recording)}")
        hint = (f"; a fixed-memory full history is operator.method = \"{alternative}\""
                if alternative else "")
        raise InputError(source, "simulation.T", f"a run that fits in memory: {scenario.steps:.4g} "
                         f"steps need {_bytes(need.memory)} ({what}) and "
                         f"{_bytes(MEMORY_FRACTION * avail)} can be had; shorten the run "
                         f"or lengthen simulation.dt{hint}", scenario.T)
    if alternative and scenario.controller.kind != "integer" and scenario.steps >= C_INT_MAX:
        raise InputError(source, "simulation.T", f"a full-memory {method} run of fewer than "
                         f"{C_INT_MAX} samples (this is {scenario.steps + 1}); use "
                         f"operator.method = \"{alternative}\" for a fixed-memory full history",
                         scenario.T)
    if need.spill:
        folder = spill_dir or tempfile.gettempdir()
        free = free_disk(folder)
        if need.spill > free:
            every = record_every(scenario)
            raise InputError(source, "simulation.record_every", f"a recording that fits on disk: "
                             f"{recorded_rows(scenario.steps, every):.4g} recorded samples need "
                             f"{_bytes(need.spill)} in {folder} and {_bytes(free)} are free; "
                             "record fewer samples", every)
    return need
