"""Nothing lost, nothing mixed: resume plans cover every setting, copied folders check their own
files, damaged files are named, locks are exclusive. Synthetic trial, no OpenSim (fast suite)."""
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from mcmc_coord.cli import main
from mcmc_coord.config import config_from_dict
from mcmc_coord.errors import PreparedTrialError, RunError
from mcmc_coord.lock import RunLock
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.store import check_run, read_results, read_weights, verify_run
from mcmc_coord.trial import PreparedTrial

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import run_settings

N = 10


def raw_config(**sections):
    raw = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                          "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                          "external_loads": "x.xml"},
           "run": {"chunk_size": 4}}
    for name, values in sections.items():
        raw[name] = {**raw.get(name, {}), **values}
    return raw


def weights(trial, seed=0):
    sampled = leg_muscles(trial.muscles, "l")
    return expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=seed).draw(N))


def run(trial, out, raw=None, **kw):
    cfg = config_from_dict(raw or raw_config(), "synthetic")
    return execute(run_settings(cfg), trial, weights(trial, cfg.run.seed), out, condition="unconstrained",
                   sampler_info={"name": "iid", "seed": cfg.run.seed}, **kw)


def killed_after(n_chunks):
    """A map that finishes ``n_chunks`` chunks, then dies as a killed run would."""
    def map_fn(task, specs):
        for i, spec in enumerate(specs):
            if i == n_chunks:
                raise KeyboardInterrupt
            yield task(spec, synthetic_trial())
    return map_fn


# Each changes results; a resume with it must be refused, never mixed into the folder.
PLAN_CHANGES = {
    "emg.tolerance": {"emg": {"tolerance": 0.2}},
    "reserves.weight": {"reserves": {"weight": 3.0}},
    "reserves.ipsilateral_strength": {"reserves": {"ipsilateral_strength": 2.0}},
    "model.tendon": {"model": {"tendon": "rigid"}},
    "run.report": {"run": {"report": "reference"}},
    "run.seed": {"run": {"seed": 5}},
    "run.levels": {"run": {"levels": [1.0, 10.0]}},
    "reactions.expressed_in": {"reactions": {"expressed_in": "ground"}},
}


@pytest.mark.parametrize("setting", sorted(PLAN_CHANGES))
def test_resume_with_a_changed_setting_is_refused(setting, tmp_path):
    """Planted bug: a plan without the [emg] section (or any other) lets a resume mix two settings."""
    trial = synthetic_trial()
    with pytest.raises(KeyboardInterrupt):
        run(trial, tmp_path, map_fn=killed_after(1))
    with pytest.raises(RunError, match=setting.replace(".", r"\.")):
        run(trial, tmp_path, raw=raw_config(**PLAN_CHANGES[setting]))
    run(trial, tmp_path)  # the original settings resume and finish
    assert sorted(set(read_results(tmp_path)["sample"].to_numpy())) == list(range(N))


def test_a_plan_that_failed_before_any_chunk_is_replaced_by_the_corrected_run(tmp_path):
    """Planted bug: a failure at solve time leaves a plan that refuses the corrected rerun."""
    trial = synthetic_trial()
    with pytest.raises(KeyboardInterrupt):
        run(trial, tmp_path, raw=raw_config(emg={"tolerance": 0.5}), map_fn=killed_after(0))
    run(trial, tmp_path)
    assert verify_run(tmp_path).ok


def test_copied_folder_is_verified_against_its_own_files(tmp_path):
    """Planted bug: absolute paths in the manifest (the copy resumes against the original's files)."""
    trial = synthetic_trial()
    run(trial, tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "copy")
    shutil.rmtree(tmp_path / "copy" / "weights")
    calls = []

    def counting(task, specs):
        for spec in specs:
            calls.append(spec.index)
            yield task(spec, trial)

    run(trial, tmp_path / "copy", map_fn=counting)
    assert calls == [0, 1, 2]
    assert read_weights(tmp_path / "copy").num_rows == N
    assert verify_run(tmp_path / "copy").ok and verify_run(tmp_path / "a").ok
    text = (tmp_path / "copy" / "manifest.json").read_text()
    assert str(tmp_path / "a") not in text


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_flipped_byte_is_flagged_by_report(tmp_path, capsys):
    """Planted bug: a reader that decodes a damaged chunk (act 0.636 -> 0.182) and shows it as valid."""
    trial = synthetic_trial()
    run(trial, tmp_path)
    chunk = sorted((tmp_path / "results").rglob("chunk-00001.parquet"))[0]
    _flip_a_byte(chunk)
    status = verify_run(tmp_path)
    assert status.corrupt == (str(chunk.relative_to(tmp_path)),)
    with pytest.raises(RunError, match="fail their check"):
        check_run(tmp_path)
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "chunk-00001" in err
    assert not (tmp_path / "r.html").exists()


def test_an_unfinished_run_is_reported_as_such(tmp_path):
    trial = synthetic_trial()
    with pytest.raises(KeyboardInterrupt):
        run(trial, tmp_path, map_fn=killed_after(2))
    warnings = []
    status = check_run(tmp_path, log=warnings.append)
    assert status.incomplete == ("synthetic/unconstrained",)
    assert "2 of 3 chunks" in warnings[0]


def test_a_damaged_manifest_is_one_line_exit_2(tmp_path, capsys):
    trial = synthetic_trial()
    run(trial, tmp_path)
    manifest = tmp_path / "manifest.json"
    manifest.write_text(manifest.read_text()[:200])
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "manifest.json is damaged" in err
    with pytest.raises(RunError, match="damaged"):
        run(trial, tmp_path)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_a_damaged_cache_entry_is_an_unusable_entry_not_a_crash(damage, tmp_path):
    """prepare rebuilds an entry whose load raises PreparedTrialError; a raw BadZipFile would crash it."""
    synthetic_trial().save(tmp_path / "t")
    npz = tmp_path / "t" / "arrays.npz"
    if damage == "truncate":
        npz.write_bytes(npz.read_bytes()[:1000])
    else:
        _flip_a_byte(npz)
    with pytest.raises(PreparedTrialError, match="damaged"):
        PreparedTrial.load(tmp_path / "t")


def test_the_lock_is_exclusive_and_names_its_owner(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from mcmc_coord.lock import RunLock\n"
                               f"with RunLock({str(tmp_path)!r}):\n    print('held', flush=True); time.sleep(30)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunError, match=f"{holder.pid}@"):
            with RunLock(tmp_path):
                pass
    finally:
        holder.kill()  # SIGKILL: no cleanup code runs, the kernel releases the lock
        holder.wait()
    with RunLock(tmp_path):  # the killed owner left nothing that blocks
        assert (tmp_path / ".lock").read_text().startswith(f"{os.getpid()}@")


def test_a_lock_file_without_a_live_holder_is_free(tmp_path):
    """A .lock naming a process that is gone (any host) blocks nothing: only a held OS lock counts."""
    (tmp_path / ".lock").write_text("12345@some-other-node")
    with RunLock(tmp_path):
        pass
    assert (tmp_path / ".lock").read_text() == ""


def test_two_processes_starting_together_cannot_both_hold_the_lock(tmp_path):
    """Planted bug: a read-then-write lock (both read 'free', both write, both hold)."""
    code = ("import sys, time; from mcmc_coord.lock import RunLock; from mcmc_coord.errors import RunError\n"
            "t0 = float(sys.argv[1])\nwhile time.time() < t0: pass\n"
            f"try:\n    with RunLock({str(tmp_path)!r}):\n        a = time.time(); time.sleep(1.0); b = time.time()\n"
            "    print('held', a, b)\n"
            "except RunError:\n    print('refused')")
    t0 = str(time.time() + 4.0)  # after every interpreter has started and imported
    procs = [subprocess.Popen([sys.executable, "-c", code, t0], stdout=subprocess.PIPE, text=True) for _ in range(4)]
    lines = [p.communicate(timeout=60)[0].split() for p in procs]
    held = sorted((float(a), float(b)) for word, *times in lines if word == "held" for a, b in [times])
    assert held, lines
    assert all(later[0] >= earlier[1] for earlier, later in zip(held, held[1:])), f"two holders at once: {held}"


def test_same_settings_under_another_name_resume(tmp_path):
    """The plan leaves out only the config's name and path: a renamed copy of a config resumes."""
    trial = synthetic_trial()
    with pytest.raises(KeyboardInterrupt):
        run(trial, tmp_path, map_fn=killed_after(1))
    renamed = raw_config()
    renamed["name"] = "renamed"
    run(trial, tmp_path, raw=renamed)
    assert np.unique(read_results(tmp_path)["sample"].to_numpy()).size == N


def test_an_unwritable_output_is_one_line_exit_2(tmp_path, capsys):
    """A folder that cannot be written (here: its parent is a file; a read-only or full disk
    raises the same OSError family) is the user's to fix: one line, exit 2, no traceback.
    Planted bug: OSError escaping main() (exit 1 with a traceback)."""
    trial = synthetic_trial()
    run(trial, tmp_path / "run")
    (tmp_path / "file").write_text("not a folder")
    code = main(["export", str(tmp_path / "run"), "--sample", "ref", "--format", "csv", "--out",
                 str(tmp_path / "file" / "exports")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "error" in err and "file" in err
    assert verify_run(tmp_path / "run").ok
