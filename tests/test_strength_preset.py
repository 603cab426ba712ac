"""The contact-force paper's strength-loss preset (Amiri and Bull 2022) and its optional [emg] section."""
import dataclasses

import numpy as np
import pytest

from mcmc_coord.config import load_config
from mcmc_coord.effects import AMIRI_BULL_2022, PAPER_GROUPS, apply_effects, strength_factors

from conftest import CONFIGS
from synthetic import synthetic_trial

PRESET = CONFIGS / "uhlrich2022_sub1_amiri_bull_2022_strength.toml"

#: the Rajagopal 2016 model's muscles of one leg (Uhlrich subject 1, without the leg suffix)
RAJAGOPAL = ("addbrev", "addlong", "addmagDist", "addmagIsch", "addmagMid", "addmagProx", "bflh", "bfsh", "edl", "ehl",
             "fdl", "fhl", "gaslat", "gasmed", "glmax1", "glmax2", "glmax3", "glmed1", "glmed2", "glmed3", "glmin1",
             "glmin2", "glmin3", "grac", "iliacus", "perbrev", "perlong", "piri", "psoas", "recfem", "sart", "semimem",
             "semiten", "soleus", "tfl", "tibant", "tibpost", "vasint", "vaslat", "vasmed")

#: Amiri and Bull 2022, section 2.4 (the paper's table of reductions is this sentence): "ankle and knee
#: muscles' maximum force potentials were reduced by 30 %, hip adductors and extensors' maximum force
#: potentials were reduced by 25 %, and the hip abductors' maximum forces were reduced by 50 %", the
#: abductors named as "gluteus medius, gluteus minimus and tensor fasciae latae". Written out by hand per
#: muscle; a muscle in two groups takes the larger loss (gracilis and the hamstrings cross the knee: -30 %).
EXPECTED = {
    **dict.fromkeys(("soleus", "gasmed", "gaslat", "tibant", "tibpost", "edl", "ehl", "fdl", "fhl", "perbrev",
                     "perlong"), 0.70),  # ankle muscles
    **dict.fromkeys(("vasint", "vaslat", "vasmed", "recfem", "bflh", "bfsh", "semimem", "semiten", "sart", "grac"),
                    0.70),  # knee extensors and flexors
    **dict.fromkeys(("addbrev", "addlong", "addmagDist", "addmagIsch", "addmagMid", "addmagProx"), 0.75),  # adductors
    **dict.fromkeys(("glmax1", "glmax2", "glmax3"), 0.75),  # hip extensors
    **dict.fromkeys(("glmed1", "glmed2", "glmed3", "glmin1", "glmin2", "glmin3", "tfl"), 0.50),  # hip abductors
    **dict.fromkeys(("iliacus", "psoas", "piri"), 1.0),  # hip flexors and an external rotator: in no group
}


def rajagopal_trial():
    """A synthetic trial with the Rajagopal muscle names on both legs (the paper's groups are by name)."""
    t = synthetic_trial(per_leg=len(RAJAGOPAL))
    return dataclasses.replace(t, muscles=tuple(f"{m}_{s}" for s in ("l", "r") for m in RAJAGOPAL))


def test_the_preset_reproduces_the_papers_groups_and_losses():
    """The shipped preset names exactly the paper's five groups with its three reductions, and on a
    Rajagopal model every muscle gets the factor the paper's sentence gives it, on both legs.
    Planted bugs: the moment-arm groups again (iliacus, rectus femoris, sartorius, gluteus maximus at
    -50 %, psoas at -25 %); iliopsoas put among the knee muscles; the smaller of two losses taken."""
    assert set(EXPECTED) == set(RAJAGOPAL)
    cfg = load_config(PRESET)
    assert cfg.effects.strength == AMIRI_BULL_2022 and cfg.effects.label == "amiri_bull_2022_strength"
    assert set(AMIRI_BULL_2022) == set(PAPER_GROUPS)
    trial = rajagopal_trial()
    factors = strength_factors(trial, dict(cfg.effects.strength), cfg.effects.strength_leg)
    got = dict(zip(trial.muscles, factors))
    for leg in ("l", "r"):
        assert {m: got[f"{m}_{leg}"] for m in RAJAGOPAL} == pytest.approx(EXPECTED)
    weakened = apply_effects(trial, cfg.effects)
    np.testing.assert_allclose(weakened.max_isometric_force / trial.max_isometric_force, factors)
    assert weakened.name == "synthetic+amiri_bull_2022_strength"


def test_the_preset_has_an_optional_emg_section_and_runs_unconstrained_by_default():
    cfg = load_config(PRESET)
    assert cfg.run.condition == "unconstrained" and cfg.objective.contact.alpha == 0.0
    base = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    assert cfg.emg == base.emg  # the subject's own channels, tolerance and scale fit


@pytest.mark.slow
def test_the_preset_runs_emg_constrained(tmp_path, cache_dir, data_dir):
    """A tiny EMG-constrained run of the preset on the Uhlrich subject: it completes, records the
    paper's factors per muscle (iliacus and psoas unchanged) and the fitted EMG scales, and writes
    every sample's frames. Planted bug: the [emg] section dropped (the run refuses the condition)."""
    import json

    import pandas as pd

    from mcmc_coord.cli import main

    out = tmp_path / "run"
    code = main(["run", str(PRESET), "--samples", "3", "--chunk-size", "3", "--condition", "emg_constrained",
                 "--scheduler", "inline", "--out", str(out), "--cache", str(cache_dir), "-q"])
    assert code == 0
    trial = json.loads(next((out / "trials").glob("*.json")).read_text())
    strength = trial["effects"][0]["strength"]
    for leg in ("l", "r"):
        assert {m: strength.get(f"{m}_{leg}", 1.0) for m in RAJAGOPAL} == pytest.approx(EXPECTED)
    assert trial["emg"]["emg_constrained"]["scales"]["source"] == "fit"
    files = sorted((out / "results").rglob("*.parquet"))
    rows = pd.concat([pd.read_parquet(f) for f in files])
    assert sorted(rows["sample"].unique()) == [0, 1, 2] and len(rows) == 3 * len(trial["time"])
    assert "condition=emg_constrained" in str(files[0])
