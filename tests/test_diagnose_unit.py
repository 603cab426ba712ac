"""Gap metrics, phases, band containment, measured-data alignment, and the engine's mechanics."""
import numpy as np
import pytest

from mcmc_coord.diagnose.effects import Strength, TrialContext, library
from mcmc_coord.diagnose.engine import TrialTarget, diagnose
from mcmc_coord.diagnose.gap import band_containment, gap_metrics, significant_phases
from mcmc_coord.diagnose.measured import MeasuredLoads, read_etibia
from mcmc_coord.errors import DataFileError

from synthetic import synthetic_trial


def test_gap_metrics_of_known_curves():
    pct = np.linspace(0, 60, 61)
    meas = 1000 + 500 * np.exp(-((pct - 15) / 5) ** 2) + 700 * np.exp(-((pct - 45) / 5) ** 2)
    sim = 1.1 * np.interp(pct - 2, pct, meas)  # 10 % too high, 2 % of the cycle late
    m = gap_metrics(sim, meas, 700.0, pct)
    np.testing.assert_allclose(m["rmse_bw"], np.sqrt(np.mean((sim - meas) ** 2)) / 700)
    p1, p2 = m["peaks"]
    assert abs(p1["timing_error_pct_cycle"] - 2) < 1e-9 and abs(p2["timing_error_pct_cycle"] - 2) < 1e-9
    assert abs(p2["magnitude_error_pct"] - 10) < 0.5
    assert gap_metrics(meas, meas, 700.0, pct)["r2"] == 1.0


def test_significant_phases_find_the_planted_bias():
    rng = np.random.default_rng(0)
    gaps = rng.normal(0, 0.1, (8, 101))
    gaps[:, 30:51] += 1.0
    phases = significant_phases(gaps)
    assert len(phases) == 1 and abs(phases[0]["from_pct"] - 30) <= 1 and abs(phases[0]["to_pct"] - 50) <= 1
    assert significant_phases(gaps[:2]) == []  # too few trials for a test


def test_band_containment():
    pct = np.linspace(0, 100, 11)
    meas = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10], float)
    lo, hi = np.full(11, 2.0), np.full(11, 7.0)
    c = band_containment(meas, lo, hi, pct)
    assert c["all"] == 6 / 11 and c["loading response"] == 1 / 3  # 0, 10, 20 %: only 2 is inside


def test_measured_alignment_by_percent_of_cycle():
    m = MeasuredLoads("x", "pct", np.linspace(0, 100, 101), {"knee": np.linspace(0, 100, 101)})
    at = m.at_frames(np.array([1.0, 1.5, 2.0, 2.5]), cycle=(1.0, 2.0))
    np.testing.assert_allclose(at["knee"][:3], [0.0, 50.0, 100.0])
    assert np.isnan(at["knee"][3])


def test_etibia_reader(data_dir):
    m = read_etibia(data_dir / "bicer2022_gc5" / "eTibia_data.mat", "GC5_ss8")
    assert m.basis == "pct" and m.joints["knee"].size == 101
    assert 1500 < m.joints["knee"].max() < 1900
    with pytest.raises(DataFileError, match="no unique trial"):
        read_etibia(data_dir / "bicer2022_gc5" / "eTibia_data.mat", "GC5_ss2")


def test_engine_recovers_a_strength_change_in_data_from_a_changed_model():
    """Mechanics only (the data come from our own solver here; the withheld-effect tests use OpenSim)."""
    targets = []
    for seed in (1, 2, 3):
        trial = synthetic_trial(frames=8, per_leg=6, seed=seed)
        trial.joints = ("hip_l", "knee_l", "ankle_l")
        trial.reaction_base = np.abs(trial.reaction_base[:, :1]).repeat(3, axis=1) + 500.0
        trial.reaction_map = 20 * np.abs(trial.reaction_map[:, :1]).repeat(3, axis=1)  # loads of BW size
        ctx = TrialContext(trial)
        truth = Strength("strength:knee_crossing", "scale", 0.5, 1.5, 1.0, group="knee_crossing")
        sim = truth.simulate(ctx, np.array([0.7]))
        loads = {k: sim.loads[k][0] for k in ("hip", "knee", "ankle")}
        targets.append(TrialTarget(ctx, loads=loads, scored=np.ones(trial.n_frames, bool),
                                   pct_cycle=np.linspace(0, 60, trial.n_frames), pct_stance=np.linspace(0, 100, trial.n_frames)))
    effects = [e for e in library(0, with_penalty=False, with_tendon=False) if e.name != "passive_force"]
    res = diagnose(targets, effects, pairs=0)
    assert res["verdict"] in ("strength:knee_crossing", "strength:knee_flexors", "strength:knee_extensors")
    top = res["ranking"][0]
    assert top["effect"] == res["verdict"] and top["held_out"] and top["shrink_pct"] > 90
    if res["verdict"] == "strength:knee_crossing":
        assert abs(top["params"]["scale"] - 0.7) < 0.05
