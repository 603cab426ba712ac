"""Calibration of muscles without EMG through anatomical groups (``calibration.strength_groups``)."""
from types import SimpleNamespace

import numpy as np
import pytest

from mcmc_coord.calibration import CalibrationTrial, StrengthGroups, calibrate, strength_groups
from mcmc_coord.effects import scale_strength
from mcmc_coord.solve import SOProblem, solve

# the left-leg muscles of the Rajagopal family that the anatomical groups name, plus one they do not
MUSCLES = ("addbrev_l", "addlong_l", "addmag1_l", "bflh_l", "bfsh_l", "gasmed_l", "gaslat_l", "glmax1_l",
           "glmax2_l", "glmed1_l", "glmin1_l", "grac_l", "iliacus_l", "psoas_l", "recfem_l", "sart_l", "semimem_l",
           "semiten_l", "soleus_l", "tfl_l", "tibant_l", "vasint_l", "vaslat_l", "vasmed_l", "glmed1_r", "soleus_r")


def test_groups_partition_the_anatomical_groups_and_tie_to_the_first_emg_muscle():
    trial = SimpleNamespace(muscles=MUSCLES, leg="l")
    g = strength_groups(trial, ("soleus_l", "vaslat_l", "vasmed_l"))
    # triceps_surae and quadriceps hold EMG: their other muscles take the first EMG muscle's factor
    assert g.tied == {"soleus_l": ("gasmed_l", "gaslat_l"), "vaslat_l": ("recfem_l", "vasint_l")}
    # groups without EMG get a factor each; overlapping groups (glmax_hamstrings, vasti, gastrocnemii, soleus)
    # are left out, so every muscle is in one parameter only
    assert g.free == {"gluteal_abductors": ("glmed1_l", "glmin1_l", "tfl_l"), "gluteus_maximus": ("glmax1_l", "glmax2_l"),
                      "hamstrings": ("bflh_l", "bfsh_l", "semimem_l", "semiten_l"),
                      "adductor_group": ("addbrev_l", "addlong_l", "addmag1_l", "grac_l"),
                      "iliopsoas": ("iliacus_l", "psoas_l"), "dorsiflexor_group": ("tibant_l",)}
    named = [m for v in (*g.tied.values(), *g.free.values()) for m in v]
    assert len(named) == len(set(named))
    assert "sart_l" not in named and "glmed1_r" not in named  # no group / the other leg


@pytest.mark.slow
def test_grouped_calibration_recovers_strengths_of_muscles_without_emg(uhlrich):
    """Planted: the whole triceps surae at 0.6 (only the soleus has EMG) and the gluteal abductors at
    1.4 (no EMG): the tied and free factors recover them, and the written strengths name every muscle."""
    names = uhlrich.muscles
    groups = strength_groups(uhlrich, ("soleus_l",))
    groups = StrengthGroups({"soleus_l": groups.tied["soleus_l"]}, {"gluteal_abductors": groups.free["gluteal_abductors"]})
    assert set(groups.tied["soleus_l"]) == {"gasmed_l", "gaslat_l"}
    planted = {**{m: 0.6 for m in groups.members("soleus_l")}, **{m: 1.4 for m in groups.free["gluteal_abductors"]}}
    factors = np.ones(uhlrich.n_muscles)
    for m, f in planted.items():
        factors[names.index(m)] = f
    truth = scale_strength(uhlrich, factors)
    emg = solve(truth, SOProblem(np.ones((1, uhlrich.n_muscles)))).activations[0]
    result = calibrate([CalibrationTrial(uhlrich, fixed_emg=emg)], ("soleus_l",), mode="emg_driven",
                       maxiter=30, popsize=8, seed=1, groups=groups)
    assert set(result.strength) == set(planted)
    for m, f in planted.items():
        assert abs(result.strength[m] - f) <= 0.05 * f, (m, result.strength[m])
    assert result.strength["gasmed_l"] == result.strength["soleus_l"]
    assert result.objective_after < 1e-3 * result.objective_before
    assert result.to_dict()["groups"]["group_strength"]["gluteal_abductors"] == result.strength["glmed1_l"]


@pytest.mark.slow
def test_empty_groups_give_the_ungrouped_calibration_bit_for_bit(uhlrich):
    factors = np.ones(uhlrich.n_muscles)
    factors[uhlrich.muscles.index("soleus_l")] = 0.7
    emg = solve(scale_strength(uhlrich, factors), SOProblem(np.ones((1, uhlrich.n_muscles)))).activations[0]
    run = lambda g: calibrate([CalibrationTrial(uhlrich, fixed_emg=emg)], ("soleus_l", "vasmed_l"),  # noqa: E731
                              mode="emg_driven", maxiter=3, popsize=5, seed=2, groups=g)
    off, empty = run(None), run(StrengthGroups())
    assert off.strength == empty.strength and off.objective_after == empty.objective_after
    assert off.history == empty.history and "groups" not in off.to_dict()


def test_written_configuration_names_every_grouped_muscle(tmp_path):
    """``calibrate --write-config`` after a grouped calibration: [calibrated] strength holds the tied
    and the group muscles with their channel's / group's factor, and the source names the groups."""
    from conftest import CONFIGS
    from mcmc_coord.calibration import CalibrationReport, CalibrationResult
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.calibrate import calibrated_config_text

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    groups = StrengthGroups({"soleus_l": ("gasmed_l",)}, {"gluteal_abductors": ("glmed1_l", "tfl_l")})
    res = CalibrationResult(("soleus_l",), {"soleus_l": 1.5, "gasmed_l": 1.5, "glmed1_l": 0.7, "tfl_l": 0.7}, None,
                            1.0, 0.5, 10, 1.0, groups=groups, group_strength={"gluteal_abductors": 0.7})
    path = tmp_path / "cal.toml"
    path.write_text(calibrated_config_text(cfg, CalibrationReport(res, ["s1"], {}, "minJCF", "emg_hybrid", "hip")))
    cal = load_config(path)
    assert cal.calibrated.strength == {"soleus_l": 1.5, "gasmed_l": 1.5, "glmed1_l": 0.7, "tfl_l": 0.7}
    assert "gluteal_abductors" in cal.calibrated.source and "tied: soleus_l" in cal.calibrated.source
