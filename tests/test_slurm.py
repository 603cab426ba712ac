"""A real SLURM: Debian's slurm-wlm (slurmctld + slurmd + munge, started as root by
``.ci/slurm-up``, the node on 127.0.0.1) runs a small ``--cluster slurm`` job through
dask-jobqueue, with TLS as by default.

Skipped with a message where it cannot run: not root, or no SLURM up (``.ci/slurm-up`` starts
one). CI sets MCMC_COORD_REQUIRE_SLURM=1 after starting it, so there a missing SLURM fails.
"""
import os
import shutil
import subprocess
import sys
import time

import pytest

from conftest import CONFIGS
from test_cluster_external import ENV, assert_same_results

pytestmark = pytest.mark.slow
CONFIG = str(CONFIGS / "uhlrich2022_sub1.toml")


def slurm_or_skip() -> None:
    why = None
    if os.geteuid() != 0:
        why = "needs root: slurmctld and slurmd run as root here (.ci/slurm-up)"
    elif shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        why = "no SLURM installed: run .ci/slurm-up as root (apt-get install slurm-wlm munge)"
    else:
        state = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, timeout=30)
        if state.returncode != 0 or not state.stdout.strip().startswith(("idle", "mix", "alloc")):
            why = f"SLURM is not taking jobs ({(state.stdout + state.stderr).strip()!r}): run .ci/slurm-up as root"
    if why and os.environ.get("MCMC_COORD_REQUIRE_SLURM"):
        pytest.fail(why)
    if why:
        pytest.skip(why)


def our_jobs() -> list[str]:
    out = subprocess.run(["squeue", "-h", "-n", "dask-worker", "-o", "%i"], capture_output=True, text=True)
    return out.stdout.split()


def cli(args, cwd, timeout):
    cwd.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "mcmc_coord.cli", *args], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=timeout)
    return proc, time.monotonic() - t0


def test_a_refused_submission_is_sbatchs_own_error_within_seconds(tmp_path, cache_dir):
    """Planted bug: the jobs submitted in the background only (the run waits 300 s, then says
    no worker joined)."""
    slurm_or_skip()
    proc, seconds = cli(["run", CONFIG, "--cluster", "slurm", "--queue", "no-such-partition", "--interface", "lo",
                         "--samples", "10", "--out", "run", "--cache", str(cache_dir)], tmp_path, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "mcmc-coord run: error: sbatch refused the job: sbatch: error: invalid partition specified: no-such-partition")
    assert "Traceback" not in proc.stderr and seconds < 20, (seconds, proc.stderr)


def test_jobs_that_end_before_a_worker_joins_are_an_error_without_the_long_wait(tmp_path, cache_dir):
    """The job is accepted but its script fails on the node (a site's jobqueue.yaml names a
    Python that is not there). Planted bug: waiting only for workers (the full --wait-timeout,
    then 'no dask worker joined')."""
    slurm_or_skip()
    site = tmp_path / "site"
    site.mkdir()
    (site / "jobqueue.yaml").write_text("jobqueue:\n  slurm:\n    python: /nonexistent/python3\n")
    cwd = tmp_path / "client"
    cwd.mkdir()
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "mcmc_coord.cli", "run", CONFIG, "--cluster", "slurm", "--interface",
                           "lo", "--jobs", "1", "--cores", "1", "--wait-timeout", "120", "--samples", "10", "--out",
                           "run", "--cache", str(cache_dir)], cwd=cwd, env={**ENV, "DASK_CONFIG": str(site)},
                          capture_output=True, text=True, timeout=300)
    seconds = time.monotonic() - t0
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "ended before a dask worker joined" in last, proc.stderr
    assert last.endswith("/nonexistent/python3: No such file or directory"), last
    assert seconds < 60, seconds


def test_a_small_slurm_run_is_bit_identical_to_inline(tmp_path, cache_dir, uhlrich):
    """Every sample exactly once and bit for bit the inline run's numbers, in every column.
    Planted bugs it catches: a chunk lost or run twice on the workers; worker-side numbers that
    differ (e.g. threads instead of processes changing BLAS reductions); jobs not cancelled or
    certificate files left behind at exit."""
    slurm_or_skip()
    samples, chunk = 40, 10
    common = ["--samples", str(samples), "--chunk-size", str(chunk), "--cache", str(cache_dir)]
    proc, _ = cli(["run", CONFIG, "--scheduler", "inline", *common, "--out", str(tmp_path / "inline")],
                  tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr

    client = tmp_path / "client"
    proc, seconds = cli(["run", CONFIG, "--cluster", "slurm", "--interface", "lo", "--jobs", "1", "--cores", "2",
                         "--memory", "2GB", "--walltime", "00:10:00", "--wait-timeout", "120", *common, "--out", "run"],
                        client, timeout=600)
    assert proc.returncode == 0, proc.stderr
    print(f"--cluster slurm run of {samples} samples: {seconds:.1f} s")
    assert "executor: slurm cluster (1 jobs x 2 workers requested), scheduler tls://127.0.0.1:" in proc.stderr
    assert_same_results(client / "run", tmp_path / "inline", samples, uhlrich.n_frames)
    logs = list(client.glob("slurm-*.out"))  # the job ran under SLURM, its workers registered over TLS
    assert logs and any("Registered to:      tls://127.0.0.1:" in log.read_text() for log in logs), logs
    job_ids = {log.stem.split("-")[1] for log in logs}
    deadline = time.time() + 30
    while job_ids & set(our_jobs()) and time.time() < deadline:  # scancel'ed at exit
        time.sleep(0.2)
    assert not job_ids & set(our_jobs())
    assert not list(client.glob(".dask-jobqueue.worker.*"))
