"""Runs that are killed, lose a worker, or meet damaged files still end with every sample once."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mcmc_coord.cli import main
from mcmc_coord.store import read_results

from conftest import CONFIGS
from mcmc_coord.workflows.run import run_settings

pytestmark = pytest.mark.slow
CONFIG = str(CONFIGS / "uhlrich2022_sub1.toml")


def sorted_results(run):
    table = read_results(run).sort_by([("sample", "ascending"), ("frame", "ascending")])
    return table.drop_columns(["trial", "condition"])


def cli(args, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "mcmc_coord.cli", *args], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def chunks_done(run):
    try:
        return len(json.loads((run / "manifest.json").read_text())["chunks"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def test_sigkill_of_the_whole_run_then_resume(tmp_path, cache_dir, uhlrich):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    common = ["--samples", "3000", "--chunk-size", "250", "--cache", str(cache_dir)]
    ref = cli(["run", CONFIG, *common, "--out", str(tmp_path / "ref")], env=env)
    assert ref.wait(timeout=600) == 0, ref.stderr.read()

    killed = tmp_path / "killed"
    proc = cli(["run", CONFIG, *common, "--out", str(killed)], env=env)
    deadline = time.time() + 300
    while chunks_done(killed) < 4 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI, the dask nanny and every worker
    proc.wait()
    partial = chunks_done(killed)
    assert 4 <= partial < 12

    again = cli(["run", CONFIG, *common, "--out", str(killed)], env=env)
    assert again.wait(timeout=600) == 0, again.stderr.read()
    resumed, reference = sorted_results(killed), sorted_results(tmp_path / "ref")
    samples = resumed["sample"].to_numpy()
    assert resumed.num_rows == 3000 * uhlrich.n_frames
    assert len(set(zip(samples, resumed["frame"].to_numpy()))) == resumed.num_rows  # no duplicates
    assert resumed.equals(reference)  # bit for bit what an uninterrupted run gives
    manifest = json.loads((killed / "manifest.json").read_text())
    assert len(manifest["chunks"]) == 12
    assert not list(killed.rglob("*.tmp"))


def test_a_worker_killed_mid_run_still_gives_a_complete_result(tmp_path, uhlrich):
    from mcmc_coord.config import load_config
    from mcmc_coord.runner import execute
    from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
    from mcmc_coord.cluster import ClusterSpec, open_executor

    cfg = load_config(CONFIG).with_run(chunk_size=100)
    sampled = leg_muscles(uhlrich.muscles, uhlrich.leg)
    weights = expand_weights(uhlrich.muscles, sampled, IIDSampler(len(sampled), seed=5).draw(1200))
    killed = []
    with open_executor(ClusterSpec(workers=2, local_workers="processes")) as ex:  # processes: one is killed
        assert ex.client.scheduler.address.startswith("tcp://127.0.0.1:")  # loopback only
        assert "127.0.0.1" in ex.client.dashboard_link
        map_fn = ex.bind(uhlrich)

        def killing_map(task, items):
            for k, record in enumerate(map_fn(task, items)):
                if k == 0:
                    pids = ex.client.run(os.getpid)
                    victim = sorted(pids.values())[0]
                    os.kill(victim, signal.SIGKILL)
                    killed.append(victim)
                yield record

        execute(run_settings(cfg), uhlrich, weights, tmp_path / "dask", condition="unconstrained", sampler_info={}, map_fn=killing_map)
    assert killed
    execute(run_settings(cfg), uhlrich, weights, tmp_path / "inline", condition="unconstrained", sampler_info={})
    got, want = sorted_results(tmp_path / "dask"), sorted_results(tmp_path / "inline")
    assert got.num_rows == 1200 * uhlrich.n_frames
    assert np.array_equal(got["sample"].to_numpy(), want["sample"].to_numpy())
    for name in ("act_soleus_l", "force_vasmed_l", "jcf_walker_knee_l_res"):
        np.testing.assert_allclose(got[name].to_numpy(), want[name].to_numpy(), rtol=1e-6, atol=1e-6)


def test_corrupted_chunk_is_detected_and_recomputed(tmp_path, cache_dir, capsys):
    args = ["run", CONFIG, "--samples", "40", "--chunk-size", "10", "--cache", str(cache_dir),
            "--scheduler", "inline", "--out", str(tmp_path)]
    assert main(args) == 0
    before = sorted_results(tmp_path)
    victim = sorted((tmp_path / "results").rglob("chunk-00002.parquet"))[0]
    blob = bytearray(victim.read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # flip one byte inside the data
    victim.write_bytes(bytes(blob))
    assert main(args) == 0
    assert sorted_results(tmp_path).equals(before)


def test_bad_run_requests_fail_before_any_work(tmp_path, cache_dir, capsys):
    out = tmp_path / "run"
    base = ["run", CONFIG, "--samples", "4", "--cache", str(cache_dir), "--out", str(out)]
    assert main(base + ["--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "cannot reach the dask scheduler" in capsys.readouterr().err
    assert main(base + ["--sampler", "replay"]) == 2
    assert "needs run.weight_file" in capsys.readouterr().err
    assert not out.exists()


def test_a_prepared_trial_holding_pickled_objects_is_refused(tmp_path, uhlrich):
    from mcmc_coord.errors import PreparedTrialError
    from mcmc_coord.trial import ARRAY_FIELDS, PreparedTrial

    uhlrich.save(tmp_path / "t")
    arrays = dict(np.load(tmp_path / "t" / "arrays.npz"))
    arrays["time"] = np.array([object()], dtype=object)
    np.savez(tmp_path / "t" / "arrays.npz", **{k: arrays[k] for k in ARRAY_FIELDS})
    with pytest.raises(PreparedTrialError, match="damaged"):
        PreparedTrial.load(tmp_path / "t")
