"""Measurement logs (CSV) for identification, read and checked against a model.

A log has a header row with ``t``, the applied voltages ``u_1..u_n`` (``result.csv``'s
name; a log without them may give ``v_1..v_n`` instead) and any measured subset of
``q_j, qdot_j, theta_j, thetadot_j, i_j``; other columns are ignored. ``t`` must rise
uniformly: every step within 1e-6 of the first (relative). Problems are
:class:`~fracjoint.derive.errors.InputError` naming the file, the column and the line.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.errors import InputError

JITTER = 1e-6
MIN_ROWS = 10
_COLUMN = re.compile(r"^([a-z]+)_(\d+)$")


@dataclass(frozen=True)
class Log:
    """A measurement log: uniform times, applied voltages (a column per joint) and the
    measured columns by ``result.csv`` name (``q_1``, ``i_2``, ...)."""

    source: str
    t: np.ndarray
    u: np.ndarray
    measured: dict[str, np.ndarray]

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


def read_log(path: str | Path, n: int) -> Log:
    """The log at ``path`` for a model with ``n`` joints."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, "--data", "a readable CSV log", str(exc)) from None
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    if "t" not in header:
        raise InputError(path, "t", "a header row with a time column t")
    signals = (*layout.STATE_BLOCKS, "u", "v")
    used: dict[str, int] = {"t": header.index("t")}
    for k, name in enumerate(header):
        match = _COLUMN.match(name)
        if match and match[1] in signals:
            if not 1 <= int(match[2]) <= n:
                raise InputError(path, name, f"columns for joints 1..{n} (the model's)")
            used[name] = k
    volt = "u" if any(c.startswith("u_") for c in used) else "v"
    for j in range(1, n + 1):
        if f"{volt}_{j}" not in used:
            raise InputError(path, f"u_{j}", "the applied voltage of every joint (u_1..u_n, "
                             "or v_1..v_n)")
    measured = [c for c in used if c.split("_")[0] in layout.STATE_BLOCKS]
    if not measured:
        raise InputError(path, "columns", "at least one measured signal (q_j, qdot_j, "
                         "theta_j, thetadot_j or i_j)")
    data = np.empty((len(lines) - 1, len(used)))
    for row, line in enumerate(lines[1:]):
        cells = line.split(",")
        for col, (name, k) in enumerate(used.items()):
            try:
                data[row, col] = float(cells[k])
            except (IndexError, ValueError):
                data[row, col] = math.nan
            if not math.isfinite(data[row, col]):
                raise InputError(path, f"{name} (line {row + 2})", "a finite number",
                                 cells[k] if k < len(cells) else "")
    if data.shape[0] < MIN_ROWS:
        raise InputError(path, "t", f"at least {MIN_ROWS} rows", data.shape[0])
    t = data[:, 0]
    dt = t[1] - t[0]
    bad = np.flatnonzero(~(np.abs(np.diff(t) - dt) <= JITTER * abs(dt))) if dt > 0 else [0]
    if len(bad):
        raise InputError(path, f"t (line {bad[0] + 3})", f"uniform rising times (steps within "
                         f"{JITTER:g} of the first, {dt:g} s)", float(t[bad[0] + 1]))
    cols = dict(zip(used, data.T, strict=True))
    u = np.column_stack([cols[f"{volt}_{j}"] for j in range(1, n + 1)])
    return Log(str(path), t, u, {c: cols[c] for c in measured})
