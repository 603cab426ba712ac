"""The public API a notebook drives: run, open_run, diagnose, the Run object (real data, OpenSim
prepare once per session)."""
import numpy as np
import pytest

import mcmc_coord as mc
from mcmc_coord.errors import ConfigError, RunError
from mcmc_coord.store import read_results

from conftest import CONFIGS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, cache_dir, data_dir):
    cfg = mc.load_config(CONFIGS / "uhlrich2022_sub1.toml", overrides={"run.samples": 60, "run.chunk_size": 25})
    out = tmp_path_factory.mktemp("api") / "run"
    return cfg, mc.run(cfg, out, executor="inline", cache=cache_dir)


def test_run_returns_the_folder_it_wrote(small_run):
    cfg, run = small_run
    assert isinstance(run, mc.Run) and run.summary.samples == 60 and run.summary.chunks == 3
    assert run.plans == [("walking_baseline1", "unconstrained")]
    table = run.results(columns=["sample", "frame"])
    assert sorted(set(table["sample"].to_pylist())) == list(range(60))
    assert run.weights().num_rows == 60 and run.status().ok
    assert run.to_dict()["summary"]["samples"] == 60


def test_open_run_reads_the_same_numbers(small_run):
    _, run = small_run
    again = mc.open_run(run.path)
    col = "jcf_walker_knee_l_res"
    np.testing.assert_array_equal(again.results(columns=[col])[col].to_numpy(),
                                  read_results(run.path, columns=[col])[col].to_numpy())
    bands = again.bands()
    assert bands.curves["knee"].shape == (60, 101)
    assert again.diagnostics()["knee_peak"]["ess"] > 0
    assert again.trial_info()["leg"] == "l" and again.draws() is None


def test_run_object_names_its_choices(small_run, tmp_path):
    _, run = small_run
    with pytest.raises(ConfigError, match="choices: trial=walking_baseline1 condition=unconstrained"):
        run.bands(condition="emg_constrained")
    with pytest.raises(RunError, match="not a run folder"):
        mc.open_run(tmp_path)


def test_run_resumes_through_the_api(small_run, cache_dir, tmp_path):
    """On a copy of the run with its middle chunk gone (files and record, as a run killed there
    leaves it), the API solves that chunk, to the same bytes, and leaves the finished ones as they
    were: same files (inode and mtime) and records. Planted bugs: every chunk recomputed on
    resume (``pending_chunks`` returning all specs); the missing chunk not redone."""
    import json
    import shutil

    cfg, run = small_run
    folder = tmp_path / "run"
    shutil.copytree(run.path, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    records = {key: rec for key, rec in manifest["chunks"].items()}
    (gone,) = [key for key, rec in records.items() if rec["index"] == 1]
    files = {key: [folder / rec[part]["path"] for part in ("results", "weights")] for key, rec in records.items()}
    for path in files[gone]:
        path.unlink()
    del manifest["chunks"][gone]
    manifest["complete"] = {}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    kept = {path: (path.stat().st_ino, path.stat().st_mtime_ns) for key in records if key != gone for path in files[key]}

    again = mc.run(cfg, folder, executor="inline", cache=cache_dir)
    assert again.summary.samples == 60 and again.status().ok
    assert {path: (path.stat().st_ino, path.stat().st_mtime_ns) for path in kept} == kept  # not rewritten
    after = json.loads((folder / "manifest.json").read_text())["chunks"]
    for key, rec in records.items():
        if key != gone:
            assert after[key] == rec  # the same record: not solved again
    for part in ("results", "weights"):  # redone, to the bytes the first run wrote
        assert after[gone][part]["sha256"] == records[gone][part]["sha256"]
    assert all(path.is_file() for path in files[gone])


def planted_curve(path, cache, value):
    """GC5_ss1's hip, knee and ankle contact forces with the knee-crossing muscles at ``value`` x
    their strength (1.0: the model itself), made by the diagnosis' own effect on the trial the
    diagnosis prepares, written as a measured curve (time, hip, knee, ankle)."""
    from mcmc_coord.diagnosis.effects import Strength, TrialContext
    from mcmc_coord.workflows.diagnose import calibrated_trial
    from mcmc_coord.workflows.inputs import condition_bounds
    from mcmc_coord.workflows.prepare import prepare

    cfg = mc.load_config(CONFIGS / "bicer2022_gc5_ss1.toml")
    trial = calibrated_trial(cfg, prepare(cfg, cache=cache)[0])
    effect = Strength("strength:knee_crossing", "scale", 0.3, 2.0, 1.0, group="knee_crossing")
    loads = effect.simulate(TrialContext(trial, condition_bounds(cfg, trial)), np.array([value])).loads
    columns = [trial.time] + [loads[kind][0] for kind in ("hip", "knee", "ankle")]
    rows = ["time,hip,knee,ankle"] + [",".join(repr(float(c[k])) for c in columns) for k in range(trial.time.size)]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize("value, verdict", [(1.0, "none"), (0.65, "strength:knee_crossing")])
def test_diagnose_through_the_api_names_a_planted_effect(value, verdict, cache_dir, data_dir, tmp_path):
    """A measurement made by the model itself (control) is explained by nothing; one made with the
    knee-crossing muscles at 0.65 x strength is named, and the fit finds 0.65. Planted bugs: the
    verdict the top-ranked effect whatever its shrink (``engine.decide`` without its credibility
    and noise-floor checks: the control fails), the verdict's parameters read from another row
    of the ranking (0.65 fails)."""
    measured = planted_curve(tmp_path / "measured.csv", cache_dir, value)
    gap = mc.diagnose("bicer2022_gc5", "GC5_ss1", str(measured), mc_samples=20, cache=cache_dir)
    assert isinstance(gap, mc.Diagnosis) and gap.to_dict() is gap.result
    assert gap.ranking and {"effect", "params", "shrink_pct"} <= set(gap.ranking[0])
    assert gap.verdict == verdict, gap.ranking[:3]
    if value != 1.0:
        (fitted,) = gap.result["verdict_params"].values()
        assert abs(fitted - value) <= 0.02, fitted  # the same solver made it: only the grid's step is left
