"""`fracjoint montecarlo`: a sampled robustness study, its table, summary and figures.

Samples are evaluated in chunks through the batch layer (local processes or a Dask
cluster). ``samples.parquet`` holds one row per finished sample (index, seed, the sampled
values, the linear verdict, the run's metrics), sorted by index; it is rewritten atomically
as results arrive (at most every :data:`WRITE_EVERY_S` seconds, and never taking more than a
tenth of the time), so a killed study leaves a valid table of what was done and
``resume`` computes only the missing samples. The study's definition is stored in the
table's metadata: a resumed study must be the same study (more samples are allowed).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError, require

from ..analysis.montecarlo import (
    LINEAR_COLUMNS,
    SIM_COLUMNS,
    Study,
    evaluate_chunk,
    summarize,
    validate_chunk,
    warm,
)
from ..core.batch import map_chunks
from ..core.io import save_figure, write_atomic, write_json

TABLE = "samples.parquet"
META_KEY = b"fracjoint.montecarlo"
WRITE_EVERY_S = 2.0


def definition(study: Study) -> dict:
    """What makes two studies the same (stored with the table, compared on resume).

    Parameters
    ----------
    study : Study
        The study.

    Returns
    -------
    dict
        ``scenario`` (the merged table, as JSON gives it back), ``distributions``, ``seed``,
        ``linear_only`` and ``backend``.
    """
    return {"scenario": _plain(study.scenario.table),
            "distributions": [d.to_json() for d in study.distributions],
            "seed": study.seed, "linear_only": study.linear_only, "backend": "compiled"}


def _plain(obj):
    """A table as JSON would give it back (tuples as lists, numpy numbers as floats)."""
    return json.loads(json.dumps(obj, default=float))


def columns(study: Study) -> list[str]:
    """The table's columns in order: index, seed, the sampled values, the linear verdict's
    columns and, unless linear only, the run's metrics.

    Parameters
    ----------
    study : Study
        The study.

    Returns
    -------
    list of str
        The column names.
    """
    return ["index", "seed", *(d.label for d in study.distributions), *LINEAR_COLUMNS,
            *(() if study.linear_only else SIM_COLUMNS)]


def _schema(study: Study):
    pa = require("pyarrow", "dask")
    types = {"index": pa.int64(), "seed": pa.uint64(), "mimo_stable": pa.bool_(),
             "unstable_roots": pa.int64(), "diverged": pa.bool_()}
    fields = [pa.field(c, types.get(c, pa.float64())) for c in columns(study)]
    return pa.schema(fields, metadata={META_KEY: json.dumps(definition(study),
                                                            sort_keys=True).encode()})


def read_table(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The columns of a study table and its stored definition.

    Parameters
    ----------
    path : Path
        The ``samples.parquet`` file.

    Returns
    -------
    tuple of (dict of str to ndarray, dict)
        The columns by name and the definition stored in the metadata (:func:`definition`).

    Raises
    ------
    InputError
        When the file is not a table written by ``fracjoint montecarlo``.
    """
    pq = require("pyarrow.parquet", "dask")
    try:
        table = pq.read_table(path)
        meta = json.loads(table.schema.metadata[META_KEY])
    except Exception as exc:  # not parquet, or not a fracjoint study
        raise InputError(path, TABLE, "a samples table written by fracjoint montecarlo",
                         f"{type(exc).__name__}") from None
    return {name: table.column(name).to_numpy() for name in table.column_names}, meta


def write_table(path: Path, study: Study, rows: dict[int, dict]) -> None:
    """All finished rows, sorted by index, atomically.

    Parameters
    ----------
    path : Path
        The table's file.
    study : Study
        The study (its columns, and its definition for the metadata).
    rows : dict of int to dict
        The finished rows by sample index, each holding every column.
    """
    pa = require("pyarrow", "dask")
    pq = require("pyarrow.parquet", "dask")
    schema = _schema(study)
    order = sorted(rows)
    data = {name: [rows[i][name] for i in order] for name in schema.names}
    table = pa.Table.from_pydict(data, schema=schema)
    write_atomic(path, lambda tmp: pq.write_table(table, tmp))


def _finished(path: Path, study: Study, samples: int) -> dict[int, dict]:
    """Rows already in ``path`` (resume), after checking that they are this study's."""
    cols, meta = read_table(path)
    want = _plain(definition(study))
    for key in want:
        if meta.get(key) != want[key]:
            raise InputError(path, key, "the same study as the one being resumed (give "
                             "another study a new --out folder)",
                             "a different " + key.replace("_", " "))
    if cols["index"].size and int(cols["index"].max()) >= samples:
        raise InputError("samples", str(samples), f"at least {int(cols['index'].max()) + 1} "
                         f"samples ({path} already holds that many)")
    names = list(cols)
    return {int(i): {n: _item(cols[n][r]) for n in names}
            for r, i in enumerate(cols["index"])}


def _item(v):
    return v.item() if isinstance(v, np.generic) else v


def run_study(study: Study, samples: int, out: Path, resume: bool = False,
              scheduler: str | None = None, workers: int | None = None, progress: bool = True,
              say: Callable[[str], None] | None = None) -> dict:
    """Evaluate the missing samples, write the table, ``summary.json`` and the figures.

    Parameters
    ----------
    study : Study
        The study: scenario, distributions, seed, whether linear only.
    samples : int
        The number of samples (indices 0 .. samples - 1).
    out : Path
        The output folder (``samples.parquet``, ``summary.json``, the figures).
    resume : bool
        Continue the study already in ``out`` (else a table there is an error).
    scheduler : str or None
        A Dask scheduler address; None: ``$FRACJOINT_SCHEDULER`` if set, else local
        processes ("": local processes).
    workers : int or None
        Local worker processes; None: the batch layer's default.
    progress : bool
        Show progress bars.
    say : callable or None
        Called with a line of text at each stage; None: quiet.

    Returns
    -------
    dict
        The summary written to ``summary.json``
        (:func:`~fracjoint.sim.analysis.montecarlo.summarize`, plus ``seed``,
        ``distributions``, ``linear_only``, ``scenario``, ``computed``, ``resumed``,
        ``figures`` and ``wall_s``, seconds).

    Raises
    ------
    InputError
        When ``out`` holds a study and ``resume`` is False, or the study there differs or
        holds more than ``samples`` samples.
    """
    say = say or (lambda text: None)
    out = Path(out)
    path = out / TABLE
    if path.exists() and not resume:
        raise InputError(out, TABLE, "a folder without a study (or --resume to continue it)",
                         "a study from an earlier run")
    rows = _finished(path, study, samples) if path.exists() else {}
    missing = [i for i in range(samples) if i not in rows]
    start = time.perf_counter()
    if missing:
        say(f"checking {len(missing)} samples")
        map_chunks(validate_chunk, study, missing, scheduler=scheduler, workers=workers,
                   chunk=_chunk(len(missing), 512), progress=progress, unit="sample")
        say(f"evaluating {len(missing)} samples ({len(rows)} already done)")
        writer = _Writer(path, study, rows)
        try:
            map_chunks(evaluate_chunk, study, missing, scheduler=scheduler, workers=workers,
                       progress=progress, unit="sample", on_chunk=writer.add,
                       prepare=lambda: warm(study))
        finally:  # also on an interrupt: every finished sample is kept for --resume
            writer.flush()
    elif not path.exists():
        write_table(path, study, rows)
    cols, _ = read_table(path)
    summary = summarize(cols, study.linear_only)
    figures = plot_study(cols, study, out)
    summary |= {"seed": study.seed, "distributions": [d.to_json() for d in study.distributions],
                "linear_only": study.linear_only, "scenario": study.scenario.source,
                "computed": len(missing), "resumed": samples - len(missing),
                "figures": figures, "wall_s": time.perf_counter() - start}
    write_json(out / "summary.json", summary)
    return summary


def _chunk(items: int, limit: int) -> int:
    return max(1, min(limit, math.ceil(items / 8)))


class _Writer:
    """Collects rows as chunks arrive and rewrites the table now and then."""

    def __init__(self, path: Path, study: Study, rows: dict[int, dict]):
        self.path, self.study, self.rows = path, study, rows
        self.last, self.cost, self.dirty = -math.inf, 0.0, False

    def add(self, positions: list[int], results: list[dict]) -> None:
        for row in results:
            self.rows[row["index"]] = row
        self.dirty = True
        if time.perf_counter() - self.last >= max(WRITE_EVERY_S, 10 * self.cost):
            self.flush()

    def flush(self) -> None:
        if not self.dirty and self.path.exists():
            return
        start = time.perf_counter()
        write_table(self.path, self.study, self.rows)
        self.last = time.perf_counter()
        self.cost, self.dirty = self.last - start, False


def _slug(label: str) -> str:
    short = "+".join(k.split(".", 1)[-1] for k in label.split("+"))
    return re.sub(r"[^A-Za-z0-9]+", "_", short).strip("_")[:60]


def plot_study(cols: dict[str, np.ndarray], study: Study, out: Path) -> list[str]:
    """``histograms.png`` and one scatter per sampled key (e_max, or the phase margin for a
    linear-only study, against the key); returns the file names.

    Parameters
    ----------
    cols : dict of str to ndarray
        The table's columns (:func:`read_table`).
    study : Study
        The study (its distributions, whether linear only).
    out : Path
        The folder the figures are written to.

    Returns
    -------
    list of str
        The file names written, ``histograms.png`` first.
    """
    import matplotlib  # deferred: matplotlib loads in a second

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred, after the backend is chosen

    stable = np.asarray(cols["mimo_stable"], bool)
    pm = np.asarray(cols["min_phase_margin_deg"], float)
    panels = [("min_phase_margin_deg", "smallest phase margin [deg]", pm)]
    if not study.linear_only:
        panels = [("e_max", "e_max [rad]", cols["e_max"]), ("e_rms", "e_rms [rad]",
                                                            cols["e_rms"]), *panels]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    for ax, (_, label, x) in zip(np.atleast_1d(axes), panels, strict=True):
        x = np.asarray(x, float)
        finite = np.isfinite(x)
        bins = np.histogram_bin_edges(x[finite], bins=40) if finite.any() else 10
        for mask, name, color in ((stable, "linear: stable", "#4c9f50"),
                                  (~stable, "linear: unstable", "#d0473d")):
            ax.hist(x[finite & mask], bins=bins, alpha=0.7, color=color, label=name)
        ax.set(xlabel=label, ylabel="samples")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.suptitle(f"{cols['index'].size} samples")
    fig.tight_layout()
    save_figure(out / "histograms.png", fig)
    names = ["histograms.png"]
    y_key, y_label = ("min_phase_margin_deg", "smallest phase margin [deg]") \
        if study.linear_only else ("e_max", "e_max [rad]")
    y = np.asarray(cols[y_key], float)
    diverged = np.asarray(cols.get("diverged", np.zeros(y.size, bool)), bool)
    for d in study.distributions:
        x = np.asarray(cols[d.label], float)
        fig, ax = plt.subplots(figsize=(6.0, 4.2))
        for mask, name, color in ((stable, "linear: stable", "#4c9f50"),
                                  (~stable, "linear: unstable", "#d0473d")):
            ax.scatter(x[mask & ~diverged], y[mask & ~diverged], s=6, alpha=0.6, color=color,
                       label=name)
            if diverged.any():
                ax.scatter(x[mask & diverged], y[mask & diverged], s=14, marker="x",
                           color=color, label=name + ", diverged")
        short = "+".join(k.split(".", 1)[-1] for k in d.keys)
        ax.set(xlabel=d.label, ylabel=y_label)
        ax.set_title(f"{y_key} against {short} ({d.kind})", fontsize=10)
        ax.xaxis.label.set_fontsize(8 if len(d.label) > 50 else 10)
        if y_key == "e_max" and np.all(y[np.isfinite(y)] > 0):
            ax.set_yscale("log")
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"{y_key}_vs_{_slug(d.label)}.png"
        save_figure(out / name, fig)
        names.append(name)
    return names


def summary_table(summary: dict) -> str:
    """The summary as a Markdown table (README, terminal).

    Parameters
    ----------
    summary : dict
        A result of :func:`run_study` (or of ``summarize``).

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    def pct(p: dict | None) -> str:
        if p is None:
            return "n/a"
        lo, hi = p["ci95"]
        return f"{100 * p['estimate']:.2f}% [{100 * lo:.2f}%, {100 * hi:.2f}%]"

    rows = ["| figure | value |", "|---|---|",
            f"| samples | {summary['samples']} |",
            f"| P(linear verdict unstable), 95% CI | {pct(summary['p_unstable'])} |",
            f"| P(simulation diverged), 95% CI | {pct(summary['p_diverged'])} |"]
    if summary.get("agreement"):
        a = summary["agreement"]
        rows.append(f"| agreement (unstable ⇔ diverged) | {100 * a['rate']:.1f}% "
                    f"({a['stable_but_diverged']} stable but diverged, "
                    f"{a['unstable_but_finished']} unstable but finished) |")
    for key in ("e_max", "e_rms"):
        q = (summary.get("quantiles") or {}).get(key)
        if q:
            rows.append(f"| {key} [rad]: median, 95%, 99%, max | {q['q50']:.4g}, "
                        f"{q['q95']:.4g}, {q['q99']:.4g}, {q['max']:.4g} |")
    q = summary.get("min_phase_margin_deg")
    if q:
        rows.append(f"| smallest phase margin [deg]: 5%, median, 95% | {q['q05']:.3g}, "
                    f"{q['q50']:.3g}, {q['q95']:.3g} |")
    return "\n".join(rows) + "\n"
