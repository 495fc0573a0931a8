"""Batches: many independent jobs in chunks, on local processes or on a Dask cluster.

One layer for every command that runs many jobs (``simulate --sweep``, ``stability
region``, ``montecarlo``, the robust tuner's verification). A task is a module-level
function ``task(shared, items) -> results`` (one result per item) run on a chunk of many
items, so a batch costs one round trip per chunk, not per job. Local processes are the
default; ``scheduler`` (or ``FRACJOINT_SCHEDULER``) names a Dask scheduler instead
(:mod:`.cluster`). Workers hold their own caches (:mod:`.runs`): the compiled library is
found or built in each worker's content-hashed cache, and nothing but plain data (scenario
tables, numbers) travels.

A worker that dies mid-batch loses nothing: its chunks run again elsewhere (Dask's
scheduler does this; the local pool is restarted with the chunks still missing), and as
every job is deterministic the results equal an undisturbed run's.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from fracjoint.derive.errors import EnvironmentFailure, InputError

from .cluster import cluster_workers, connect, run_on_cluster, scheduler_address
from .compiled import process_library
from .resources import check_resources
from .runs import loop_for, run_result, structure_key
from .runs import run_metrics as run_one_metrics
from .scenario import Scenario
from .simulate import BACKENDS, DEFAULT_BACKEND, SimResult

MAX_CHUNK = 64  # items per task at most (a lost chunk costs at most this much work again)
CLUSTER_CHUNKS = 4  # chunks per cluster worker (a round trip to a scheduler costs)
RESTARTS = 3  # times a broken local pool is restarted before the batch gives up

Task = Callable[[Any, list], list]


def default_workers() -> int:
    return os.cpu_count() or 1


def chunk_size(items: int, workers: int, limit: int = MAX_CHUNK) -> int:
    """About :data:`CLUSTER_CHUNKS` chunks per worker, at most ``limit`` items each."""
    return max(1, min(limit, math.ceil(items / (CLUSTER_CHUNKS * max(1, workers)))))


def guided_chunks(total: int, workers: int, limit: int = MAX_CHUNK) -> list[list[int]]:
    """Positions 0..total-1 in chunks that shrink towards the end (guided scheduling): each
    takes a quarter of a worker's share of what is left, at most ``limit``, so there are few
    round trips and the last chunks are a run or two and leave no worker idle for long."""
    chunks, start = [], 0
    while start < total:
        size = max(1, min(limit, math.ceil((total - start) / (4 * max(1, workers)))))
        chunks.append(list(range(start, min(start + size, total))))
        start += size
    return chunks


def _guarded(task: Task, shared: Any, items: list) -> tuple:
    """Run a task; errors come back as plain data (they are re-raised by the caller)."""
    try:
        return ("ok", task(shared, items))
    except InputError as exc:
        return ("input", exc.source, exc.key, exc.expected, str(exc))
    except EnvironmentFailure as exc:
        return ("environment", exc.missing, exc.remedy, exc.detail)


def _unwrap(reply: tuple) -> list:
    kind = reply[0]
    if kind == "ok":
        return reply[1]
    if kind == "input":
        err = InputError(reply[1], reply[2], reply[3])
        err.args = (reply[4],)  # the message as the worker wrote it (with the value)
        raise err
    raise EnvironmentFailure(reply[1], reply[2], reply[3])


class _Progress:
    def __init__(self, total: int, unit: str, enabled: bool):
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm  # deferred: a heavy import, for a terminal only

            self.bar = tqdm(total=total, unit=unit, leave=False, file=sys.stderr, smoothing=0.1)

    def update(self, count: int) -> None:
        if self.bar is not None:
            self.bar.update(count)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def map_chunks(task: Task, shared: Any, items: Sequence, *, scheduler: str | None = None,
               workers: int | None = None, chunk: int | None = None, progress: bool = True,
               unit: str = "run", on_chunk: Callable[[list[int], list], None] | None = None,
               prepare: Callable[[], None] | None = None, source: str = "scheduler"
               ) -> list:
    """``task(shared, chunk)`` over ``items`` in chunks; results in the order of ``items``.

    ``on_chunk(positions, results)`` (positions in ``items``) is called in this process as
    each chunk arrives (in completion order). ``prepare()`` runs here before local worker
    processes start (what it caches, forked workers inherit). ``scheduler`` is a Dask
    address; None reads ``FRACJOINT_SCHEDULER``; without either (or with "") the batch runs
    on ``workers`` local processes (default: all cores; one runs in this process).
    """
    address, source = scheduler_address(scheduler, source)
    items = list(items)
    results: list = [None] * len(items)
    if not items:
        return results
    bar = _Progress(len(items), unit, progress)
    try:
        if address is not None:
            _on_cluster(address, source, task, shared, items, chunk, results, on_chunk, bar)
            return results
        workers = max(1, workers or default_workers())
        chunks = _split(len(items), chunk) if chunk else guided_chunks(len(items), workers)
        if min(workers, len(chunks)) == 1:
            for idx in chunks:
                reply = _guarded(task, shared, [items[i] for i in idx])
                _deliver(idx, _unwrap(reply), results, on_chunk, bar)
            return results
        if prepare is not None:
            prepare()
        _local(task, shared, items, chunks, min(workers, len(chunks)), results, on_chunk, bar)
        return results
    finally:
        bar.close()


def _on_cluster(address: str, source: str, task: Task, shared: Any, items: list,
                chunk: int | None, results: list, on_chunk, bar: _Progress) -> None:
    client = connect(address, source)
    try:
        chunks = _split(len(items), chunk or chunk_size(len(items), cluster_workers(client)))
        for i, reply in run_on_cluster(client, _guarded, task, shared, items, chunks):
            _deliver(chunks[i], _unwrap(reply), results, on_chunk, bar)
    finally:
        client.close()


def _split(total: int, size: int) -> list[list[int]]:
    return [list(range(start, min(start + size, total))) for start in range(0, total, size)]


def _deliver(idx: list[int], out: list, results: list, on_chunk, bar: _Progress) -> None:
    if len(out) != len(idx):
        raise RuntimeError(f"a task returned {len(out)} results for {len(idx)} items")
    for i, r in zip(idx, out, strict=True):
        results[i] = r
    if on_chunk is not None:
        on_chunk(idx, out)
    bar.update(len(idx))


def _worker_init(parent: int) -> None:
    """Worker initialiser: Ctrl-C is the parent's to handle (it ends the workers at once),
    and on Linux a worker ends with the process that started it (a killed batch leaves no
    workers behind)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the request took effect
        os._exit(1)


def _local(task: Task, shared: Any, items: list, chunks: list[list[int]], workers: int,
           results: list, on_chunk, bar: _Progress) -> None:
    """Chunks on a process pool; a pool broken by a dead worker is restarted with the
    chunks still missing."""
    missing = dict(enumerate(chunks))
    for attempt in range(RESTARTS + 1):
        pool = ProcessPoolExecutor(max_workers=min(workers, len(missing)),
                                   initializer=_worker_init, initargs=(os.getpid(),))
        try:
            futures = {pool.submit(_guarded, task, shared, [items[i] for i in idx]): c
                       for c, idx in missing.items()}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    c = futures[f]
                    reply = f.result()  # BrokenProcessPool when a worker died
                    _deliver(missing.pop(c), _unwrap(reply), results, on_chunk, bar)
            return
        except BrokenProcessPool:
            if attempt == RESTARTS:
                raise EnvironmentFailure("local worker processes that stay alive",
                                         f"a worker process died {RESTARTS + 1} times in this "
                                         "batch; check the memory and the system log") from None
        except BaseException:  # an interrupt: end the running chunks too, not only the queued
            _terminate(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """End a pool's worker processes now (Python >= 3.14 has this as a method)."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    for process in list((pool._processes or {}).values()):
        process.terminate()


def _simulate_chunk(backend: str, scenarios: list[Scenario]) -> list[SimResult]:
    return [run_result(sc, backend) for sc in scenarios]


def _metrics_chunk(backend: str, scenarios: list[Scenario]) -> list[dict]:
    return [run_one_metrics(sc, backend) for sc in scenarios]


def _prepare(scenarios: Sequence[Scenario], backend: str) -> Callable[[], None]:
    """Warm this process's caches with the first scenario (forked workers inherit them)."""
    def warm() -> None:
        loop_for(scenarios[0])
        if backend == "compiled":
            process_library(scenarios[0].model.structure)

    return warm


def _check(scenarios: Sequence[Scenario], backend: str) -> None:
    if backend not in BACKENDS:
        raise InputError(None, "backend", "one of " + ", ".join(BACKENDS), backend)
    seen = set()
    for sc in scenarios:  # memory and disk needs, once per structure
        key = structure_key(sc)
        if key not in seen:
            seen.add(key)
            check_resources(sc)


def run_batch(scenarios: Sequence[Scenario], backend: str = DEFAULT_BACKEND,
              workers: int | None = None, progress: bool = True,
              scheduler: str | None = None) -> list[SimResult]:
    """Simulate every (validated) scenario with its recording; results in order.

    Parameters
    ----------
    scenarios : sequence of Scenario
        The runs.
    backend : str
        ``"casadi"`` or ``"compiled"``.
    workers : int, optional
        Local processes (default: all cores).
    progress : bool
        A progress bar on a terminal.
    scheduler : str, optional
        A Dask scheduler address (default ``$FRACJOINT_SCHEDULER``; none: local processes).

    Returns
    -------
    list of SimResult
        One per scenario, in order.
    """
    _check(scenarios, backend)
    return map_chunks(_simulate_chunk, backend, scenarios, scheduler=scheduler, workers=workers,
                      progress=progress, prepare=_prepare(scenarios, backend))


def run_metrics(scenarios: Sequence[Scenario], backend: str = DEFAULT_BACKEND,
                workers: int | None = None, progress: bool = True,
                scheduler: str | None = None) -> list[dict]:
    """The metrics of every (validated) scenario (nothing recorded); results in order."""
    _check(scenarios, backend)
    return map_chunks(_metrics_chunk, backend, scenarios, scheduler=scheduler, workers=workers,
                      progress=progress, prepare=_prepare(scenarios, backend))
