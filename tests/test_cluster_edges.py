"""The cluster's edges, without OpenSim: what listens where, services that are not dask, scheduler
files, a batch system that refuses the jobs, a site's jobqueue.yaml and --dry-run.

Every process a test starts is killed when the test ends; every server listens on 127.0.0.1.
"""
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from mcmc_coord.errors import RunError

from conftest import CONFIGS
from synthetic import synthetic_trial

CONFIG = str(CONFIGS / "uhlrich2022_sub1.toml")
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def cli(args, cwd, env=None, timeout=120):
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "mcmc_coord.cli", *args], cwd=cwd, env=env or ENV,
                          capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t0


# --- services that are not dask ------------------------------------------------------------------


class FakeService:
    """A TCP server on loopback that is not dask: it stays silent, greets like SSH, answers like
    a web server, or hangs up."""

    def __init__(self, mode: str):
        self.mode, self.conns = mode, []
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.mode == "ssh":
                conn.sendall(b"SSH-2.0-OpenSSH_9.2p1 Debian-2\r\n")
            elif self.mode == "http":
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            elif self.mode == "hangup":
                conn.close()

    def close(self):
        self.sock.close()
        for conn in self.conns:
            conn.close()


@pytest.fixture
def service(request):
    made = []

    def make(mode):
        made.append(FakeService(mode))
        return made[-1]

    yield make
    for s in made:
        s.close()


def test_a_silent_tcp_service_as_scheduler_fails_within_15_s_with_one_line(tmp_path, service):
    """Issue 21 row 11: a service that accepts and never answers hung the run for good (dask's
    handshake waits forever), also with --wait-timeout 20. Planted bug: connecting with dask's
    Client directly (no bounded identity call): the command is killed at 60 s."""
    silent = service("silent")
    proc, seconds = cli(["run", CONFIG, "--scheduler", silent.address, "--wait-timeout", "20", "--samples", "10",
                         "--out", "run"], tmp_path, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"mcmc-coord run: error: cannot reach the dask scheduler at '{silent.address}' "
                               "within 8 s (no dask reply)"), lines
    assert seconds < 15, seconds
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("mode", ["ssh", "http", "hangup"])
def test_services_that_answer_but_are_not_dask_are_refused_in_one_line(service, mode):
    """Planted bug: the garbage decoded as dask frames escaping as MemoryError (an 'EiB'
    allocation) or CommClosedError instead of a RunError."""
    from mcmc_coord.cluster import ClusterSpec, open_executor

    other = service(mode)
    t0 = time.monotonic()
    with pytest.raises(RunError, match=r"cannot reach the dask scheduler at .* within 3 s") as err:
        with open_executor(ClusterSpec(scheduler=other.address, wait_timeout=3)):
            pass
    assert time.monotonic() - t0 < 3 + 2.5
    assert "\n" not in str(err.value)


# --- scheduler files -----------------------------------------------------------------------------


@pytest.fixture
def scheduler(tmp_path):
    """A ``dask scheduler --scheduler-file`` on loopback: (address, file); killed at the end."""
    file = tmp_path / "scheduler.json"
    proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                             "0", "--no-dashboard", "--scheduler-file", str(file)], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                yield json.loads(file.read_text())["address"], file
                break
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                time.sleep(0.05)
        else:
            raise AssertionError("the scheduler did not start")
    finally:
        os.killpg(proc.pid, 9)
        proc.wait()


def test_scheduler_file_by_either_option_joins_that_scheduler(scheduler, tmp_path):
    """Issue 23: --scheduler given the file crashed with a traceback, and there was no
    --scheduler-file. Planted bugs: the file's path used as an address; a file written after the
    command started not waited for."""
    from mcmc_coord.cluster import ClusterSpec, open_executor

    address, file = scheduler
    for spec in (ClusterSpec(scheduler=str(file)), ClusterSpec(scheduler_file=str(file))):
        with open_executor(spec) as ex:
            assert ex.address == address
    late = tmp_path / "late.json"
    threading.Timer(1.0, lambda: late.write_text(file.read_text())).start()
    with open_executor(ClusterSpec(scheduler_file=str(late))) as ex:
        assert ex.address == address


def test_bad_scheduler_files_are_one_line_errors(tmp_path):
    """Planted bug: json/KeyError tracebacks (exit 1) from a file that is not a scheduler file."""
    (tmp_path / "garbage.json").write_text("not json")
    (tmp_path / "other.json").write_text('{"type": "Scheduler"}')
    cases = {("--scheduler", "garbage.json"): "garbage.json is not a dask scheduler file",
             ("--scheduler-file", "other.json"): "other.json is not a dask scheduler file",
             ("--scheduler-file", "missing.json"): "scheduler file missing.json not found within 1 s"}
    for (option, name), message in cases.items():
        proc, _ = cli(["run", CONFIG, option, name, "--wait-timeout", "1", "--samples", "10", "--out", "run"],
                      tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"mcmc-coord run: error: {message}"), lines
        assert "Traceback" not in proc.stderr and not (tmp_path / "run").exists()


def test_conflicting_cluster_options_are_refused():
    """Planted bug: --interface taken by a local mode (it must stay on 127.0.0.1)."""
    from mcmc_coord.cluster import ClusterSpec

    for kw, match in [(dict(cluster="jobqueue-local", interface="eth0"), "listens on 127.0.0.1 only"),
                      (dict(interface="eth0"), "listens on 127.0.0.1 only"),
                      (dict(scheduler="tcp://127.0.0.1:1", scheduler_file="s.json"), "give one of them"),
                      (dict(scheduler_file="s.json", cluster="slurm"), "give one of them"),
                      (dict(scheduler="tcp://127.0.0.1:1", tls=True), "distributed.comm.tls")]:
        with pytest.raises(RunError, match=match):
            ClusterSpec(**kw)
    assert ClusterSpec(cluster="slurm").use_tls and ClusterSpec(cluster="jobqueue-local").use_tls
    assert not ClusterSpec().use_tls and not ClusterSpec(cluster="pbs", tls=False).use_tls



def test_zero_workers_are_refused_by_the_python_api_too():
    """``ClusterSpec(workers=0)`` (the API's way, which no CLI check sees) is a one-line
    ``ConfigError``, and so are 0 cores; None keeps its default. Planted bug: the positivity
    check's ``self.workers or 1`` taking 0 for the default (the cluster then started the
    default worker count)."""
    from mcmc_coord.errors import ConfigError
    from mcmc_coord.cluster import ClusterSpec

    for kw in (dict(workers=0), dict(workers=-1), dict(cores=0, cluster="slurm"), dict(workers=True)):
        with pytest.raises(ConfigError, match="must be a whole number of at least 1") as err:
            ClusterSpec(**kw)
        assert "\n" not in str(err.value)
    assert ClusterSpec(workers=1).workers == 1 and ClusterSpec().workers is None

# --- local modes listen on loopback only ---------------------------------------------------------


def listening(pids) -> set[tuple[int, str, int]]:
    out = set()
    for pid in pids:
        try:
            for conn in psutil.Process(pid).net_connections(kind="inet"):
                if conn.status == psutil.CONN_LISTEN:
                    out.add((pid, conn.laddr.ip, conn.laddr.port))
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.mark.parametrize("kind", ["local", "local-dask-threads", "local-processes", "local-tls", "jobqueue-local"])
def test_every_socket_of_a_local_mode_listens_on_loopback_only(kind, tmp_path, monkeypatch):
    """Issue 21 row 12: jobqueue-local's scheduler listened on 0.0.0.0 and [::], its workers on
    0.0.0.0 and the nanny on the external address. The sockets of this process and all its
    children are listed while tasks run. Planted bugs: no host for jobqueue-local's scheduler or
    workers; the workers' HTTP server on dask's default ':0'; the dashboard link not the address
    the dashboard listens on; plain worker threads (``local``) opening a socket."""
    pytest.importorskip("dask_jobqueue")
    from mcmc_coord.cluster import ClusterSpec, open_executor

    monkeypatch.chdir(tmp_path)
    spec = {"local": ClusterSpec(workers=2, local_workers="threads"),
            "local-dask-threads": ClusterSpec(workers=2, local_workers="dask-threads"),
            "local-processes": ClusterSpec(workers=2, local_workers="processes"),
            "local-tls": ClusterSpec(workers=1, tls=True),
            "jobqueue-local": ClusterSpec(cluster="jobqueue-local", jobs=1, cores=2, memory="2GB",
                                          wait_timeout=60)}[kind]
    trial = synthetic_trial()

    def slow_square(x, trial):  # a local function: pickled by value (jobqueue-local's workers lack tests/)
        time.sleep(0.3)
        return x * x, trial.n_frames

    before = listening([os.getpid()])
    with open_executor(spec, log=lambda msg: None) as ex:
        map_fn = ex.bind(trial)
        seen, results = set(), []
        for result in map_fn(slow_square, range(6)):
            me = psutil.Process()
            seen |= listening([me.pid, *(c.pid for c in me.children(recursive=True))])
            results.append(result)
        assert sorted(results) == [(x * x, trial.n_frames) for x in range(6)]
        if kind == "local":  # plain worker threads: no scheduler, no dashboard, nothing listens
            assert seen <= before and ex.dashboard_link == "" and ex.address == "", seen
            return
        pids = {pid for pid, _, _ in seen}
        threads = kind == "local-dask-threads"  # the workers are threads of this process: no network but the dashboard's
        assert len(pids) >= 2 or threads, seen  # this process (scheduler, dashboard) and the workers
        assert {ip for _, ip, _ in seen} == {"127.0.0.1"}, seen
        link = ex.dashboard_link
        assert link.startswith("http://127.0.0.1:")
        assert int(link.split(":")[2].split("/")[0]) in {port for pid, _, port in seen if pid == os.getpid()}
        assert ex.address.startswith("inproc://" if threads else "tls://" if spec.use_tls else "tcp://")
    assert not list(tmp_path.glob(".dask-jobqueue.worker.*"))


def test_the_dashboard_link_is_where_the_dashboard_listens_not_the_scheduler_interface(monkeypatch, tmp_path):
    """Issue 23: with --interface the link named the interface's address, while the dashboard
    listens on 127.0.0.1. Planted bug: dask's dashboard_link printed."""
    pytest.importorskip("dask_jobqueue")
    from mcmc_coord.cluster import ClusterSpec, Executor, _close_cluster, jobqueue_cluster

    external = next(((name, a.address) for name, addrs in psutil.net_if_addrs().items() for a in addrs
                     if a.family == socket.AF_INET and not a.address.startswith("127.")), None)
    if external is None:
        pytest.skip("no network interface besides loopback here")
    monkeypatch.chdir(tmp_path)
    cluster = jobqueue_cluster(ClusterSpec(cluster="slurm", interface=external[0], tls=False))
    try:
        assert external[1] in cluster.scheduler_address and external[1] in cluster.dashboard_link  # dask's guess
        link = Executor(cluster=cluster).dashboard_link
        port = int(link.split(":")[2].split("/")[0])
        assert link.startswith("http://127.0.0.1:")
        assert ("127.0.0.1", port) in {(c.laddr.ip, c.laddr.port) for c in psutil.Process().net_connections("inet")
                                       if c.status == psutil.CONN_LISTEN}
    finally:
        _close_cluster(cluster)


# --- a batch system that refuses the jobs --------------------------------------------------------


def fake_sbatch(folder: Path) -> dict:
    """An environment whose sbatch refuses every job as SLURM does for an unknown partition."""
    folder.mkdir()
    sbatch = folder / "sbatch"
    sbatch.write_text("#!/bin/sh\necho 'sbatch: error: invalid partition specified: compute' >&2\n"
                      "echo 'sbatch: error: Batch job submission failed: Invalid partition name specified' >&2\n"
                      "exit 1\n")
    sbatch.chmod(0o755)
    return {**ENV, "PATH": f"{folder}:{ENV['PATH']}"}


def test_an_sbatch_rejection_is_an_error_within_seconds_with_its_own_words(tmp_path):
    """Issue 23: a refused submission cost the whole 300 s wait, then 'no worker joined'.
    Planted bug: cluster.scale() without waiting for the submission (the refusal is logged as a
    traceback in the background; the test's 60 s limit kills the command)."""
    env = fake_sbatch(tmp_path / "bin")
    proc, seconds = cli(["run", CONFIG, "--cluster", "slurm", "--queue", "compute", "--jobs", "2", "--samples", "10",
                         "--out", "run"], tmp_path, env=env, timeout=60)
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last == ("mcmc-coord run: error: sbatch refused the job: sbatch: error: invalid partition specified: "
                    "compute sbatch: error: Batch job submission failed: Invalid partition name specified")
    assert "Traceback" not in proc.stderr and "no dask worker joined" not in proc.stderr
    assert seconds < 20, seconds
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob(".dask-jobqueue.worker.*"))


# --- a site's jobqueue.yaml, and --dry-run --------------------------------------------------------


SITE = """\
jobqueue:
  slurm:
    cores: 4
    memory: 12GB
    walltime: '04:00:00'
    account: site-account
    queue: batch
    job-script-prologue:
      - module load python/3.11
    job-extra-directives:
      - --constraint=avx2
    worker-extra-args: [--lifetime, 55m]
    shared-temp-directory: {shared}
"""


def test_a_sites_jobqueue_yaml_is_kept_and_flags_override_only_what_they_name(tmp_path):
    """Issue 23: the site's prologue, walltime and the rest were silently replaced. The file
    is read by dask as a site's is (DASK_CONFIG); --dry-run prints the script and submits nothing.
    Planted bugs: our defaults passed unconditionally (walltime 01:00:00, 8 cores, the prologue
    replaced); the site's prologue after ours; --dry-run starting a run."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "jobqueue.yaml").write_text(SITE.format(shared=tmp_path / "shared"))
    (tmp_path / "shared").mkdir()
    env = {**ENV, "DASK_CONFIG": str(site)}
    proc, _ = cli(["run", CONFIG, "--cluster", "slurm", "--dry-run"], tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    script = proc.stdout
    for line in ("#SBATCH -t 04:00:00", "#SBATCH -A site-account", "#SBATCH -p batch", "#SBATCH --cpus-per-task=4",
                 "#SBATCH --mem=12G", "#SBATCH --constraint=avx2"):
        assert line in script, (line, script)
    lines = script.splitlines()
    module = lines.index("module load python/3.11")
    assert lines[module + 1].startswith("export OMP_NUM_THREADS=1")  # ours after the site's
    worker = next(line for line in lines if "distributed.cli.dask_worker" in line)
    assert "--nworkers 4" in worker and "--lifetime 55m" in worker
    assert f"--tls-key {tmp_path / 'shared'}/.dask-jobqueue.worker.key." in worker
    assert not list((tmp_path / "shared").iterdir()) and not (tmp_path / "runs").exists()

    proc, _ = cli(["run", CONFIG, "--cluster", "slurm", "--dry-run", "--walltime", "00:10:00", "--cores", "2",
                   "--queue", "short", "--no-tls"], tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    for line in ("#SBATCH -t 00:10:00", "#SBATCH -p short", "#SBATCH --cpus-per-task=2", "#SBATCH -A site-account",
                 "#SBATCH --mem=12G", "module load python/3.11"):
        assert line in proc.stdout, (line, proc.stdout)
    assert "--tls" not in proc.stdout and " tcp://" in proc.stdout


def test_without_a_site_configuration_the_job_gets_our_defaults(monkeypatch, tmp_path):
    pytest.importorskip("dask_jobqueue")
    import dask

    from mcmc_coord.cluster import DEFAULT_CORES, DEFAULT_WALLTIME, ClusterSpec, job_script

    monkeypatch.chdir(tmp_path)
    with dask.config.set({"jobqueue.slurm.walltime": "00:30:00", "jobqueue.slurm.cores": None}):  # as shipped
        script = job_script(ClusterSpec(cluster="slurm", tls=False))
    assert f"#SBATCH -t {DEFAULT_WALLTIME}" in script and f"--cpus-per-task={DEFAULT_CORES}" in script
    assert "--memory-limit 1.86GiB" in script  # 2 GB per core (SLURM rounds the job to GiB)
    with pytest.raises(RunError, match="--dry-run prints the job script of --cluster slurm/pbs/jobqueue-local"):
        job_script(ClusterSpec())
