"""Local worker threads (``--local-workers``; the default with the numba kernel), plain
(``WorkerThreads``, no dask) or under dask's thread cluster: the same bits as worker processes and
as inline, BLAS on one thread while they run, OpenSim prepares kept out of their threads, the
choice itself, and the plain pool's contract (priorities, cancelling, errors, no dask imported)."""
import os
import threading

import numpy as np
import pytest

from mcmc_coord.cluster import ClusterSpec, map_on_workers, open_executor
from mcmc_coord.config import config_from_dict
from mcmc_coord.errors import RunError
from mcmc_coord.runner import execute, inline_map
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.store import read_results
from mcmc_coord.workflows.run import run_settings

from synthetic import synthetic_trial

RAW = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                      "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                      "external_loads": "x.xml"},
       "run": {"chunk_size": 8}}


def test_the_workers_are_threads_with_the_numba_kernel_and_processes_with_numpy(monkeypatch):
    """"auto" follows the kernel (numba runs without the GIL, numpy's small calls hold it);
    "threads"/"processes" are kept; joined, inline, batch and TLS clusters are never threads.
    Planted bugs: "auto" threads whatever the kernel; threads with --tls."""
    pytest.importorskip("numba")
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numba")
    assert ClusterSpec().threaded() and ClusterSpec(local_workers="threads").threaded()
    assert ClusterSpec().plain_threads() and ClusterSpec(local_workers="dask-threads").threaded()
    assert not ClusterSpec(local_workers="dask-threads").plain_threads()
    assert not ClusterSpec(local_workers="processes").threaded()
    for spec in (ClusterSpec(scheduler="inline"), ClusterSpec(scheduler="tcp://127.0.0.1:1"),
                 ClusterSpec(cluster="jobqueue-local"), ClusterSpec(tls=True)):
        assert not spec.threaded(), spec
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")
    assert not ClusterSpec().threaded() and ClusterSpec(local_workers="threads").threaded()
    monkeypatch.setenv("MCMC_COORD_KERNEL", "fortran")  # the run stops on it at warm-up, not here
    assert not ClusterSpec().threaded()
    with pytest.raises(RunError, match="--local-workers"):
        ClusterSpec(local_workers="fibres")
    for kind in ("threads", "dask-threads"):
        with pytest.raises(RunError, match="--tls"):
            ClusterSpec(local_workers=kind, tls=True)


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")


@pytest.mark.parametrize("kind", ["threads", "dask-threads"])
def test_blas_runs_on_one_thread_while_a_thread_cluster_runs(kind):
    """Worker processes get one BLAS thread from dask's nanny; threads of this process share its
    BLAS, so the cluster sets one thread for its life (the cores are the workers', and a
    matmul's round-off depends on BLAS's threads) and gives the original back on closing.
    Planted bugs: no limit (``_one_blas_thread`` yielding at once); the limit not restored."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=2, user_api="blas"):  # as a 2-core machine starts (OpenBLAS: one per core)
        with open_executor(ClusterSpec(workers=2, local_workers=kind), log=lambda msg: None) as ex:
            inside = ex.bind(synthetic_trial())(lambda item, trial: _blas_threads(), range(4))
            assert list(inside) == [1] * 4
        assert _blas_threads() == 2


_KERNEL_BLAS = """
import json, sys
sys.path.insert(0, {tests!r})
from threadpoolctl import threadpool_info
from mcmc_coord.cluster import ClusterSpec, open_executor
from synthetic import synthetic_trial
early = "scipy.linalg" in sys.modules


def task(item, trial):
    from mcmc_coord.solve.kernels import warm_up
    warm_up()  # loads the compiled kernel, and with it scipy's OpenBLAS
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


with open_executor(ClusterSpec(workers=2, local_workers="threads"), log=lambda msg: None) as ex:
    inside = list(ex.bind(synthetic_trial())(task, range(2)))
print(json.dumps({{"early": early, "inside": inside}}))
"""


def test_the_compiled_kernels_blas_is_held_to_one_thread_as_well(tmp_path):
    """In a fresh process (as ``mcmc-coord run``), with no BLAS thread variable set: the compiled
    kernel calls scipy's own OpenBLAS, which loads with the kernel, after the cluster's limit was
    set; it must be held to one thread too (unlimited, its threads spun beside the workers and
    doubled a 10k run's wall, and changed the run's bits). Planted bug: ``_one_blas_thread`` not
    loading scipy.linalg before limiting (scipy's library then reports 2 threads)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("numba")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: BLAS runs one thread anyway, the limit cannot show")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["MCMC_COORD_KERNEL"] = "numba"
    tests = str(Path(__file__).parent)
    out = subprocess.run([sys.executable, "-c", _KERNEL_BLAS.format(tests=tests)], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert not got["early"], "scipy.linalg is imported before the cluster opens: this test no longer tests the order"
    assert got["inside"] == [[1, 1], [1, 1]], got


def _weights(trial, n):
    sampled = leg_muscles(trial.muscles, "l")
    return expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=3).draw(n))


def _run(out, map_fn, trial, n=40, cfg=None):
    cfg = cfg or config_from_dict(RAW, "synthetic")
    execute(run_settings(cfg), trial, _weights(trial, n), out,
            condition="unconstrained", sampler_info={"name": "iid"}, map_fn=map_fn)
    return read_results(out).sort_by("sample")


def _assert_same_bits(a, b):
    assert a.column_names == b.column_names
    for name in a.column_names:
        x, y = a[name].to_numpy(zero_copy_only=False), b[name].to_numpy(zero_copy_only=False)
        same = x.tobytes() == y.tobytes() if x.dtype.kind in "biuf" else np.array_equal(x, y)
        assert same, name


@pytest.mark.parametrize("kind", ["threads", "dask-threads", "processes"])
def test_a_local_cluster_gives_the_bits_of_inline(tmp_path, kind):
    """Chunks solved on plain worker threads, on dask's threads (no pickling of the trial or the
    results) and on worker processes are stored bit for bit as inline. Planted bug: a chunk task
    scaling the trial's ``id_moments`` in place (each executor then sees other chunks' writes in
    its own order)."""
    from mcmc_coord.cluster import LocalThreads

    trial = synthetic_trial()
    inline = _run(tmp_path / "inline", inline_map(trial), trial)
    with open_executor(ClusterSpec(workers=2, local_workers=kind), log=lambda msg: None) as ex:
        assert ex.spec.threaded() == (kind != "processes")
        assert isinstance(ex, LocalThreads) == (kind == "threads") and ex.has_workers
        _assert_same_bits(_run(tmp_path / kind, ex.bind(trial), trial), inline)


def _pid(item):
    return item, os.getpid()


@pytest.mark.parametrize("kind", ["threads", "dask-threads"])
def test_plain_tasks_of_a_thread_cluster_run_in_processes_of_their_own(kind):
    """``map_on_workers`` (the cohort's OpenSim prepares, one per worker) runs a thread cluster's
    tasks in as many spawned processes, not in this process's threads (OpenSim is not made for
    threads), in the items' order; ``prepare_all`` sends its prepares there (``local_workers``).
    Planted bugs: the tasks submitted to the thread cluster; plain threads not counted as local
    workers (``LocalThreads.started_here`` False: the prepares then run here one after another)."""
    from mcmc_coord.cluster import local_workers

    with open_executor(ClusterSpec(workers=2, local_workers=kind), log=lambda msg: None) as ex:
        assert local_workers(ex) and ex.has_workers and ex.threads_here
        out = list(map_on_workers(ex, _pid, range(3)))
    assert [item for item, _ in out] == [0, 1, 2]
    assert os.getpid() not in {pid for _, pid in out} and len({pid for _, pid in out}) <= 2


@pytest.mark.slow
def test_a_thread_cluster_run_matches_worker_processes_on_the_real_trial(tmp_path, uhlrich):
    """The Uhlrich window (80 muscles: matrices large enough for BLAS to thread) on plain worker
    threads, dask's threads and worker processes, 1,000 samples: every stored column bit for bit. Planted bug: no BLAS limit in
    ``open_executor`` (``so_moment_residual`` differs when BLAS runs on two threads)."""
    from threadpoolctl import threadpool_limits

    from mcmc_coord.config import load_config

    from conftest import CONFIGS

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml").with_run(chunk_size=500)
    with threadpool_limits(limits=2, user_api="blas"):
        runs = {}
        for kind in ("threads", "dask-threads", "processes"):
            with open_executor(ClusterSpec(workers=2, local_workers=kind), log=lambda msg: None) as ex:
                runs[kind] = _run(tmp_path / kind, ex.bind(uhlrich), uhlrich, n=1000, cfg=cfg)
    _assert_same_bits(runs["threads"], runs["processes"])
    _assert_same_bits(runs["dask-threads"], runs["processes"])


# --- the plain worker threads' contract (the map_fn dask's gives: DaskMap) -----------------------


class _Gate:
    """Tasks for one worker: "block" holds it until ``release``; every task's item is recorded as it runs."""

    def __init__(self):
        self.started, self.released, self.ran = threading.Event(), threading.Event(), []

    def task(self, item, trial):
        if item == "block":
            self.started.set()
            assert self.released.wait(10)
        self.ran.append(item)
        if item == "bad":
            raise ValueError("a task's own error")
        return item


def _until(condition, timeout=10.0):
    import time

    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def _consume(map_fn, task, items, priority, into):
    from mcmc_coord.cluster import submission_priority

    def target():
        with submission_priority(priority):
            into.extend(map_fn(task, items))

    thread = threading.Thread(target=target)
    thread.start()
    return thread


def test_worker_threads_run_higher_priority_submissions_first():
    """One worker busy; a map at priority 1 then one at priority 2, each submitted from a thread of
    its own (as ``side_by_side``'s runs do): the higher one's queued tasks run first, each map's in
    its order. Planted bug: the queue in submission order (a plain FIFO, as ``ThreadPoolExecutor``)."""
    from mcmc_coord.cluster import LocalThreads

    gate = _Gate()
    with open_executor(ClusterSpec(workers=1, local_workers="threads"), log=lambda msg: None) as ex:
        assert isinstance(ex, LocalThreads) and ex.n_workers == 1
        map_fn = ex.bind(synthetic_trial())
        out = {"block": [], "low": [], "high": []}
        threads = [_consume(map_fn, gate.task, ["block"], 0, out["block"])]
        _until(gate.started.is_set)
        threads.append(_consume(map_fn, gate.task, ["low0", "low1"], 1, out["low"]))
        _until(lambda: ex.workers.queued == 2)
        threads.append(_consume(map_fn, gate.task, ["high0", "high1"], 2, out["high"]))
        _until(lambda: ex.workers.queued == 4)
        gate.released.set()
        for thread in threads:
            thread.join(10)
    assert gate.ran == ["block", "high0", "high1", "low0", "low1"]
    assert out == {"block": ["block"], "low": ["low0", "low1"], "high": ["high0", "high1"]}


def test_an_abandoned_map_cancels_its_queued_tasks():
    """The caller stops after the first result (an error of its own, a run interrupted): the tasks
    still queued never run, and the workers take the next map's at once. Planted bug: no cancel in
    ``ThreadMap``'s ``finally`` (the queued tasks then run before the next map's)."""
    gate = _Gate()
    with open_executor(ClusterSpec(workers=1, local_workers="threads"), log=lambda msg: None) as ex:
        map_fn = ex.bind(synthetic_trial())
        results = map_fn(gate.task, ["fast", "block", "a", "b"])
        assert next(results) == "fast"
        gate.started.wait(10)
        results.close()  # abandoned while "block" runs: "a", "b" are queued behind it
        gate.released.set()
        assert list(map_fn(gate.task, ["next"])) == ["next"]
        assert ex.workers.queued == 0
    assert gate.ran == ["fast", "block", "next"]


def test_a_tasks_error_reaches_the_caller_and_stops_the_rest():
    """A task's exception is raised by the map, as the task raised it (its type and words, as dask
    hands it over), and the tasks queued behind it are cancelled. Planted bugs: the exception
    swallowed in the worker thread (the task's result None); the queue not cancelled on an error."""
    gate = _Gate()
    with open_executor(ClusterSpec(workers=1, local_workers="threads"), log=lambda msg: None) as ex:
        map_fn = ex.bind(synthetic_trial())
        with pytest.raises(ValueError, match="a task's own error"):
            list(map_fn(gate.task, ["bad", "block", "a", "b"]))  # raised while "block" runs
        gate.released.set()
        assert list(map_fn(gate.task, ["next"])) == ["next"]
    assert gate.ran == ["bad", "block", "next"]


_NO_DASK = """
import json, sys
sys.path.insert(0, {tests!r})
import numpy as np
from mcmc_coord.cluster import ClusterSpec, open_executor
from synthetic import synthetic_trial

with open_executor(ClusterSpec(workers=2, local_workers={kind!r}), log=lambda msg: None) as ex:
    trial = synthetic_trial()
    out = sorted(ex.bind(trial)(lambda item, trial: item * trial.n_frames, range(4)))
    description = ex.description
print(json.dumps({{"out": out, "distributed": "distributed" in sys.modules, "description": description}}))
"""


@pytest.mark.parametrize("kind", ["threads", "dask-threads"])
def test_a_run_on_plain_worker_threads_never_imports_dask_distributed(tmp_path, kind):
    """In a fresh process (as ``mcmc-coord run``): worker threads run the tasks without importing
    dask.distributed (0.7 s to import and start, and a scheduler loop taking the GIL); dask's thread
    cluster, asked for, does. Planted bug: ``open_executor`` starting dask's thread cluster for
    plain threads (``plain_threads`` ignored)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    tests = str(Path(__file__).parent)
    out = subprocess.run([sys.executable, "-c", _NO_DASK.format(tests=tests, kind=kind)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    n = synthetic_trial().n_frames
    assert got["out"] == [k * n for k in range(4)]
    assert got["distributed"] == (kind == "dask-threads"), got
    if kind == "threads":
        assert got["description"] == "local worker threads (no dask scheduler), 2 workers"
