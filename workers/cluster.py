"""Start or join a dask cluster and give the runner a ``map``-like executor.

Default: a ``LocalCluster`` with one single-threaded worker process per core, listening on
loopback only (scheduler and dashboard). ``--scheduler ADDRESS`` joins a running cluster
instead (``workers/jobqueue_example.py`` shows one on SLURM/PBS). ``--scheduler inline`` runs
everything in this process without dask (debugging, tests).

A bound executor is ``map_fn(task, items)``: it yields ``task(item, trial)`` for every item, in
completion order. The trial is sent to every worker once (scattered with broadcast), never per
task. Dask reschedules the tasks of a worker that dies; chunk files are written atomically and
named by chunk, so a recomputed chunk can never duplicate samples.
"""
from __future__ import annotations

import contextlib
import os
from typing import Callable, Iterator

from mcmc_coord.errors import RunError
from mcmc_coord.runner import inline_map
from mcmc_coord.trial import PreparedTrial


#: dask's nanny sets MALLOC_TRIM_THRESHOLD_, which also pins glibc's mmap threshold at 128 kB:
#: every solver temporary is then mmapped and page-faulted afresh (measured: 1.17 -> 1.72 s per
#: 500-sample chunk). A 16 MB mmap threshold restores the normal heap reuse.
WORKER_ENVIRONMENT = {"distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": 16 * 2**20}


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


class Executor:
    def __init__(self, client=None, cluster=None):
        self.client, self.cluster = client, cluster

    @property
    def n_workers(self) -> int:
        return 1 if self.client is None else len(self.client.scheduler_info()["workers"])

    @property
    def description(self) -> str:
        if self.client is None:
            return "in-process (no dask)"
        kind = "local cluster" if self.cluster is not None else f"cluster {self.client.scheduler.address}"
        return f"{kind}, {self.n_workers} workers, dashboard {self.client.dashboard_link}"

    def bind(self, trial: PreparedTrial) -> Callable:
        if self.client is None:
            return inline_map(trial)
        from dask.distributed import as_completed

        client = self.client
        trial_future = client.scatter(trial, broadcast=True)

        def map_fn(task, items):
            items = list(items)
            if not items:
                return
            futures = client.map(task, items, trial=trial_future, pure=False)
            for future in as_completed(futures):
                yield future.result()

        return map_fn


@contextlib.contextmanager
def open_executor(scheduler: str | None = None, n_workers: int | None = None) -> Iterator[Executor]:
    if scheduler == "inline":
        yield Executor()
        return
    import dask
    from dask.distributed import Client, LocalCluster

    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout="15s")
        else:
            with dask.config.set(WORKER_ENVIRONMENT):
                cluster = LocalCluster(n_workers=n_workers or default_workers(), threads_per_worker=1,
                                       processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                       silence_logs=40)
            client = Client(cluster)
    except (OSError, TimeoutError) as exc:
        raise RunError(f"cannot reach the dask scheduler at {scheduler!r} ({exc}); start it, or leave "
                       "--scheduler out for a local cluster") from None
    try:
        yield Executor(client, cluster)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
