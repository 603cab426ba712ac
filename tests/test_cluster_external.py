"""A real cluster: scheduler, workers and the submitting CLI as separate processes in separate
working directories, workers that come late or die, dask-jobqueue clusters built in-process.

Every process listens on 127.0.0.1 only; every process a test starts is killed (its whole
process group) when the test ends.
"""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcmc_coord.errors import PreparedTrialError, RunError
from mcmc_coord.store import read_results

from conftest import CONFIGS
from mcmc_coord.workflows.run import run_settings

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(CONFIGS / "uhlrich2022_sub1.toml")
AGEING = str(CONFIGS / "uhlrich2022_sub1_simulated_ageing.toml")  # effects applied after prepare
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "PYTHON": sys.executable}


# --- processes --------------------------------------------------------------------------------


class Processes:
    """Subprocesses of one test, each in its own session (so a kill takes its children along),
    output in log files; all killed at the end."""

    def __init__(self, logs: Path):
        self.logs, self.procs = logs, []
        logs.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str], cwd: Path) -> subprocess.Popen:
        cwd.mkdir(parents=True, exist_ok=True)
        with open(self.logs / f"{name}.out", "w") as out, open(self.logs / f"{name}.err", "w") as err:
            proc = subprocess.Popen(args, cwd=cwd, env=ENV, stdout=out, stderr=err, start_new_session=True)
        proc.name = name
        self.procs.append(proc)
        return proc

    def err(self, proc) -> str:
        return (self.logs / f"{proc.name}.err").read_text()

    def out(self, proc) -> str:
        return (self.logs / f"{proc.name}.out").read_text()

    @staticmethod
    def kill(proc) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()

    def close(self) -> None:
        for proc in self.procs:
            self.kill(proc)


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path / "logs")
    yield p
    p.close()


def start_scheduler(procs: Processes, tmp: Path) -> str:
    """A ``dask scheduler`` on a free loopback port; its address, read from its scheduler file."""
    file = tmp / "scheduler.json"
    proc = procs.start("scheduler", [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                     "--port", "0", "--no-dashboard", "--scheduler-file", str(file)], tmp / "sched")
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        try:
            return json.loads(file.read_text())["address"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            time.sleep(0.05)
    raise AssertionError(f"the scheduler did not start: {procs.err(proc)}")


def start_worker(procs: Processes, name: str, address: str, cwd: Path) -> subprocess.Popen:
    """One ``dask worker`` (nanny + one single-threaded worker process) started in ``cwd`` by the
    site script ``workers/start-workers.sh``, as a user of ``--scheduler`` would start it."""
    return procs.start(name, ["sh", str(ROOT / "workers" / "start-workers.sh"), address, "1", "--host", "127.0.0.1",
                              "--no-dashboard", "--death-timeout", "60", "--local-directory", str(cwd / "scratch")],
                       cwd)


def start_cli(procs: Processes, name: str, args: list[str], cwd: Path) -> subprocess.Popen:
    return procs.start(name, [sys.executable, "-m", "mcmc_coord.cli", *args], cwd)


def wait_for(condition, timeout: float, what: str, alive=None) -> None:
    deadline = time.time() + timeout
    while not condition():
        if alive is not None and alive.poll() is not None:
            raise AssertionError(f"{alive.name} exited ({alive.returncode}) before {what}")
        if time.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def chunks_done(run: Path) -> int:
    try:
        return len(json.loads((run / "manifest.json").read_text())["chunks"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- results ----------------------------------------------------------------------------------


def sorted_results(run: Path):
    table = read_results(run).sort_by([("sample", "ascending"), ("frame", "ascending")])
    return table.drop_columns(["trial", "condition"])


def assert_same_results(run: Path, reference: Path, samples: int, frames: int) -> None:
    """Every sample exactly once, and bit for bit the reference run's numbers."""
    got, want = sorted_results(run), sorted_results(reference)
    assert got.num_rows == samples * frames
    assert len(set(zip(got["sample"].to_pylist(), got["frame"].to_pylist()))) == got.num_rows
    assert got.schema == want.schema
    for name in got.column_names:
        a, b = got[name].to_numpy(), want[name].to_numpy()
        if a.dtype == np.float32:
            a, b = a.view(np.uint32), b.view(np.uint32)
        assert np.array_equal(a, b), name


@pytest.fixture(scope="module")
def inline_run(tmp_path_factory, cache_dir):
    """inline_run(config, samples, chunk) -> the folder of that run without dask (made once)."""
    done = {}

    def get(config: str, samples: int, chunk: int) -> Path:
        key = (config, samples, chunk)
        if key not in done:
            out = tmp_path_factory.mktemp("inline") / "run"
            args = [sys.executable, "-m", "mcmc_coord.cli", "run", config, "--scheduler", "inline", "--samples",
                    str(samples), "--chunk-size", str(chunk), "--cache", str(cache_dir), "--out", str(out)]
            proc = subprocess.run(args, env=ENV, capture_output=True, text=True, timeout=600)
            assert proc.returncode == 0, proc.stderr
            done[key] = out
        return done[key]

    return get


def shared_cache_link(cwd: Path, cache_dir: Path) -> str:
    """A relative ``--cache`` for the client (a link in its cwd): the workers must get it absolute."""
    cwd.mkdir(parents=True, exist_ok=True)
    (cwd / "cache").symlink_to(cache_dir)
    return "cache"


def workers_never_imported_opensim(address: str) -> dict:
    from dask.distributed import Client

    with Client(address, timeout="10s") as client:
        return client.run(lambda: "opensim" in sys.modules)


def test_the_site_worker_script_joins_by_file_with_the_batch_jobs_environment(tmp_path, procs):
    """``workers/start-workers.sh`` joins a scheduler through its scheduler file and gives every
    worker process the batch jobs' prologue (``mcmc_coord.cluster.JOB_PROLOGUE``: the mmap
    threshold is set nowhere else here). Planted bugs: the script not reading the prologue, or
    passing a file as an address."""
    from dask.distributed import Client

    start_scheduler(procs, tmp_path)
    procs.start("worker", ["sh", str(ROOT / "workers" / "start-workers.sh"), str(tmp_path / "scheduler.json"), "2",
                           "--host", "127.0.0.1", "--no-dashboard", "--local-directory", str(tmp_path / "scratch")],
                tmp_path / "w")
    with Client(scheduler_file=str(tmp_path / "scheduler.json"), timeout="30s") as client:
        client.wait_for_workers(2, timeout=120)
        env = client.run(lambda: (os.environ.get("MALLOC_MMAP_THRESHOLD_"), os.environ.get("MKL_NUM_THREADS")))
        threads = {w["nthreads"] for w in client.scheduler_info()["workers"].values()}
    assert len(env) == 2 and set(env.values()) == {("16777216", "1")} and threads == {1}


# --- a: scheduler and workers started separately, in other directories ---------------------------


@pytest.mark.slow
def test_external_cluster_started_after_submission_in_other_directories(tmp_path, procs, uhlrich, cache_dir,
                                                                        inline_run):
    """Planted bugs it catches: relative run/cache paths sent to workers (parquet in the workers'
    cwd, then "no result chunks"); no wait for workers (no "waiting" line; d below fails too);
    a lost chunk or a duplicated one after the kill; a worker importing OpenSim."""
    samples, chunk = 800, 50
    address = start_scheduler(procs, tmp_path)
    client_cwd, cwd1, cwd2 = tmp_path / "client", tmp_path / "w1", tmp_path / "w2"
    cache = shared_cache_link(client_cwd, cache_dir)
    cli = start_cli(procs, "run", ["run", CONFIG, "--scheduler", address, "--out", "rel/run", "--samples",
                                   str(samples), "--chunk-size", str(chunk), "--cache", cache,
                                   "--wait-timeout", "120"], client_cwd)
    # submitted before any worker exists: it must wait, not fail
    wait_for(lambda: "waiting up to 120 s for a dask worker" in procs.err(cli), 120, "the waiting message", cli)
    w1 = start_worker(procs, "w1", address, cwd1)
    start_worker(procs, "w2", address, cwd2)
    run = client_cwd / "rel" / "run"
    total = samples // chunk
    wait_for(lambda: chunks_done(run) >= 2, 180, "two chunks", cli)
    Processes.kill(w1)  # SIGKILL: nanny and worker process, mid-run
    assert cli.poll() is None and chunks_done(run) < total, "the run finished before a worker could be killed"

    assert cli.wait(timeout=300) == 0, procs.err(cli)
    assert Path(procs.out(cli).strip()) == run.resolve()  # the folder report/export take
    assert_same_results(run, inline_run(CONFIG, samples, chunk), samples, uhlrich.n_frames)
    assert len(json.loads((run / "manifest.json").read_text())["chunks"]) == total
    for cwd in (cwd1, cwd2):
        assert not list(cwd.rglob("*.parquet")) and not (cwd / "rel").exists() and not (cwd / "cache").exists()
    assert not any(workers_never_imported_opensim(address).values())


# --- b: the scattered trial is lost; a late worker reads it from the shared cache ---------------


@pytest.mark.slow
def test_a_worker_joining_after_the_scatter_was_lost_reads_the_trial_from_the_cache(tmp_path, procs, uhlrich,
                                                                                     cache_dir, inline_run):
    """The only worker holding the scattered trial is killed after the first chunk; a new one
    joins. Planted bugs it catches: no cache fallback (the run dies with FutureCancelledError,
    "lost dependencies"); the cache folder sent relative; the worker not applying the run's
    effects (this config scales strengths after prepare: wrong name / numbers)."""
    samples, chunk = 600, 50
    address = start_scheduler(procs, tmp_path)
    client_cwd = tmp_path / "client"
    cache = shared_cache_link(client_cwd, cache_dir)
    w1 = start_worker(procs, "w1", address, tmp_path / "w1")
    cli = start_cli(procs, "run", ["run", AGEING, "--scheduler", address, "--out", "run", "--samples", str(samples),
                                   "--chunk-size", str(chunk), "--cache", cache], client_cwd)
    run = client_cwd / "run"
    wait_for(lambda: chunks_done(run) >= 1, 180, "the first chunk", cli)
    Processes.kill(w1)
    assert cli.poll() is None and chunks_done(run) < samples // chunk, "the run finished before the kill"
    start_worker(procs, "w2", address, tmp_path / "w2")

    assert cli.wait(timeout=300) == 0, procs.err(cli)
    assert "workers read it from /" in procs.err(cli)  # the absolute cache folder
    assert_same_results(run, inline_run(AGEING, samples, chunk), samples, uhlrich.n_frames)
    assert not list((tmp_path / "w2").rglob("*.parquet"))


@pytest.mark.slow
def test_without_a_cache_reference_a_lost_trial_is_scattered_again(tmp_path, uhlrich, inline_run):
    """No shared cache (no TrialRef): the only worker dies after the first chunk, its nanny starts
    a new one, and the trial is sent again. Planted bug: recovery only through the cache (a
    RunError / FutureCancelledError here)."""
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.run import make_sampler
    from mcmc_coord.runner import execute
    from mcmc_coord.samplers import expand_weights
    from mcmc_coord.cluster import ClusterSpec, open_executor

    samples, chunk = 400, 50
    cfg = load_config(CONFIG).with_run(samples=samples, chunk_size=chunk)
    sampler, sampled = make_sampler(cfg, uhlrich)  # the weights the CLI run draws
    weights = expand_weights(uhlrich.muscles, sampled, sampler.draw(samples))
    logs = []
    # the nanny's new worker must import numpy, scipy and this package again: on a loaded machine
    # that took longer than the 60 s default wait
    with open_executor(ClusterSpec(workers=1, wait_timeout=300, local_workers="processes"), log=logs.append) as ex:
        map_fn = ex.bind(uhlrich)

        def killing_map(task, items):
            for k, record in enumerate(map_fn(task, items)):
                if k == 0:
                    (pid,) = ex.client.run(os.getpid).values()
                    os.kill(pid, signal.SIGKILL)  # the worker process; its nanny starts another
                yield record

        execute(run_settings(cfg), uhlrich, weights, tmp_path / "run", condition="unconstrained", sampler_info={},
                map_fn=killing_map)
    assert any("sending it again" in m for m in logs), logs
    assert_same_results(tmp_path / "run", inline_run(CONFIG, samples, chunk), samples, uhlrich.n_frames)


@pytest.mark.slow
def test_trial_reference_loads_once_checks_its_key_and_applies_the_effects(uhlrich, cache_dir):
    """The worker-side loader on its own. Planted bugs: no cache-key check; effects not applied."""
    import dataclasses

    from mcmc_coord import runner
    from mcmc_coord.config import load_config
    from mcmc_coord.effects import apply_effects
    from mcmc_coord.workflows.prepare import prepare

    cfg = load_config(AGEING)
    base, folder = prepare(cfg, cache=cache_dir)
    want = apply_effects(base, cfg.effects)
    ref = runner.TrialRef(os.path.abspath(folder), base.meta["cache_key"], want.name, cfg.effects)
    got = runner.with_trial("item", lambda item, trial: trial, ref=ref)
    assert got is runner.loaded_trial(ref)  # read once per process
    assert got.name == want.name and np.array_equal(got.active_capacity, want.active_capacity)
    assert runner.with_trial("item", lambda item, trial: trial, trial=base, ref=ref) is base  # scatter first
    with pytest.raises(PreparedTrialError, match="another preparation"):
        dataclasses.replace(ref, cache_key="0" * 64).load()
    with pytest.raises(PreparedTrialError, match="loaded as"):
        dataclasses.replace(ref, effects=None).load()
    with pytest.raises(PreparedTrialError, match="same absolute path"):
        dataclasses.replace(ref, folder=str(Path(folder).parent / "elsewhere")).load()


# --- c: dask-jobqueue clusters built in this process ------------------------------------------


def test_slurm_and_pbs_job_scripts_carry_the_requested_resources(tmp_path, monkeypatch):
    """Planted bugs: threads instead of one process per core; the prologue dropped; an option
    not passed through (account, queue, walltime, memory, local directory); TLS not on by
    default (a tcp:// scheduler, no certificates for the workers)."""
    pytest.importorskip("dask_jobqueue")
    monkeypatch.chdir(tmp_path)  # the workers' certificate files are written here, then removed
    from mcmc_coord.cluster import ClusterSpec, _close_cluster, jobqueue_cluster

    common = dict(cores=4, memory="6GB", walltime="02:30:00", account="proj42", queue="short", interface="lo",
                  local_directory="/scratch/mc")
    expected = {
        "slurm": ["#SBATCH -A proj42", "#SBATCH -p short", "#SBATCH -t 02:30:00", "#SBATCH --cpus-per-task=4",
                  "#SBATCH --mem=6G"],
        "pbs": ["#PBS -A proj42", "#PBS -q short", "#PBS -l walltime=02:30:00", "#PBS -l select=1:ncpus=4:mem=5723MB"],
    }
    for kind, lines in expected.items():
        cluster = jobqueue_cluster(ClusterSpec(cluster=kind, **common))
        try:
            script = cluster.job_script()
            assert cluster.scheduler_address.startswith("tls://127.0.0.1:")  # interface lo, TLS by default
            assert "127.0.0.1" in cluster.dashboard_link
            assert {p.stat().st_mode & 0o777 for p in tmp_path.glob(".dask-jobqueue.worker.*")} == {0o600}
        finally:
            _close_cluster(cluster)
        assert not list(tmp_path.glob(".dask-jobqueue.worker.*"))  # removed with the cluster
        for line in lines:
            assert line in script, (kind, line, script)
        assert ("export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 "
                "MALLOC_MMAP_THRESHOLD_=16777216") in script
        worker = next(line for line in script.splitlines() if "distributed.cli.dask_worker" in line)
        assert worker.startswith(sys.executable)
        for part in ("--nthreads 1", "--nworkers 4", "--local-directory /scratch/mc", "--interface lo",
                     "--protocol tls://", f"--tls-key {tmp_path}/.dask-jobqueue.worker.key.", cluster.scheduler_address):
            assert part in worker, (kind, part, worker)


def test_cluster_options_parse_into_a_spec_and_conflicts_are_refused(monkeypatch):
    import argparse

    from mcmc_coord.cluster import WAIT_EXTERNAL_S, WAIT_LOCAL_S, ClusterSpec, add_cluster_arguments, open_executor

    p = argparse.ArgumentParser()
    add_cluster_arguments(p)
    spec = ClusterSpec.from_args(p.parse_args(["--cluster", "slurm", "--jobs", "4", "--cores", "16", "--memory",
                                               "60GB", "--walltime", "00:30:00", "--account", "a", "--queue", "q",
                                               "--interface", "ib0", "--local-directory", "/tmp/x"]))
    assert spec == ClusterSpec(cluster="slurm", jobs=4, cores=16, memory="60GB", walltime="00:30:00", account="a",
                               queue="q", interface="ib0", local_directory="/tmp/x")
    assert spec.timeout == WAIT_EXTERNAL_S and ClusterSpec().timeout == WAIT_LOCAL_S
    assert ClusterSpec(scheduler="tcp://127.0.0.1:1", wait_timeout=2).timeout == 2
    from mcmc_coord.cluster import jobqueue_options

    assert jobqueue_options(ClusterSpec(cluster="slurm", cores=3), "slurm")["memory"] == "6GB"  # 2 GB per core
    for action in p._action_groups[-1]._group_actions:
        assert "default" in action.help, action.dest  # every option states its default
    with pytest.raises(RunError, match="give one of them"):
        ClusterSpec(scheduler="tcp://127.0.0.1:1", cluster="pbs")
    if shutil.which("sbatch") is None:  # the jobs would fail in the background: say so at once
        with pytest.raises(RunError, match="sbatch, which is not on PATH"):
            with open_executor(ClusterSpec(cluster="slurm", interface="lo")):
                pass
    monkeypatch.setitem(sys.modules, "dask_jobqueue", None)  # not installed
    with pytest.raises(RunError, match=r"pip install 'mcmc_coord\[cluster\]'"):
        with open_executor(ClusterSpec(cluster="slurm")):
            pass


@pytest.mark.slow
def test_a_run_through_dask_jobqueue_local_jobs(tmp_path, procs, uhlrich, cache_dir, inline_run):
    """dask-jobqueue's machinery end to end (jobs are local processes): the cluster is made,
    scaled to 2 jobs, waited for, used and closed by the CLI. Planted bugs: scale/Client not
    wired (no workers: the wait times out); jobs not cancelled on exit (processes left over)."""
    samples, chunk = 200, 50
    cli = start_cli(procs, "run", ["run", CONFIG, "--cluster", "jobqueue-local", "--jobs", "2", "--cores", "1",
                                   "--memory", "2GB", "--wait-timeout", "120", "--out", "run",
                                   "--samples", str(samples), "--chunk-size", str(chunk), "--cache", str(cache_dir)],
                    tmp_path / "client")
    assert cli.wait(timeout=300) == 0, procs.err(cli)
    err = procs.err(cli)
    assert "executor: jobqueue-local cluster (2 jobs x 1 workers requested), scheduler tls://127.0.0.1:" in err
    assert_same_results(tmp_path / "client" / "run", inline_run(CONFIG, samples, chunk), samples, uhlrich.n_frames)
    address = err.split("scheduler tls://")[1].split(",")[0]
    time.sleep(1)
    leftovers = subprocess.run(["pgrep", "-f", address], capture_output=True, text=True).stdout.split()
    assert not leftovers, f"job processes left running: {leftovers}"


# --- d: failing fast, with one line --------------------------------------------------------------


@pytest.mark.slow
def test_an_unreachable_scheduler_or_one_without_workers_fails_fast_with_one_line(tmp_path, procs, cache_dir,
                                                                                 uhlrich):
    """Planted bugs: the connection timeout ignoring --wait-timeout (15 s instead of 2); no wait
    before scattering (dask's TimeoutError traceback, exit 1)."""
    base = ["run", CONFIG, "--samples", "20", "--chunk-size", "10", "--cache", str(cache_dir), "--out", "run",
            "--wait-timeout", "2"]
    t0 = time.time()
    cli = start_cli(procs, "closed", [*base, "--scheduler", f"tcp://127.0.0.1:{closed_port()}"], tmp_path / "c1")
    assert cli.wait(timeout=60) == 2
    lines = procs.err(cli).strip().splitlines()
    assert len(lines) == 1 and "cannot reach the dask scheduler" in lines[0] and "within 2 s" in lines[0], lines
    assert time.time() - t0 < 12
    assert not (tmp_path / "c1" / "run").exists()

    address = start_scheduler(procs, tmp_path)
    cli = start_cli(procs, "idle", [*base, "--scheduler", address], tmp_path / "c2")
    assert cli.wait(timeout=120) == 2
    err = procs.err(cli)
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last == (f"mcmc-coord run: error: no dask worker joined the scheduler at {address} within 2 s "
                    "(--wait-timeout); start workers, or wait longer")
