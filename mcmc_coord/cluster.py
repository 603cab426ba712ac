"""Start or join a dask cluster and give the runner a ``map``-like executor.

Where the workers come from (``ClusterSpec``, the ``--cluster`` / ``--scheduler`` options):

- ``local`` (default): one single-threaded worker per core on this machine (``--local-workers``;
  ``LOCAL_WORKERS``). With the compiled (numba) kernel, which releases the GIL, the workers are
  threads of this process taking the tasks from one priority queue (``WorkerThreads``), without
  dask: no scheduler to start or to share the GIL with, no worker processes, no numba cache to
  load in each, no trial scattered or results pickled. ``--local-workers dask-threads`` gives the
  same threads under dask's ``LocalCluster`` (its scheduler and dashboard, on loopback only). With
  the numpy kernel, or ``--local-workers processes``, dask's ``LocalCluster`` of one worker process
  per core;
- ``slurm`` / ``pbs``: dask-jobqueue's ``SLURMCluster`` / ``PBSCluster``. The scheduler runs in
  this process (as dask-jobqueue's documentation does it); ``--jobs N`` batch jobs are submitted,
  each starting one single-threaded worker process per core. They join whenever the batch
  system starts them;
- ``jobqueue-local``: dask-jobqueue's own local backend (jobs are plain processes on this
  machine): the job machinery without a batch system, for trying it out and for tests;
- ``--scheduler ADDRESS`` (or ``--scheduler-file FILE``, the file ``dask scheduler
  --scheduler-file`` writes) joins a scheduler someone else started (``dask scheduler`` plus
  ``dask worker`` processes); ``--scheduler inline`` runs everything here without dask.

Local modes (``local``, ``jobqueue-local``) listen on 127.0.0.1 only: scheduler, workers, nannies
and dashboards. Batch clusters talk TLS with temporary certificates by default (``--tls``):
their scheduler listens on the login node's network, and dask's comms take pickled tasks from
whoever connects. A site's dask-jobqueue configuration (``jobqueue.yaml``: prologue, walltime,
cores, memory, account, queue, ...) is used for whatever the command line does not give.

A bound executor is ``map_fn(task, items)``: it yields ``task(item, trial)`` for every item, in
completion order (plain worker threads share the trial and stop there; the rest of this paragraph
is about dask's workers). Workers may still be queued when a run starts, so binding waits for the
first one (``--wait-timeout``). The trial is scattered to the workers once (broadcast); a worker
joining later copies it from a peer. When every worker holding it is gone the copy is lost, and
the tasks fall back to a ``TrialRef``: each worker reads the prepared trial from the shared
cache itself (once per process; ``mcmc_coord.runner.with_trial``). Dask reschedules the tasks of
a worker that dies; chunk files are written atomically and named by chunk, so a recomputed
chunk can never duplicate samples.

Nothing here is imported by the library; dask and dask-jobqueue are imported when a dask cluster
is opened (never for plain worker threads), so building the command line stays cheap.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import contextvars
import itertools
import json
import math
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import CancelledError, Future, as_completed
from dataclasses import dataclass, fields
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import ConfigError, RunError

#: dask's nanny sets MALLOC_TRIM_THRESHOLD_ (64 kB), which also pins glibc's mmap threshold at
#: 128 kB: every solver temporary is then mmapped and page-faulted afresh (measured: 1.17 -> 1.72 s
#: per 500-sample chunk). Any fixed threshold (16 MB helps) still leaves the larger temporaries
#: mmapped (3e5 page faults per chunk); unset (None: dask's way to drop one of its variables),
#: glibc adapts both thresholds to the solver's arrays as in a plain process (1e4 page faults,
#: 10-15 % less CPU per chunk than 16 MB). Batch jobs set 16 MB in their prologue instead.
WORKER_ENVIRONMENT = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}

#: What a local worker imports as it starts (while the run loads its trial), not at its first
#: task: the chunk task's modules (solver, Parquet store).
WORKER_PRELOAD = ("mcmc_coord.runner",)

#: First lines of every batch job: one BLAS thread per worker process (a worker per core), and
#: a 16 MB mmap threshold against the trim threshold the nanny sets there (the local cluster's
#: setting above does not travel into a job).
JOB_PROLOGUE = ["export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 MALLOC_MMAP_THRESHOLD_=16777216"]

CLUSTER_KINDS = ("local", "slurm", "pbs", "jobqueue-local")
#: ``--local-workers``: "auto" is threads with the numba kernel (it runs without the GIL; on 2 cores a
#: 10k iid run took 15 s of CPU against 22-23 s with worker processes, same bits), processes with the
#: numpy one (numpy's many small calls hold the GIL). "threads" are plain worker threads; "dask-threads"
#: the same threads under dask's LocalCluster, for its dashboard: its start (0.7 s) and its
#: scheduler's event loop, which takes the GIL between the solving threads at every task, cost a
#: 10k iid run 0.5 s and a tempering run 1.7 s on a quiet machine (7.83 -> 7.37 s, 12.74 -> 11.07 s,
#: same values; docs/cluster.md)
LOCAL_WORKERS = ("auto", "threads", "processes", "dask-threads")
#: the kinds whose workers are threads of this process
THREAD_WORKERS = ("threads", "dask-threads")
JOBQUEUE_KINDS = ("slurm", "pbs", "jobqueue-local")

#: Seconds to wait for the first worker: batch jobs may sit in a queue; a local cluster's workers
#: are up before the run starts, so waiting long there would only hide a failure.
WAIT_EXTERNAL_S = 300.0
WAIT_LOCAL_S = 60.0
#: Seconds to keep trying to reach a scheduler given by address or file (capped by
#: --wait-timeout); with Python's start-up the command fails within 15 s.
CONNECT_S = 8.0
#: Seconds between checks, while waiting for the first worker, that the batch jobs still exist.
JOB_POLL_S = 5.0
#: Seconds sbatch/qsub may take to accept or refuse the jobs (it retries an unreachable controller).
SUBMIT_S = 120.0
MEMORY_PER_CORE_GB = 2
#: Job defaults where neither the command line nor the site's jobqueue.yaml says otherwise.
DEFAULT_CORES = 8
DEFAULT_WALLTIME = "01:00:00"
LOOPBACK = "127.0.0.1"


#: the priority of the tasks submitted in this context (``submission_priority``)
_PRIORITY: contextvars.ContextVar[int] = contextvars.ContextVar("mcmc_coord_submission_priority", default=0)
#: inside ``several_runs``
_SEVERAL_RUNS: contextvars.ContextVar[bool] = contextvars.ContextVar("mcmc_coord_several_runs", default=False)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class ClusterSpec:
    """Where a run's workers come from (the ``--cluster`` options; see the module docstring)."""

    scheduler: str | None = None  # address of a running scheduler (or its scheduler file), "inline", or None
    scheduler_file: str | None = None  # the JSON file `dask scheduler --scheduler-file` writes
    workers: int | None = None  # local: worker processes (None: one per core)
    cluster: str = "local"  # one of CLUSTER_KINDS
    jobs: int = 2  # batch jobs to submit
    # The job options below left None come from the site's jobqueue.yaml, else the defaults above.
    cores: int | None = None  # per job; one single-threaded worker process per core
    memory: str | None = None  # per job, e.g. "16GB" (else 2 GB per core)
    walltime: str | None = None
    interface: str | None = None  # slurm/pbs: network interface of scheduler and workers, e.g. ib0
    local_directory: str | None = None  # workers' scratch folder (dask spills there)
    account: str | None = None
    queue: str | None = None
    wait_timeout: float | None = None  # s for the first worker (None: WAIT_EXTERNAL_S / WAIT_LOCAL_S)
    tls: bool | None = None  # temporary TLS certificates (None: on for the dask-jobqueue kinds)
    local_workers: str = "auto"  # local: one of LOCAL_WORKERS

    def __post_init__(self):
        if self.cluster not in CLUSTER_KINDS:
            raise RunError(f"unknown --cluster {self.cluster!r} (one of {', '.join(CLUSTER_KINDS)})")
        if self.scheduler and self.scheduler_file:
            raise RunError("--scheduler and --scheduler-file both name a running scheduler: give one of them")
        joins = "--scheduler" if self.scheduler else "--scheduler-file" if self.scheduler_file else None
        if joins and self.cluster != "local":
            raise RunError(f"{joins} joins a running cluster and --cluster {self.cluster} starts one: give one of them")
        if joins and self.tls and self.scheduler != "inline":
            raise RunError(f"--tls makes certificates for a cluster started here; {joins} joins one whose "
                           "TLS settings are in its dask configuration (distributed.comm.tls)")
        if self.local_workers not in LOCAL_WORKERS:
            raise RunError(f"unknown --local-workers {self.local_workers!r} (one of {', '.join(LOCAL_WORKERS)})")
        if self.local_workers in THREAD_WORKERS and self.tls:
            raise RunError(f"--local-workers {self.local_workers} are threads of this process: there is no "
                           "connection for --tls to protect; drop one of them")
        if self.interface and self.cluster not in ("slurm", "pbs"):
            raise RunError(f"--interface is for --cluster slurm/pbs; --cluster {self.cluster} listens on "
                           f"{LOOPBACK} only")
        for name in ("workers", "cores"):  # None: the default; 0 is not (``or 1`` below would take it for one)
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"ClusterSpec {name} (--{name}) must be a whole number of at least 1, not {value!r}")
        if (min(self.jobs, self.cores or 1, self.workers or 1) < 1
                or (self.wait_timeout is not None and self.wait_timeout <= 0)):
            raise RunError("--jobs, --cores, --workers and --wait-timeout must be positive")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ClusterSpec:
        """The options ``add_cluster_arguments`` added (those missing from ``args`` keep their defaults)."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)
                      if getattr(args, f.name, None) is not None})

    @property
    def external(self) -> bool:
        """Workers started by someone else (a batch system, or whoever runs ``dask worker``)."""
        return bool(self.scheduler or self.scheduler_file) or self.cluster in JOBQUEUE_KINDS

    def threaded(self) -> bool:
        """Whether a local cluster's workers are threads of this process (``LOCAL_WORKERS``)."""
        if self.external or self.cluster != "local" or self.local_workers == "processes" or self.use_tls:
            return False
        if self.local_workers in THREAD_WORKERS:
            return True
        from .errors import SolveError
        from .solve.kernels import default_kernel

        try:
            return default_kernel() == "numba"
        except SolveError:  # a bad MCMC_COORD_KERNEL: the run stops on it before any work (kernels.warm_up)
            return False

    def plain_threads(self) -> bool:
        """Whether the workers are threads of this process without dask (``WorkerThreads``): local
        threads other than ``--local-workers dask-threads``."""
        return self.local_workers != "dask-threads" and self.threaded()

    @property
    def use_tls(self) -> bool:
        return self.tls if self.tls is not None else self.cluster in JOBQUEUE_KINDS

    @property
    def timeout(self) -> float:
        if self.wait_timeout is not None:
            return float(self.wait_timeout)
        return WAIT_EXTERNAL_S if self.external else WAIT_LOCAL_S


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that say where a run's workers come from (``ClusterSpec.from_args`` reads them)."""
    g = parser.add_argument_group("cluster", "where the workers come from (default: a local cluster, one worker per core)")
    g.add_argument("--scheduler", metavar="ADDRESS|FILE|inline",
                   help="join the running dask scheduler at ADDRESS (tcp://host:port, or the JSON file "
                        "`dask scheduler --scheduler-file` wrote; its workers must see the run folder and the cache "
                        "at the same absolute paths), or 'inline': no dask, everything in this process "
                        "(default: start a cluster here, see --cluster)")
    g.add_argument("--scheduler-file", dest="scheduler_file", metavar="FILE",
                   help="join the dask scheduler whose `dask scheduler --scheduler-file FILE` wrote FILE; a file not "
                        f"written yet is waited for (at most {CONNECT_S:g} s) (default: none)")
    g.add_argument("--workers", type=int, metavar="N",
                   help=f"--cluster local: workers (default: one per core, here {default_workers()})")
    g.add_argument("--local-workers", dest="local_workers", choices=LOCAL_WORKERS,
                   help="--cluster local: the workers are threads of this process ('threads': no dask scheduler, "
                        "no dashboard; 'dask-threads': the same threads under a dask LocalCluster, with its "
                        "dashboard, about 0.5-2 s slower per run) or dask worker processes ('processes'); 'auto' "
                        "is 'threads' with the compiled (numba) kernel, which runs without Python's lock, "
                        "'processes' with the numpy one (default: auto)")
    g.add_argument("--cluster", choices=CLUSTER_KINDS,
                   help="start the workers: 'local' (on this machine, see --local-workers; default), 'slurm' or 'pbs' "
                        "(batch jobs through dask-jobqueue, scheduler in this process), 'jobqueue-local' "
                        "(dask-jobqueue's jobs as local processes, for trying it out)")
    g.add_argument("--jobs", type=int, metavar="N",
                   help=f"slurm/pbs/jobqueue-local: batch jobs to submit (default {ClusterSpec.jobs})")
    site = "the site's jobqueue.yaml, else"
    g.add_argument("--cores", type=int, metavar="N",
                   help=f"slurm/pbs/jobqueue-local: cores per job, one single-threaded worker process each "
                        f"(default: {site} {DEFAULT_CORES})")
    g.add_argument("--memory", metavar="SIZE",
                   help=f"slurm/pbs/jobqueue-local: memory per job, e.g. 16GB (default: {site} "
                        f"{MEMORY_PER_CORE_GB} GB per core)")
    g.add_argument("--walltime", metavar="HH:MM:SS",
                   help=f"slurm/pbs: wall time per job (default: {site} {DEFAULT_WALLTIME})")
    g.add_argument("--interface", metavar="NAME",
                   help="slurm/pbs: network interface the scheduler and workers listen on, e.g. ib0 (default: "
                        f"{site} the scheduler on every interface, workers on their host's; local modes always "
                        f"use {LOOPBACK})")
    g.add_argument("--local-directory", dest="local_directory", metavar="DIR",
                   help="local/slurm/pbs/jobqueue-local: the workers' scratch folder, e.g. node-local $TMPDIR (default: "
                        f"{site} dask's, under the system temporary folder)")
    g.add_argument("--account", help=f"slurm/pbs: account charged for the jobs (default: {site} none given)")
    g.add_argument("--queue", help=f"slurm/pbs: partition or queue (default: {site} none given)")
    g.add_argument("--tls", action=argparse.BooleanOptionalAction,
                   help="scheduler, workers and this client talk TLS with temporary certificates made for this run "
                        "(dask's Security.temporary(); about 1.5 s to make), so only this run's workers can connect; "
                        "slurm/pbs write the workers' certificate files (mode 0600) into the site's "
                        "shared-temp-directory, else the current folder, and remove them at the end "
                        "(default: on for slurm/pbs/jobqueue-local, off for local)")
    g.add_argument("--wait-timeout", type=float, dest="wait_timeout", metavar="SECONDS",
                   help=f"seconds to wait for the first worker (and, at most {CONNECT_S:g} s of it, for a --scheduler "
                        f"to answer) before giving up (default {WAIT_EXTERNAL_S:g} s for --scheduler and batch jobs, "
                        f"{WAIT_LOCAL_S:g} s for a local cluster)")
    g.add_argument("--dry-run", action="store_true", dest="dry_run",
                   help="slurm/pbs/jobqueue-local: print the job script that would be submitted (with the site's "
                        "jobqueue.yaml applied) and exit; nothing is prepared or submitted (default: run)")


def print_job_script_if_dry_run(args: argparse.Namespace) -> bool:
    """``--dry-run``: print the job script of the options in ``args``; True if it did (the
    command then stops)."""
    if not getattr(args, "dry_run", False):
        return False
    print(job_script(ClusterSpec.from_args(args)))
    return True


class Executor:
    """A connection to workers (or none: inline) that binds the run's trial into a ``map_fn``.

    ``starting``: a ``concurrent.futures.Future`` of (client, cluster) being started in the
    background (``open_executor`` of a local cluster); its first use waits for it."""

    def __init__(self, client=None, cluster=None, spec: ClusterSpec | None = None, log: Callable = _stderr,
                 starting: Future | None = None):
        self._client, self._cluster, self.spec, self.log = client, cluster, spec or ClusterSpec(), log
        self._starting = starting

    def _started(self) -> None:
        """Wait for a background start (its error, e.g. a worker that cannot start, is raised
        here, at the executor's first use)."""
        if self._starting is not None:
            self._client, self._cluster = self._starting.result()  # a failed start raises at every use
            self._starting = None
            self.log(f"executor: {self.description}")  # what the line said while starting, now with the dashboard

    @property
    def client(self):
        self._started()
        return self._client

    @property
    def cluster(self):
        self._started()
        return self._cluster

    @property
    def starting(self) -> bool:
        """Whether a background start is still under way (nothing waits for it)."""
        return self._starting is not None and not self._starting.done()

    def close(self) -> None:
        """Close the client and the cluster started here (batch jobs cancelled). A background
        start is waited for first; if it failed, nothing was used and its error is left unsaid
        (the run's own outcome stands)."""
        if self._starting is not None:
            try:
                self._started()
            except BaseException:  # noqa: BLE001 - never used: the executor's first use would have raised it
                return
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            _close_cluster(self._cluster)

    @property
    def has_workers(self) -> bool:
        """Whether tasks run on workers (side by side), not inline one after another in this thread."""
        return self.client is not None

    @property
    def threads_here(self) -> bool:
        """Whether the workers are threads of this process (OpenSim's prepares then go to processes
        of their own: ``map_on_workers``)."""
        return self.spec.threaded() and self.cluster is not None

    @property
    def started_here(self) -> bool:
        """Whether this process started the workers (not a joined scheduler's)."""
        return self.cluster is not None

    @property
    def n_workers(self) -> int:
        return 1 if self.client is None else len(self.client.nthreads())

    @property
    def address(self) -> str:
        return "" if self.client is None else self.client.scheduler.address

    @property
    def description(self) -> str:
        if self.starting:
            return f"local cluster of {self.spec.workers or default_workers()} workers (starting while the trial loads)"
        if self.client is None:
            return "in-process (no dask)"
        if self.spec.cluster in JOBQUEUE_KINDS:
            kind = (f"{self.spec.cluster} cluster ({self.spec.jobs} jobs x {self.spec.cores} workers requested), "
                    f"scheduler {self.address}")
        else:
            kind = (f"local dask cluster ({'threads of this process' if self.spec.threaded() else 'worker processes'})"
                    if self.cluster is not None else f"cluster {self.address}")
        return f"{kind}, {self.n_workers} workers, dashboard {self.dashboard_link}"

    @property
    def dashboard_link(self) -> str:
        """The dashboard's address as it listens (dask's own link names the scheduler's host,
        which for a batch cluster is the login node's network address, not where it listens)."""
        server = getattr(getattr(self.cluster, "scheduler", None), "http_server", None)
        for sock in getattr(server, "_sockets", {}).values():  # tornado's listening sockets
            host, port = sock.getsockname()[:2]
            if host in ("0.0.0.0", "::"):  # every interface: this host's name reaches it
                host = socket.gethostname()
            return f"http://{f'[{host}]' if ':' in host else host}:{port}/status"
        return self.client.dashboard_link if self.client is not None else ""

    def wait_for_workers(self) -> None:
        """Return once a worker is connected; a RunError after ``spec.timeout`` seconds."""
        if self.client is None or self.n_workers:
            return
        timeout = self.spec.timeout
        self.log(f"waiting up to {timeout:g} s for a dask worker to join the scheduler at {self.address}")
        deadline = time.monotonic() + timeout
        while True:
            try:  # in slices, to notice batch jobs that ended without a worker ever joining
                self.client.wait_for_workers(1, timeout=max(min(JOB_POLL_S, deadline - time.monotonic()), 0.1))
                return
            except TimeoutError:
                pass
            ended = self._ended_jobs()
            if ended:
                raise RunError(ended)
            if time.monotonic() >= deadline:
                raise RunError(f"no dask worker joined the scheduler at {self.address} within {timeout:g} s "
                               "(--wait-timeout); start workers, or wait longer")

    def _ended_jobs(self) -> str | None:
        """Why no worker will come, if every SLURM job submitted here has ended (e.g. its script
        failed on the node); None while any is queued or running, and for other kinds."""
        ids = [job.job_id for job in getattr(self.cluster, "workers", {}).values() if getattr(job, "job_id", None)]
        if self.spec.cluster != "slurm" or not ids or shutil.which("squeue") is None:
            return None
        try:
            out = subprocess.run(["squeue", "-h", "-j", ",".join(ids), "-o", "%i"], capture_output=True, text=True,
                                 timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        # finished jobs leave squeue's list (an "Invalid job id" error once SLURM forgot them)
        if out.stdout.split() or (out.returncode != 0 and "invalid job id" not in out.stderr.lower()):
            return None
        log = Path(f"slurm-{ids[0]}.out")  # sbatch's default output file, in the folder it ran in
        said = [line for line in log.read_text(errors="replace").splitlines() if line.strip()] if log.exists() else []
        tail = f"; its output ends: {said[-1].strip()}" if said else ""
        return (f"the SLURM job(s) {', '.join(ids)} ended before a dask worker joined the scheduler at "
                f"{self.address}{tail}")

    def bind(self, trial, ref=None) -> Callable:
        """``map_fn(task, items)`` running ``task(item, trial)``; ``ref`` (a ``TrialRef``) lets a
        worker load the trial itself when the scattered copy is gone."""
        from .runner import inline_map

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
        from .runner import with_trial

        return self.client.map(with_trial, items, task=task, trial=self.trial_future, ref=self.ref, pure=False,
                               priority=_PRIORITY.get())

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


class WorkerThreads:
    """``size`` single-threaded workers of this process taking tasks from one queue: the highest
    submission priority first (``submission_priority``), then in the order submitted (dask's
    workers with user priorities, without its scheduler). A task is a ``concurrent.futures.Future``:
    its exception is raised by ``result()``; a task cancelled while queued never runs."""

    #: the stop entries go ahead of every task still queued
    STOP = -math.inf

    def __init__(self, size: int, name: str = "mcmc-coord-worker"):
        self.size = size
        self._queue: queue.PriorityQueue = queue.PriorityQueue()
        self._order = itertools.count()  # ties broken in submission order, never by comparing tasks
        self._lock = threading.Lock()
        self._closed = False
        # daemons: a task still running when the interpreter exits (an interrupt) does not hold it
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{k}", daemon=True) for k in range(size)]
        for thread in self._threads:
            thread.start()

    def submit(self, fn: Callable, *args, priority: int = 0) -> Future:
        future: Future = Future()
        with self._lock:
            if self._closed:
                raise RunError("the local worker threads are closed")
            self._queue.put(((-priority, next(self._order)), future, fn, args))
        return future

    @property
    def queued(self) -> int:
        """Tasks waiting for a worker (cancelled ones until a worker drops them)."""
        return self._queue.qsize()

    def _work(self) -> None:
        while True:
            _, future, fn, args = self._queue.get()
            if future is None:
                return
            if not future.set_running_or_notify_cancel():  # cancelled while queued
                continue
            try:
                future.set_result(fn(*args))
            except BaseException as exc:  # noqa: BLE001 - handed to whoever waits, as dask does
                future.set_exception(exc)
            future = fn = args = None  # no task's arguments (a trial, weights) kept alive by an idle thread

    def close(self) -> None:
        """Cancel the queued tasks, let the running ones finish, and stop the threads."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            while True:
                try:
                    _, future, _, _ = self._queue.get_nowait()
                except queue.Empty:
                    break
                future.cancel()
            for _ in self._threads:
                self._queue.put(((self.STOP, next(self._order)), None, None, None))
        for thread in self._threads:
            thread.join()


class ThreadMap:
    """``map_fn`` on ``WorkerThreads``: ``task(item, trial)``, the trial shared (no copy), results
    in completion order; the tasks not started yet are cancelled when the caller stops or a task
    raises (its exception reaches the caller)."""

    def __init__(self, workers: WorkerThreads, trial):
        self.workers, self.trial = workers, trial

    def __call__(self, task, items) -> Iterator:
        priority = _PRIORITY.get()  # the submitting thread's (a run of several side by side)
        futures = [self.workers.submit(task, item, self.trial, priority=priority) for item in items]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


class LocalThreads(Executor):
    """The local executor with the compiled kernel: ``WorkerThreads`` of this process, without
    dask (no scheduler, no dashboard); ``open_executor`` holds BLAS to one thread meanwhile."""

    has_workers = True
    threads_here = True
    started_here = True

    def __init__(self, spec: ClusterSpec, log: Callable = _stderr):
        super().__init__(spec=spec, log=log)
        self.workers = WorkerThreads(spec.workers or default_workers())

    @property
    def n_workers(self) -> int:
        return self.workers.size

    @property
    def address(self) -> str:
        return ""

    @property
    def description(self) -> str:
        return f"local worker threads (no dask scheduler), {self.n_workers} workers"

    @property
    def dashboard_link(self) -> str:
        return ""

    def wait_for_workers(self) -> None:
        return

    def close(self) -> None:
        self.workers.close()

    def bind(self, trial, ref=None) -> Callable:
        return ThreadMap(self.workers, trial)


def _import_jobqueue():
    try:
        import dask_jobqueue
        import dask_jobqueue.local
    except ImportError:
        raise RunError("--cluster slurm/pbs/jobqueue-local needs dask-jobqueue: pip install 'mcmc_coord[cluster]'") from None
    return dask_jobqueue


def _security(spec: ClusterSpec):
    """Temporary certificates for a cluster started here (``--tls``), or None."""
    if not spec.use_tls:
        return None
    try:
        from distributed.security import Security

        return Security.temporary()
    except ImportError:
        raise RunError("--tls needs the cryptography package: pip install 'mcmc_coord[cluster]' "
                       "(or --no-tls)") from None


def _site_value(config_name: str, key: str):
    """``jobqueue.<config_name>.<key>`` where the site's configuration sets it (None where the
    value is still the one dask-jobqueue ships): flags given override it, our defaults yield to it."""
    import dask
    import yaml

    import dask_jobqueue

    shipped = Path(dask_jobqueue.__file__).with_name("jobqueue.yaml")
    default = yaml.safe_load(shipped.read_text())["jobqueue"].get(config_name, {}).get(key)
    value = dask.config.get(f"jobqueue.{config_name}.{key}", None)
    return None if value == default else value


def jobqueue_options(spec: ClusterSpec, config_name: str) -> dict:
    """The dask-jobqueue keywords of ``spec``: flags given, else the site's jobqueue.yaml, else
    our defaults. Options left out here (account, queue, interface, local directory, job
    directives, ...) dask-jobqueue reads from the site's configuration itself."""
    cores = spec.cores or _site_value(config_name, "cores") or DEFAULT_CORES
    memory = spec.memory or _site_value(config_name, "memory") or f"{MEMORY_PER_CORE_GB * cores}GB"
    # the solver is single-threaded: one worker process per core, whatever `processes` a site sets
    options = dict(cores=cores, processes=cores, memory=memory, interface=spec.interface,
                   local_directory=spec.local_directory)
    worker_args = list(_site_value(config_name, "worker-extra-args") or [])
    scheduler = {"dashboard_address": f"{LOOPBACK}:0"}  # no authentication: loopback (reach it with ssh -L)
    scheduler.update(_site_value(config_name, "scheduler-options") or {})
    if config_name == "local":
        # a local mode: every socket on loopback (the nanny and the workers' HTTP servers too)
        scheduler.update(host=LOOPBACK, dashboard_address=f"{LOOPBACK}:0")
        options.update(interface="",  # not None: dask-jobqueue would take a site's interface instead
                       worker_extra_args=[*worker_args, "--host", LOOPBACK, "--dashboard-address", f"{LOOPBACK}:0"],
                       scheduler_options=scheduler)
        return options  # its jobs are a command line run without a shell: no prologue possible
    prologue = _site_value(config_name, "job-script-prologue") or _site_value(config_name, "env-extra") or []
    options.update(worker_extra_args=worker_args, scheduler_options=scheduler,
                   walltime=spec.walltime or _site_value(config_name, "walltime") or DEFAULT_WALLTIME,
                   account=spec.account, queue=spec.queue,
                   job_script_prologue=[*prologue, *JOB_PROLOGUE])  # the site's module loads first
    return options


def jobqueue_cluster(spec: ClusterSpec):
    """The dask-jobqueue cluster of ``spec``, its scheduler running in this process; no job is
    submitted yet (``_submit_jobs`` does that; ``cluster.job_script()`` shows a job)."""
    import warnings

    jq = _import_jobqueue()
    cls = {"slurm": jq.SLURMCluster, "pbs": jq.PBSCluster, "jobqueue-local": jq.local.LocalCluster}[spec.cluster]
    config_name = cls.job_cls.config_name
    options = jobqueue_options(spec, config_name)
    security = _security(spec)
    if security is not None:
        # the workers' certificate files (0600, removed when the cluster closes) go where the
        # jobs can read them: the site's shared-temp-directory, else the current folder
        options.update(security=security,
                       shared_temp_directory=_site_value(config_name, "shared-temp-directory") or os.getcwd())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # a site's deprecated keys (env-extra) still work
        return cls(**options)


def job_script(spec: ClusterSpec) -> str:
    """The job script ``spec`` would submit (``--dry-run``); nothing is submitted."""
    if spec.cluster not in JOBQUEUE_KINDS:
        raise RunError("--dry-run prints the job script of --cluster slurm/pbs/jobqueue-local")
    cluster = jobqueue_cluster(spec)
    try:
        return cluster.job_script()
    finally:
        _close_cluster(cluster)


def _local_cluster(spec: ClusterSpec):
    import dask
    from dask.distributed import LocalCluster

    if spec.threaded():
        return _thread_cluster(spec)
    with dask.config.set(WORKER_ENVIRONMENT):
        return LocalCluster(n_workers=spec.workers or default_workers(), threads_per_worker=1, processes=True,
                            host=LOOPBACK, dashboard_address=f"{LOOPBACK}:0", worker_dashboard_address=f"{LOOPBACK}:0",
                            silence_logs=40, local_directory=spec.local_directory, security=_security(spec),
                            preload=list(WORKER_PRELOAD))


def _thread_cluster(spec: ClusterSpec):
    """A ``LocalCluster`` of single-threaded workers in this process (no network: dask's in-process
    transport; the dashboards on loopback). ``open_executor`` gives BLAS one thread meanwhile."""
    from dask.distributed import LocalCluster

    return LocalCluster(n_workers=spec.workers or default_workers(), threads_per_worker=1, processes=False,
                        dashboard_address=f"{LOOPBACK}:0", worker_dashboard_address=f"{LOOPBACK}:0",
                        silence_logs=40, local_directory=spec.local_directory)


@contextlib.contextmanager
def _one_blas_thread(on: bool) -> Iterator[None]:
    """BLAS on one thread in the block (when ``on``), as dask's nanny gives worker processes
    (``OMP_NUM_THREADS=1``): a thread cluster's workers share this process's BLAS, so no
    oversubscribed cores, and the same bits as worker processes (a matmul's round-off changes
    with BLAS's thread count). Set from the caller's thread: threadpoolctl lets one thread
    control OpenBLAS, the first that sets it."""
    if not on:
        yield
        return
    # threadpoolctl limits the BLAS libraries loaded when it is called. The compiled kernel's
    # matmuls go to scipy's own OpenBLAS (numba calls it through scipy.linalg.cython_blas),
    # loaded only when the kernel first loads, after this: unlimited, it kept one spinning
    # thread per core in each worker thread and doubled a 10k run's wall (7.8 -> 14-19 s
    # without OPENBLAS_NUM_THREADS=1 in the environment). Load it first.
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _close_cluster(cluster) -> None:
    cluster.close()
    for key in ("key", "cert", "ca_file"):  # dask-jobqueue's copies of the workers' certificates
        handle = getattr(cluster, f"_job_{key}", None)
        if handle is not None:
            handle.close()  # a NamedTemporaryFile: closing removes it


# --- a scheduler given by address or file -------------------------------------------------------


def _read_scheduler_file(path: str, timeout: float) -> str:
    """The address in a ``dask scheduler --scheduler-file`` file, waiting ``timeout`` s for it."""
    file = Path(path).expanduser()
    deadline = time.monotonic() + timeout
    while not file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    try:
        address = json.loads(file.read_text())["address"]
    except FileNotFoundError:
        raise RunError(f"scheduler file {path} not found within {timeout:g} s; start `dask scheduler "
                       f"--scheduler-file {path}`, or give --scheduler ADDRESS") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise RunError(f"{path} is not a dask scheduler file (JSON with an 'address', as `dask scheduler "
                       "--scheduler-file` writes)") from None
    if not isinstance(address, str) or "://" not in address:
        raise RunError(f"{path}: the scheduler file's address {address!r} is not a dask address")
    return address


def scheduler_address(spec: ClusterSpec, timeout: float) -> str:
    """The address to join: ``--scheduler`` (an address, or a scheduler file given there) or
    ``--scheduler-file``."""
    if spec.scheduler_file:
        return _read_scheduler_file(spec.scheduler_file, timeout)
    text = spec.scheduler
    if "://" not in text and (text.endswith(".json") or os.path.isfile(text)):
        return _read_scheduler_file(text, timeout)
    return text


def _identify(address: str, timeout: float, connection_args: dict) -> dict:
    """The reply of whatever listens at ``address`` to dask's ``identity`` call, within
    ``timeout`` s whatever it does: dask's own connect waits forever for a handshake from a
    service that accepts and stays silent. Run in a thread with its own event loop (a caller
    may have one running, e.g. Jupyter); a thread still blocked at the deadline is abandoned."""
    from distributed.comm import connect

    async def identity():
        comm = await connect(address, timeout=timeout, **connection_args)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    result: dict = {}

    def target():
        try:
            result["reply"] = asyncio.run(asyncio.wait_for(identity(), timeout))
        except BaseException as exc:  # noqa: BLE001 - reported by the caller
            result["error"] = exc

    thread = threading.Thread(target=target, name="mcmc-coord-identify", daemon=True)
    thread.start()
    thread.join(timeout + 2)
    if "reply" in result:
        return result["reply"]
    raise result.get("error") or TimeoutError()


def _join(spec: ClusterSpec):
    """A client of the running scheduler of ``spec`` (address or file), or a one-line RunError
    within ``min(CONNECT_S, spec.timeout)`` seconds."""
    from dask.distributed import Client
    from distributed.comm.core import CommClosedError
    from distributed.security import Security

    timeout = min(CONNECT_S, spec.timeout)
    start = time.monotonic()
    address = scheduler_address(spec, timeout)
    security = Security()  # the user's dask configuration (distributed.comm.tls), as dask's own Client
    left = max(timeout - (time.monotonic() - start), 1.0)
    hint = "start it, or leave --scheduler out for a local cluster"
    try:
        reply = _identify(address, left, security.get_connection_args("client"))
    except TimeoutError:
        raise RunError(f"cannot reach the dask scheduler at {address!r} within {timeout:g} s (no dask reply); "
                       f"{hint}") from None
    except (OSError, CommClosedError) as exc:
        raise RunError(f"cannot reach the dask scheduler at {address!r} within {timeout:g} s ({exc}); {hint}") from None
    except Exception as exc:  # garbage decoded as dask frames: MemoryError, ValueError, msgpack errors, ...
        raise RunError(f"cannot reach the dask scheduler at {address!r} within {timeout:g} s: what answers there "
                       f"does not speak dask's protocol ({type(exc).__name__}); {hint}") from None
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise RunError(f"{address} is not a dask scheduler (it answers as {kind!r}); give the scheduler's address")
    left = max(timeout - (time.monotonic() - start), 1.0)
    try:
        return Client(address, timeout=f"{left}s", security=security)
    except (OSError, TimeoutError) as exc:
        raise RunError(f"cannot reach the dask scheduler at {address!r} within {timeout:g} s ({exc}); {hint}") from None


# --- starting a cluster here ---------------------------------------------------------------------


def _submission_error(exc: BaseException, submit: str) -> str:
    """sbatch/qsub's own words from dask-jobqueue's error (its stderr, else the whole message)."""
    text = str(exc)
    said = text.split("stderr:", 1)[1].strip() if "stderr:" in text else text.strip()
    return " ".join(said.split()) or type(exc).__name__


def _submit_jobs(cluster, spec: ClusterSpec) -> None:
    """Submit ``spec.jobs`` jobs and wait until the batch system accepted or refused them (the
    refusal is otherwise only logged in the background while the run waits for workers)."""
    submit = getattr(cluster.job_cls, "submit_command", None) or "the job launcher"

    async def submit_all():
        # what cluster.scale(jobs=N) does, but awaited: scale submits in a background task whose
        # error is only logged (a traceback) while the run waits for workers that never come
        while len(cluster.worker_spec) < spec.jobs:
            cluster.worker_spec.update(cluster.new_worker_spec())
        try:
            await cluster._correct_state()
        except BaseException:
            from distributed.core import Status

            for name, job in list(cluster.workers.items()):
                if getattr(job, "job_id", None) is None:  # refused: nothing to cancel (close() asserts
                    job.status = Status.failed            # that every job it made has ended)
                    del cluster.workers[name]
                    cluster.worker_spec.pop(name, None)
            raise

    try:
        cluster.sync(submit_all, callback_timeout=min(SUBMIT_S, spec.timeout))
    except TimeoutError:
        raise RunError(f"{submit} did not accept the {spec.jobs} jobs within {min(SUBMIT_S, spec.timeout):g} s") from None
    except Exception as exc:
        raise RunError(f"{submit} refused the job: {_submission_error(exc, submit)}") from None


def _start(spec: ClusterSpec):
    """(client, cluster) of a cluster started here."""
    from dask.distributed import Client

    if spec.cluster not in JOBQUEUE_KINDS:
        with _scheduler_configuration():
            cluster = _local_cluster(spec)
        return Client(cluster), cluster
    with _scheduler_configuration():
        cluster = jobqueue_cluster(spec)
    try:
        submit = getattr(cluster.job_cls, "submit_command", None)
        if submit and shutil.which(submit.split()[0]) is None:  # else the jobs fail in the background, unseen
            raise RunError(f"--cluster {spec.cluster} submits jobs with {submit}, which is not on PATH here; "
                           "run on the cluster's login node")
        _submit_jobs(cluster, spec)
        return Client(cluster), cluster
    except BaseException:
        _close_cluster(cluster)
        raise


def _connect(spec: ClusterSpec):
    """(client, cluster started here or None)."""
    if spec.scheduler or spec.scheduler_file:
        return _join(spec), None
    return _start(spec)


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
    with _one_blas_thread(spec.threaded()):
        if spec.plain_threads():  # up at once: nothing to start in the background
            executor = LocalThreads(spec, log)
        elif starts_in_background(spec):
            executor = Executor(spec=spec, log=log, starting=_in_background(_connect, spec))
        else:  # joined schedulers and batch jobs fail fast, before anything is prepared
            executor = Executor(*_connect(spec), spec, log)
        try:
            yield executor
        finally:
            executor.close()


def starts_in_background(spec: ClusterSpec) -> bool:
    """A local dask cluster starts while the caller goes on (a run loads its trial meanwhile): its
    worker processes take seconds to start and import, on cores the caller leaves idle (dask's
    threads: 0.7 s to import and start). Plain worker threads start at once."""
    return spec.cluster == "local" and not (spec.scheduler or spec.scheduler_file) and not spec.plain_threads()


def _in_background(fn: Callable, *args) -> Future:
    """``fn(*args)`` in a daemon thread, as a future, in a copy of the caller's context (e.g.
    ``several_runs``)."""
    future: Future = Future()
    context = contextvars.copy_context()

    def target():
        try:
            future.set_result(context.run(fn, *args))
        except BaseException as exc:  # noqa: BLE001 - handed to whoever waits
            future.set_exception(exc)

    threading.Thread(target=target, name="mcmc-coord-cluster-start", daemon=True).start()
    return future


# --- added by helper "cohort" (issue 24): a plain task on the workers, for prepares side by side --


def local_workers(executor: Executor) -> bool:
    """Whether the executor's workers are of this machine and this process started them
    (``--cluster local``: worker processes, or threads whose plain tasks ``map_on_workers`` runs in
    spawned processes): they run this Python environment, so they have what it has (OpenSim, the
    data). Workers of a batch system or of a joined scheduler need neither (docs/cluster.md)."""
    return executor.has_workers and executor.started_here and not executor.spec.external


def map_on_workers(executor: Executor, task: Callable, items) -> Iterator:
    """``task(item)`` for every item, yielded in the items' order: on the executor's workers, side
    by side (no trial bound: e.g. OpenSim prepares, one per worker process), or in this process one
    after another without a cluster. A local cluster of threads runs them in as many fresh
    processes instead (OpenSim is not made for threads). Tasks not finished when the caller stops
    are cancelled."""
    items = list(items)
    if not executor.has_workers:
        yield from map(task, items)
        return
    if executor.threads_here:
        yield from _in_processes(task, items, executor.n_workers)
        return
    executor.wait_for_workers()
    futures = executor.client.map(task, items, pure=False)
    try:
        for future in futures:
            yield future.result()
    finally:
        executor.client.cancel(futures)

def _in_processes(task: Callable, items: list, workers: int) -> Iterator:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawned, not forked: this process runs the cluster's threads
    with ProcessPoolExecutor(min(workers, len(items)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(task, item) for item in items]
        try:
            for future in futures:
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


def current_priority() -> int:
    """The priority tasks submitted here now get (``submission_priority``; default 0)."""
    return _PRIORITY.get()


@contextlib.contextmanager
def submission_priority(value: int) -> Iterator[None]:
    """Tasks this thread submits inside the block run before queued tasks of a lower ``value``
    (default 0): the bound map of ``WorkerThreads`` queues them so, a dask one gives it as dask's
    user priority. A context variable, like dask's annotations: the block holds for this thread
    only. Without it neither runs earlier submissions of several runs first."""
    token = _PRIORITY.set(value)
    try:
        yield
    finally:
        _PRIORITY.reset(token)

@contextlib.contextmanager
def several_runs() -> Iterator[None]:
    """Around ``open_executor`` when several runs share the cluster: its scheduler (one started
    here) assigns every task to a worker when it is submitted, and the workers run them in priority
    order (``submission_priority``). With dask's default queue, tasks it deems "root-ish" (a big
    group with few dependencies: the judgement flips as the runs' trials come and go) wait in the
    scheduler for a free worker slot while the others go straight to the workers and keep them
    full: a run whose chunks were queued starved until every later run was done (seen in the
    cohort bench). A scheduler joined by address keeps its own setting; ``WorkerThreads`` have one
    queue in priority order already (and nothing of dask is imported for them)."""
    token = _SEVERAL_RUNS.set(True)
    try:
        yield
    finally:
        _SEVERAL_RUNS.reset(token)


def _scheduler_configuration():
    """The dask configuration a scheduler started here gets (``several_runs``), as a context."""
    import dask
    import distributed  # noqa: F401  its defaults first: leaving the block restores the configuration as it found it

    if not _SEVERAL_RUNS.get():
        return contextlib.nullcontext()
    return dask.config.set({"distributed.scheduler.worker-saturation": "inf"})

# --- end of helper "cohort"'s addition ------------------------------------------------------------


if __name__ == "__main__":  # `python -m mcmc_coord.cluster prologue`: for workers/start-workers.sh
    if sys.argv[1:] != ["prologue"]:
        sys.exit("usage: python -m mcmc_coord.cluster prologue")
    print("\n".join(JOB_PROLOGUE))
