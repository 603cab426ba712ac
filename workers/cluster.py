"""Start or join a dask cluster and give the runner a ``map``-like executor.

Where the workers come from (``ClusterSpec``, the ``--cluster`` / ``--scheduler`` options):

- ``local`` (default): dask's ``LocalCluster`` in this process, one single-threaded worker
  process per core, scheduler and dashboard on loopback only;
- ``slurm`` / ``pbs``: dask-jobqueue's ``SLURMCluster`` / ``PBSCluster``. The scheduler runs in
  this process (as dask-jobqueue's documentation does it); ``--jobs N`` batch jobs are submitted,
  each starting one single-threaded worker process per core. They join whenever the batch
  system starts them;
- ``jobqueue-local``: dask-jobqueue's own local backend (jobs are plain processes on this
  machine): the job machinery without a batch system, for trying it out and for tests;
- ``--scheduler ADDRESS`` joins a scheduler someone else started (``dask scheduler`` plus
  ``dask worker`` processes); ``--scheduler inline`` runs everything here without dask.

A bound executor is ``map_fn(task, items)``: it yields ``task(item, trial)`` for every item, in
completion order. Workers may still be queued when a run starts, so binding waits for the first
one (``--wait-timeout``). The trial is scattered to the workers once (broadcast); a worker
joining later copies it from a peer. When every worker holding it is gone the copy is lost, and
the tasks fall back to a ``TrialRef``: each worker reads the prepared trial from the shared
cache itself (once per process; ``mcmc_coord.runner.with_trial``). Dask reschedules the tasks of
a worker that dies; chunk files are written atomically and named by chunk, so a recomputed
chunk can never duplicate samples.

Nothing here is imported by the library; dask and dask-jobqueue are imported when a cluster is
opened, so building the command line stays cheap.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
from concurrent.futures import CancelledError
from dataclasses import dataclass, fields
from collections.abc import Callable, Iterator

from mcmc_coord.errors import RunError

#: dask's nanny sets MALLOC_TRIM_THRESHOLD_, which also pins glibc's mmap threshold at 128 kB:
#: every solver temporary is then mmapped and page-faulted afresh (measured: 1.17 -> 1.72 s per
#: 500-sample chunk). A 16 MB mmap threshold restores the normal heap reuse.
WORKER_ENVIRONMENT = {"distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": 16 * 2**20}

#: First lines of every batch job: one BLAS thread per worker process (a worker per core), and
#: the mmap threshold above (the nanny's environment setting does not travel into a job).
JOB_PROLOGUE = ["export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 MALLOC_MMAP_THRESHOLD_=16777216"]

CLUSTER_KINDS = ("local", "slurm", "pbs", "jobqueue-local")
JOBQUEUE_KINDS = ("slurm", "pbs", "jobqueue-local")

#: Seconds to wait for the first worker: batch jobs may sit in a queue; a local cluster's workers
#: are up before the run starts, so waiting long there would only hide a failure.
WAIT_EXTERNAL_S = 300.0
WAIT_LOCAL_S = 60.0
#: Seconds to keep trying to reach a scheduler given by address (capped by --wait-timeout).
CONNECT_S = 15.0
MEMORY_PER_CORE_GB = 2


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class ClusterSpec:
    """Where a run's workers come from (the ``--cluster`` options; see the module docstring)."""

    scheduler: str | None = None  # address of a running scheduler, "inline", or None: start one here
    workers: int | None = None  # local: worker processes (None: one per core)
    cluster: str = "local"  # one of CLUSTER_KINDS
    jobs: int = 2  # batch jobs to submit
    cores: int = 8  # per job; one single-threaded worker process per core
    memory: str | None = None  # per job, e.g. "16GB" (None: 2 GB per core)
    walltime: str = "01:00:00"
    interface: str | None = None  # network interface of scheduler and workers, e.g. ib0
    local_directory: str | None = None  # workers' scratch folder (dask spills there)
    account: str | None = None
    queue: str | None = None
    wait_timeout: float | None = None  # s for the first worker (None: WAIT_EXTERNAL_S / WAIT_LOCAL_S)

    def __post_init__(self):
        if self.cluster not in CLUSTER_KINDS:
            raise RunError(f"unknown --cluster {self.cluster!r} (one of {', '.join(CLUSTER_KINDS)})")
        if self.scheduler and self.cluster != "local":
            raise RunError(f"--scheduler joins a running cluster and --cluster {self.cluster} starts one: give one of them")
        if min(self.jobs, self.cores, self.workers or 1) < 1 or (self.wait_timeout is not None and self.wait_timeout <= 0):
            raise RunError("--jobs, --cores, --workers and --wait-timeout must be positive")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ClusterSpec:
        """The options ``add_cluster_arguments`` added (those missing from ``args`` keep their defaults)."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)
                      if getattr(args, f.name, None) is not None})

    @property
    def external(self) -> bool:
        """Workers started by someone else (a batch system, or whoever runs ``dask worker``)."""
        return bool(self.scheduler) or self.cluster in JOBQUEUE_KINDS

    @property
    def timeout(self) -> float:
        if self.wait_timeout is not None:
            return float(self.wait_timeout)
        return WAIT_EXTERNAL_S if self.external else WAIT_LOCAL_S

    @property
    def job_memory(self) -> str:
        return self.memory or f"{MEMORY_PER_CORE_GB * self.cores}GB"


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that say where a run's workers come from (``ClusterSpec.from_args`` reads them)."""
    g = parser.add_argument_group("cluster", "where the workers come from (default: a local cluster, one worker per core)")
    g.add_argument("--scheduler", metavar="ADDRESS|inline",
                   help="join the running dask scheduler at ADDRESS (tcp://host:port; its workers must see the run "
                        "folder and the cache at the same absolute paths), or 'inline': no dask, everything in this "
                        "process (default: start a cluster here, see --cluster)")
    g.add_argument("--workers", type=int, metavar="N",
                   help=f"--cluster local: worker processes (default: one per core, here {default_workers()})")
    g.add_argument("--cluster", choices=CLUSTER_KINDS,
                   help="start the workers: 'local' (dask LocalCluster on this machine; default), 'slurm' or 'pbs' "
                        "(batch jobs through dask-jobqueue, scheduler in this process), 'jobqueue-local' "
                        "(dask-jobqueue's jobs as local processes, for trying it out)")
    g.add_argument("--jobs", type=int, metavar="N",
                   help=f"slurm/pbs/jobqueue-local: batch jobs to submit (default {ClusterSpec.jobs})")
    g.add_argument("--cores", type=int, metavar="N",
                   help=f"slurm/pbs/jobqueue-local: cores per job, one single-threaded worker process each "
                        f"(default {ClusterSpec.cores})")
    g.add_argument("--memory", metavar="SIZE",
                   help=f"slurm/pbs/jobqueue-local: memory per job, e.g. 16GB (default {MEMORY_PER_CORE_GB} GB per core)")
    g.add_argument("--walltime", metavar="HH:MM:SS",
                   help=f"slurm/pbs: wall time per job (default {ClusterSpec.walltime})")
    g.add_argument("--interface", metavar="NAME",
                   help="slurm/pbs/jobqueue-local: network interface the scheduler and workers listen on, e.g. ib0 "
                        "(default: the scheduler listens on every interface, workers on their host's)")
    g.add_argument("--local-directory", dest="local_directory", metavar="DIR",
                   help="local/slurm/pbs/jobqueue-local: the workers' scratch folder, e.g. node-local $TMPDIR (default: dask's, "
                        "under the system temporary folder)")
    g.add_argument("--account", help="slurm/pbs: account charged for the jobs (default: none given, the site's default)")
    g.add_argument("--queue", help="slurm/pbs: partition or queue (default: none given, the site's default)")
    g.add_argument("--wait-timeout", type=float, dest="wait_timeout", metavar="SECONDS",
                   help=f"seconds to wait for the first worker (and, at most {CONNECT_S:g} s of it, for a --scheduler "
                        f"to answer) before giving up (default {WAIT_EXTERNAL_S:g} s for --scheduler and batch jobs, "
                        f"{WAIT_LOCAL_S:g} s for a local cluster)")


class Executor:
    """A connection to workers (or none: inline) that binds the run's trial into a ``map_fn``."""

    def __init__(self, client=None, cluster=None, spec: ClusterSpec | None = None, log: Callable = _stderr):
        self.client, self.cluster, self.spec, self.log = client, cluster, spec or ClusterSpec(), log

    @property
    def n_workers(self) -> int:
        return 1 if self.client is None else len(self.client.nthreads())

    @property
    def address(self) -> str:
        return "" if self.client is None else self.client.scheduler.address

    @property
    def description(self) -> str:
        if self.client is None:
            return "in-process (no dask)"
        if self.spec.cluster in JOBQUEUE_KINDS:
            kind = (f"{self.spec.cluster} cluster ({self.spec.jobs} jobs x {self.spec.cores} workers requested), "
                    f"scheduler {self.address}")
        else:
            kind = "local cluster" if self.cluster is not None else f"cluster {self.address}"
        return f"{kind}, {self.n_workers} workers, dashboard {self.client.dashboard_link}"

    def wait_for_workers(self) -> None:
        """Return once a worker is connected; a RunError after ``spec.timeout`` seconds."""
        if self.client is None or self.n_workers:
            return
        timeout = self.spec.timeout
        self.log(f"waiting up to {timeout:g} s for a dask worker to join the scheduler at {self.address}")
        try:
            self.client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            raise RunError(f"no dask worker joined the scheduler at {self.address} within {timeout:g} s "
                           "(--wait-timeout); start workers, or wait longer") from None

    def bind(self, trial, ref=None) -> Callable:
        """``map_fn(task, items)`` running ``task(item, trial)``; ``ref`` (a ``TrialRef``) lets a
        worker load the trial itself when the scattered copy is gone."""
        from mcmc_coord.runner import inline_map

        if self.client is None:
            return inline_map(trial)
        self.wait_for_workers()  # scattering to no worker fails ("No valid workers found")
        return DaskMap(self, trial, ref)


class DaskMap:
    """``map_fn`` on a dask client: the trial scattered once; its cache reference when lost."""

    #: a run whose trial copy is lost this often is losing its workers faster than it computes
    MAX_RECOVERIES = 5

    def __init__(self, executor: Executor, trial, ref=None):
        self.executor, self.trial, self.ref = executor, trial, ref
        self.client = executor.client
        self.generation = 0  # which trial copy (scatter, cache reference) tasks are submitted with
        self.recoveries = 0
        self.trial_future = self._scatter()

    def _scatter(self):
        try:
            return self.client.scatter(self.trial, broadcast=True)
        except TimeoutError:  # the workers left between waiting for them and now
            if self.ref is None:
                raise RunError(f"the workers of the scheduler at {self.executor.address} left before the trial "
                               "could be sent to them") from None
            return None  # the tasks wait in the scheduler and read the trial from the cache

    def _recover(self) -> None:
        """Every worker holding the scattered trial left (dask cancels the tasks needing it, "lost
        dependencies"): from now on workers read it from the cache, or, without a cache
        reference, it is scattered again."""
        self.recoveries += 1
        if self.recoveries > self.MAX_RECOVERIES:
            raise RunError(f"the workers holding the trial left {self.recoveries} times; the cluster at "
                           f"{self.executor.address} is losing workers faster than they compute")
        self.generation += 1
        if self.ref is not None:
            self.executor.log(f"the scattered trial was lost with its workers; workers read it from {self.ref.folder}")
            self.trial_future = None
            return
        self.executor.log("the scattered trial was lost with its workers; sending it again")
        self.executor.wait_for_workers()
        self.trial_future = self._scatter()

    def _submit(self, task, items: list) -> list:
        from mcmc_coord.runner import with_trial

        return self.client.map(with_trial, items, task=task, trial=self.trial_future, ref=self.ref, pure=False)

    def __call__(self, task, items) -> Iterator:
        from dask.distributed import as_completed

        items = list(items)
        if not items:
            return
        futures = self._submit(task, items)
        pending = {f.key: (f, item, self.generation) for f, item in zip(futures, items)}
        done = as_completed(futures)
        try:
            for future in done:
                _, item, generation = pending.pop(future.key)
                try:
                    result = future.result()
                except CancelledError:
                    if self.client.status != "running":
                        raise
                    if generation == self.generation:  # the first of the tasks cancelled with this copy
                        self._recover()
                    (retry,) = self._submit(task, [item])
                    pending[retry.key] = (retry, item, self.generation)
                    done.add(retry)
                    continue
                yield result
        finally:
            if pending:  # an error or an abandoned generator: leave no work behind on the cluster
                self.client.cancel([f for f, _, _ in pending.values()])


def _import_jobqueue():
    try:
        import dask_jobqueue
        import dask_jobqueue.local
    except ImportError:
        raise RunError("--cluster slurm/pbs/jobqueue-local needs dask-jobqueue: pip install 'mcmc_coord[cluster]'") from None
    return dask_jobqueue


def jobqueue_cluster(spec: ClusterSpec):
    """The dask-jobqueue cluster of ``spec``, its scheduler running in this process; no job is
    submitted yet (``cluster.scale(jobs=N)`` does that; ``cluster.job_script()`` shows a job)."""
    jq = _import_jobqueue()
    common = dict(cores=spec.cores, processes=spec.cores, memory=spec.job_memory, interface=spec.interface,
                  local_directory=spec.local_directory,
                  # the dashboard has no authentication: loopback only (reach it with ssh -L)
                  scheduler_options={"dashboard_address": "127.0.0.1:0"})
    if spec.cluster == "jobqueue-local":
        # its jobs are a command line run without a shell: no prologue (export) possible
        return jq.local.LocalCluster(**common)
    cls = jq.SLURMCluster if spec.cluster == "slurm" else jq.PBSCluster
    return cls(**common, walltime=spec.walltime, account=spec.account, queue=spec.queue,
               job_script_prologue=JOB_PROLOGUE)


def _local_cluster(spec: ClusterSpec):
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set(WORKER_ENVIRONMENT):
        return LocalCluster(n_workers=spec.workers or default_workers(), threads_per_worker=1, processes=True,
                            host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=40,
                            local_directory=spec.local_directory)


def _connect(spec: ClusterSpec):
    """(client, cluster started here or None)."""
    from dask.distributed import Client

    if spec.scheduler:
        timeout = min(CONNECT_S, spec.timeout)
        try:
            return Client(spec.scheduler, timeout=f"{timeout}s"), None
        except (OSError, TimeoutError) as exc:
            raise RunError(f"cannot reach the dask scheduler at {spec.scheduler!r} within {timeout:g} s ({exc}); "
                           "start it, or leave --scheduler out for a local cluster") from None
    if spec.cluster in JOBQUEUE_KINDS:
        cluster = jobqueue_cluster(spec)
        submit = getattr(cluster.job_cls, "submit_command", None)
        if submit and shutil.which(submit) is None:  # else the jobs fail in the background, unseen
            cluster.close()
            raise RunError(f"--cluster {spec.cluster} submits jobs with {submit}, which is not on PATH here; "
                           "run on the cluster's login node")
        try:
            cluster.scale(jobs=spec.jobs)
            return Client(cluster), cluster
        except BaseException:
            cluster.close()
            raise
    cluster = _local_cluster(spec)
    return Client(cluster), cluster


@contextlib.contextmanager
def open_executor(spec: ClusterSpec | str | None = None, n_workers: int | None = None,
                  log: Callable = _stderr) -> Iterator[Executor]:
    """An ``Executor`` for ``spec`` (or, as before, a scheduler address / "inline" and a local
    worker count); the cluster it started is closed (batch jobs cancelled) on exit."""
    if not isinstance(spec, ClusterSpec):
        spec = ClusterSpec(scheduler=spec, workers=n_workers)
    if spec.scheduler == "inline":
        yield Executor(spec=spec, log=log)
        return
    client, cluster = _connect(spec)
    try:
        yield Executor(client, cluster, spec, log)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
