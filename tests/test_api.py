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


def test_run_resumes_through_the_api(small_run, cache_dir):
    cfg, run = small_run
    again = mc.run(cfg, run.path, executor="inline", cache=cache_dir)
    assert again.summary.samples == 60 and again.status().ok


def test_diagnose_through_the_api(cache_dir, data_dir):
    gap = mc.diagnose("uhlrich2022_sub1", "walking_baseline1", "emg", mc_samples=20, cache=cache_dir)
    assert isinstance(gap, mc.Diagnosis)
    names = {r["effect"] for r in gap.ranking}
    assert gap.verdict == "none" or gap.verdict in names  # a named effect of the library, or none
    assert gap.to_dict() is gap.result
    assert gap.ranking and {"effect", "params", "shrink_pct"} <= set(gap.ranking[0])
