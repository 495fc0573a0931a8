"""Batches on a Dask distributed cluster (the ``[dask]`` extra).

A cluster is a ``dask scheduler`` and any number of ``dask worker ADDRESS`` processes on
machines with fracjoint installed. :func:`connect` reaches the scheduler (an address that
does not answer within :data:`CONNECT_TIMEOUT` seconds is bad input, exit 2); the batch
layer (:mod:`.batch`) submits one task per chunk and collects the results as they arrive.
Tasks are plain functions of plain data, so a worker that dies takes only its running
chunks with it and the scheduler runs them again on the others.
"""

from __future__ import annotations

import logging
import os
import re
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from fracjoint.derive.errors import EnvironmentFailure, InputError, require

ENV = "FRACJOINT_SCHEDULER"
CONNECT_TIMEOUT = 10.0  # seconds to wait for a scheduler
_ADDRESS = re.compile(r"^(?:(?:tcp|tls|inproc|ws|wss)://\S+|[\w.\-\[\]:]+:\d+)$")


def scheduler_address(given: str | None, source: str = "scheduler"
                      ) -> tuple[str | None, str]:
    """(address, where it came from): the one given (the ``scheduler`` argument), else
    ``$FRACJOINT_SCHEDULER``, else None.

    An empty ``given`` means local processes whatever the environment says.
    """
    if given is not None:
        return (given or None), source
    env = os.environ.get(ENV, "").strip()
    return (env, ENV) if env else (None, source)


def connect(address: str, source: str = "scheduler", timeout: float | None = None):
    """A ``distributed.Client`` of the scheduler at ``address``.

    Raises :class:`EnvironmentFailure` without the ``[dask]`` extra and
    :class:`InputError` for a malformed address or a scheduler that does not answer.
    """
    if not _ADDRESS.match(address):
        raise InputError(source, address, "a Dask scheduler address tcp://HOST:PORT")
    distributed = require("distributed", "dask")
    timeout = CONNECT_TIMEOUT if timeout is None else timeout

    quiet = [logging.getLogger(name) for name in ("distributed", "distributed.client",
                                                  "distributed.comm", "tornado")]
    levels = [log.level for log in quiet]
    for log in quiet:  # the failed attempts are reported once, below
        log.setLevel(logging.CRITICAL)
    try:
        return distributed.Client(address, timeout=timeout, set_as_default=False)
    except Exception as exc:  # refused, timed out, or something that is not a scheduler
        raise InputError(source, address, "a reachable Dask scheduler (start one with `dask "
                         "scheduler`, workers with `dask worker ADDRESS`)",
                         f"no answer within {timeout:g} s ({type(exc).__name__})") from None
    finally:
        for log, level in zip(quiet, levels, strict=True):
            log.setLevel(level)


def cluster_workers(client) -> int:
    """Threads across the cluster's workers now (at least 1)."""
    try:
        return max(1, sum(client.nthreads().values()))
    except Exception:  # a scheduler without workers yet
        return 1


def run_on_cluster(client, guarded: Callable, task: Callable, shared: Any, items: Sequence,
                   chunks: list[list[int]]) -> Iterator[tuple[int, Any]]:
    """Submit one task per chunk; yield (chunk number, reply) as each finishes.

    A worker that dies is the scheduler's business: it reruns the lost chunks elsewhere.
    A chunk that kills workers again and again ends the batch (``KilledWorker``).
    """
    distributed = require("distributed", "dask")
    token = uuid.uuid4().hex[:12]
    futures = {client.submit(guarded, task, shared, [items[i] for i in idx],
                             key=f"fracjoint-{token}-{c}", pure=False): c
               for c, idx in enumerate(chunks)}
    try:
        for future in distributed.as_completed(futures, loop=client.loop):
            c = futures[future]
            try:
                reply = future.result()
            except distributed.client.FutureCancelledError as exc:
                raise EnvironmentFailure("a scheduler that keeps the batch's tasks",
                                         "the scheduler cancelled them: check that it is still "
                                         "running", str(exc)) from None
            except Exception as exc:  # KilledWorker, lost connection, a worker's failure
                if isinstance(exc, InputError | EnvironmentFailure):
                    raise
                raise EnvironmentFailure("workers that finish the batch's tasks",
                                         "check the workers' logs (a chunk that kills its "
                                         "worker repeatedly ends the batch)",
                                         f"{type(exc).__name__}: {exc}") from None
            future.release()
            yield c, reply
    finally:
        client.cancel([f for f in futures if not f.done()])
