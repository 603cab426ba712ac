"""Start or join a dask cluster and give the runner a ``map``-like executor.

Default: a ``LocalCluster`` with one single-threaded worker process per core, listening on
loopback only (scheduler and dashboard). ``--scheduler ADDRESS`` joins an existing cluster
instead (see ``workers/jobqueue_example.py`` for SLURM/PBS). ``--scheduler inline`` runs the
chunks in this process without dask (debugging, tests).
"""
from __future__ import annotations

import contextlib
import os
from typing import Callable, Iterator

from mcmc_coord.runner import compute_chunk
from mcmc_coord.trial import PreparedTrial

from .tasks import solve_chunk


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


@contextlib.contextmanager
def executor_for(trial: PreparedTrial, scheduler: str | None = None, n_workers: int | None = None,
                 log=None) -> Iterator[tuple[Callable, Callable, int]]:
    """Yields ``(map_fn, task, n_workers)`` for ``runner.execute``."""
    log = log or (lambda msg: None)
    if scheduler == "inline":
        yield map, (lambda spec: compute_chunk(trial, spec)), 1
        return
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        n = n_workers or default_workers()
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", silence_logs=40)
        client = Client(cluster)
        log(f"local dask cluster: {n} workers, dashboard {client.dashboard_link}")
    try:
        n = len(client.scheduler_info()["workers"])
        trial_future = client.scatter(trial, broadcast=True)

        def map_fn(task, specs):
            specs = list(specs)
            if not specs:
                return
            futures = client.map(task, specs, trial=trial_future, pure=False)
            for future in as_completed(futures):
                yield future.result()

        yield map_fn, solve_chunk, n
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
