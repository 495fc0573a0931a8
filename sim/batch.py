"""Many simulations at once, one process per core, with a progress bar on a terminal."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from .scenario import load_scenario
from .simulate import SimResult, simulate

Job = tuple[str | None, tuple[str, ...]]  # (scenario file, --set overrides)


def _run(job: Job, backend: str) -> SimResult:
    path, overrides = job
    return simulate(load_scenario(path, overrides), backend, progress=False)


def run_batch(jobs: Sequence[Job], backend: str = "casadi", workers: int | None = None,
              progress: bool = True) -> list[SimResult]:
    """Run every job (validated first, so bad input fails before any work); results in order."""
    for path, overrides in jobs:
        load_scenario(path, overrides)
    workers = max(1, min(len(jobs), workers or os.cpu_count() or 1))
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="run", leave=False, file=sys.stderr)
    results: list[SimResult] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for res in pool.map(_run, jobs, [backend] * len(jobs)):
            results.append(res)
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return results


def job(scenario: str | Path | None, overrides: Sequence[str]) -> Job:
    return (str(scenario) if scenario is not None else None, tuple(overrides))
