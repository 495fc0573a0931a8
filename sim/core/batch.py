"""Many simulations at once, one process per core, with a progress bar on a terminal."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

from .scenario import Scenario
from .simulate import DEFAULT_BACKEND, SimResult, simulate


def _run(scenario: Scenario, backend: str) -> SimResult:
    return simulate(scenario, backend, progress=False)


def run_batch(scenarios: Sequence[Scenario], backend: str = DEFAULT_BACKEND,
              workers: int | None = None, progress: bool = True) -> list[SimResult]:
    """Simulate every (validated) scenario; results in order."""
    workers = max(1, min(len(scenarios), workers or os.cpu_count() or 1))
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(scenarios), unit="run", leave=False, file=sys.stderr)
    results: list[SimResult] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for res in pool.map(_run, scenarios, [backend] * len(scenarios)):
            results.append(res)
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return results
