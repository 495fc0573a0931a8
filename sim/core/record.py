"""What a run keeps: every ``record_every``-th sample (and the last), and full-rate metrics.

Recorded samples are rows of one matrix (time, output row, q_d, x_d, tip), held in
memory up to :data:`IN_MEMORY_BYTES` and beyond that in an unlinked temporary file (a
memory map whose pages the system can drop), written chunk by chunk as the run goes. The
metrics are folded in at every sample, so e_max and e_rms are exact whatever the
decimation.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np

from fracjoint.derive import layout

IN_MEMORY_BYTES = 256 * 2**20  # recordings above this size go to a temporary file
STATS = ("samples", "e2_sum", "e_max", "e_final", "task_max", "u_max", "ie_max")


def recorded_rows(steps: int, every: int) -> int:
    """At most this many samples are recorded in a run of ``steps`` steps."""
    return steps // every + 2


def recorded_samples(first: int, stop: int, every: int, last: int | None) -> np.ndarray:
    """Samples in [first, stop) that a run records: multiples of ``every``, and ``last``."""
    k = np.arange(-(-first // every) * every, stop, every)
    if last is not None and (k.size == 0 or k[-1] != last):
        k = np.append(k, last)
    return k


def row_width(n: int, d: int) -> int:
    """Reals per recorded sample of n joints and a d-dimensional tip: time, output row
    (x, u, e, i_d, i_e, v), q_d, x_d, tip."""
    return 1 + layout.output_row(n).size + n + 2 * d


def recording_bytes(steps: int, every: int, n: int, d: int) -> int:
    return recorded_rows(steps, every) * row_width(n, d) * 8


@dataclass
class Stats:
    """Running metrics over the samples folded in so far (docs/design.md)."""

    samples: int = 0
    e2_sum: float = 0.0
    e_max: float = 0.0
    e_final: float = 0.0
    task_max: float = 0.0
    u_max: float = 0.0
    ie_max: float = 0.0

    def fold(self, e: np.ndarray, u: np.ndarray, i_e: np.ndarray, task_error: np.ndarray
             ) -> None:
        """Consecutive samples: e, u, i_e (K, n) and |FK(q) - x_d| (K,)."""
        if not e.shape[0]:
            return
        e2 = np.sum(e * e, axis=1)
        norms = np.sqrt(e2)
        self.samples += e.shape[0]
        self.e2_sum += float(np.sum(e2))
        self.e_max = max(self.e_max, float(norms.max()))
        self.e_final = float(norms[-1])
        self.task_max = max(self.task_max, float(task_error.max()))
        self.u_max = max(self.u_max, float(np.abs(u).max()))
        self.ie_max = max(self.ie_max, float(np.abs(i_e).max()))

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in STATS}


@dataclass
class Recording:
    """The recorded samples of one run (in memory, or spilled to a temporary file); ``d`` is
    the tip's dimension (2 planar, 3 spatial)."""

    n: int
    d: int
    capacity: int
    spill_dir: str | None = None
    rows: int = 0
    data: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        shape = (self.capacity, row_width(self.n, self.d))
        if self.capacity * shape[1] * 8 <= IN_MEMORY_BYTES:
            self.data = np.empty(shape)
        else:  # unlinked file: its space is freed when the last view goes
            with tempfile.TemporaryFile(prefix="fracjoint-run-", dir=self.spill_dir) as f:
                self.data = np.memmap(f, dtype=float, mode="w+", shape=shape)

    @property
    def spilled(self) -> bool:
        return isinstance(self.data, np.memmap)

    def append(self, t: np.ndarray, out_rows: np.ndarray, q_d: np.ndarray, x_d: np.ndarray,
               tip: np.ndarray) -> None:
        """Recorded samples at times ``t`` with their output rows, references and tips."""
        m = t.size
        block = self.data[self.rows:self.rows + m]
        block[:, 0] = t
        w = out_rows.shape[1]
        block[:, 1:1 + w] = out_rows
        block[:, 1 + w:1 + w + self.n] = q_d
        block[:, 1 + w + self.n:1 + w + self.n + self.d] = x_d
        block[:, 1 + w + self.n + self.d:] = tip
        self.rows += m

    def columns(self) -> dict[str, np.ndarray]:
        """Views of the recorded rows: t, x, u, e, i_d, i_e, v, q_d, target, task."""
        d, n = self.data[:self.rows], self.n
        row = layout.output_row(n)
        w = row.size
        out = {"t": d[:, 0]}
        x_end = layout.state(n).size
        out["x"] = d[:, 1:1 + x_end]
        for name in layout.OUTPUT_BLOCKS:
            sl = row.slice(name)
            out[name] = d[:, 1 + sl.start:1 + sl.stop]
        out["q_d"] = d[:, 1 + w:1 + w + n]
        out["target"] = d[:, 1 + w + n:1 + w + n + self.d]
        out["task"] = d[:, 1 + w + n + self.d:]
        return out


def progress_bar(total: int, enabled: bool):
    """A tqdm bar on a terminal, shown only once a run has lasted a second."""
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # deferred: a heavy import, for a terminal only

    return tqdm(total=total, delay=1.0, unit="step", leave=False, file=sys.stderr)
