"""Gap metrics, phases, band containment, measured-data alignment, and the engine's mechanics."""
import numpy as np
import pytest

from mcmc_coord.diagnosis.effects import Strength, TrialContext, library
from mcmc_coord.diagnosis.engine import TrialTarget, diagnose
from mcmc_coord.diagnosis.gap import band_containment, gap_metrics, significant_phases
from mcmc_coord.diagnosis.measured import MeasuredLoads, read_etibia
from mcmc_coord.errors import DataFileError

from synthetic import synthetic_trial


def test_gap_metrics_of_known_curves():
    pct = np.linspace(0, 60, 61)
    meas = 1000 + 500 * np.exp(-((pct - 15) / 5) ** 2) + 700 * np.exp(-((pct - 45) / 5) ** 2)
    sim = 1.1 * np.interp(pct - 2, pct, meas)  # 10 % too high, 2 % of the cycle late
    grf = 700 * (np.exp(-((pct - 15) / 8) ** 2) + np.exp(-((pct - 45) / 8) ** 2)) + 100  # GRF peaks at 15 and 45
    m = gap_metrics(sim, meas, 700.0, pct, grf)
    np.testing.assert_allclose(m["rmse_bw"], np.sqrt(np.mean((sim - meas) ** 2)) / 700)
    p1, p2 = m["peaks"]
    assert abs(p1["timing_error_pct_cycle"] - 2) < 1e-9 and abs(p2["timing_error_pct_cycle"] - 2) < 1e-9
    assert abs(p2["magnitude_error_pct"] - 10) < 0.5
    assert gap_metrics(meas, meas, 700.0, pct, grf)["r2"] == 1.0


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
    # deterministic (synthetic trials, fixed seeds): exactly the planted group, alone, at its value.
    # Planted bugs: a fit that stops at the grid's edge, or a ranking by in-sample gap
    assert res["verdict"] == "strength:knee_crossing" and res["verdict_effects"] == ["strength:knee_crossing"]
    top = res["ranking"][0]
    assert top["effect"] == res["verdict"] and top["held_out"] and top["shrink_pct"] > 90
    assert abs(top["params"]["scale"] - 0.7) < 0.02


# --- identifiability, support, edges ------------------------------------------------------------

def _planted_targets(truth, value, seeds=(1, 2, 3)):
    """Trials whose 'measured' loads come from ``truth`` at ``value`` (our solver: mechanics only)."""
    targets = []
    for seed in seeds:
        trial = synthetic_trial(frames=10, per_leg=6, seed=seed)
        trial.joints = ("hip_l", "knee_l", "ankle_l")
        trial.reaction_base = np.abs(trial.reaction_base[:, :1]).repeat(3, axis=1) + 500.0
        trial.reaction_map = 20 * np.abs(trial.reaction_map[:, :1]).repeat(3, axis=1)
        ctx = TrialContext(trial)
        sim = truth.simulate(ctx, np.array([value]))
        targets.append(TrialTarget(ctx, loads={k: sim.loads[k][0] for k in ("hip", "knee", "ankle")},
                                   scored=np.ones(trial.n_frames, bool), pct_cycle=np.linspace(0, 60, trial.n_frames),
                                   pct_stance=np.linspace(0, 100, trial.n_frames)))
    return targets


KNEE = Strength("strength:knee_crossing", "scale", 0.3, 2.0, 1.0, group="knee_crossing")
ANKLE = Strength("strength:ankle_crossing", "scale", 0.3, 2.0, 1.0, group="ankle_crossing")


def test_two_indistinguishable_effects_are_reported_together():
    """Planted bug caught: a verdict that names only the top effect when another explains the
    measured quantities exactly as well (here the same muscles under a second name, as when an
    anatomical group coincides with a moment-arm group), or that calls such a verdict identifiable."""
    alias = Strength("strength:alias_of_knee", "scale", 0.3, 2.0, 1.0, group="knee_crossing")
    res = diagnose(_planted_targets(KNEE, 0.7), [KNEE, alias, ANKLE], pairs=0, bootstrap=50)
    assert set(res["verdict_effects"]) == {"strength:knee_crossing", "strength:alias_of_knee"}
    assert res["identifiable"] is False and "indistinguishable" in res["verdict_text"]
    assert res["verdict"] in res["verdict_effects"]
    supports = {r["effect"]: r["support"] for r in res["ranking"]}
    assert abs(supports["strength:knee_crossing"] - supports["strength:alias_of_knee"]) < 1e-9  # ties share
    assert supports["strength:ankle_crossing"] < 0.05


def test_a_distinguishable_effect_is_identifiable_with_high_support():
    """Planted bug caught: support not computed from the effect's own refit (every effect 1/E), or a
    rule that ties effects whose gaps differ."""
    res = diagnose(_planted_targets(KNEE, 0.7), [KNEE, ANKLE], pairs=0, bootstrap=50)
    assert res["verdict"] == "strength:knee_crossing" and res["identifiable"] is True
    assert res["verdict_effects"] == ["strength:knee_crossing"]
    top = next(r for r in res["ranking"] if r["effect"] == "strength:knee_crossing")
    assert top["support"] > 0.9 and top["shrink_pct_ci"][0] > 50
    assert abs(res["verdict_params"]["scale"] - 0.7) < 0.03 and res["verdict_at_edge"] == {"scale": None}


def test_effects_stay_ranked_when_the_verdict_is_none():
    """Planted bug caught: the ranking emptied (or shrinks dropped) when nothing is credible."""
    res = diagnose(_planted_targets(KNEE, 1.0), [KNEE, ANKLE], pairs=0, bootstrap=20)
    assert res["verdict"] == "none" and res["verdict_effects"] == []
    assert {r["effect"] for r in res["ranking"]} == {"strength:knee_crossing", "strength:ankle_crossing"}
    assert all("shrink_pct" in r and "support" in r for r in res["ranking"])
    assert {r["effect"] for r in res["ranking_physical"]} == {"strength:knee_crossing", "strength:ankle_crossing"}


def test_a_fit_at_the_range_edge_is_flagged():
    """Planted bug caught: a value pinned at the range end reported as an ordinary fit (no flag),
    or a flag on an interior fit."""
    low = Strength("strength:knee_crossing", "scale", 0.5, 2.0, 1.0, group="knee_crossing")
    res = diagnose(_planted_targets(KNEE, 0.3), [low, ANKLE], pairs=0, bootstrap=10)
    row = next(r for r in res["ranking"] if r["effect"] == "strength:knee_crossing")
    assert row["at_edge"] == {"scale": "low"} and abs(row["params"]["scale"] - 0.5) < 1e-9


class _Bowl(Strength):
    """A fake objective effect whose loads are the measurement plus (alpha - 300)^2 scaled: the fit
    lies at alpha = 300, beyond the initial range 0-50."""

    def simulate(self, ctx, values):
        from mcmc_coord.diagnosis.effects import Simulation

        base = KNEE.simulate(ctx, np.array([1.0]))
        bump = ((np.asarray(values, float) - 300.0) / 300.0) ** 2
        return Simulation({k: v + 200.0 * bump[:, None] for k, v in base.loads.items()},
                          np.repeat(base.activations, len(values), axis=0))


def test_the_penalty_range_widens_until_the_fit_turns():
    """Planted bug caught: a range that is never widened leaves the fit at 50 (the old
    contact-force penalty cap) instead of finding where the gap turns."""
    targets = _planted_targets(KNEE, 1.0)  # the measurement is the bowl's minimum
    bowl = _Bowl("jcf_penalty", "alpha", 0.0, 50.0, 0.0, kind="objective", max_high=3200.0, group="knee_crossing")
    res = diagnose(targets, [bowl], pairs=0, bootstrap=10)
    row = res["ranking"][0]
    assert row["range"]["alpha"][1] == 800.0 and abs(row["params"]["alpha"] - 300.0) < 20
    assert row["at_edge"] == {"alpha": None}


# --- the batched machinery: memo, workers, bootstrap --------------------------------------------

def _effects_of_every_structure():
    from mcmc_coord.diagnosis.effects import CostExponent, JcfPenalty, PassiveForce

    return [KNEE, ANKLE, CostExponent("cost_exponent", "p", 1.5, 4.0, 2.0, kind="objective"),
            JcfPenalty("jcf_penalty", "alpha", 0.0, 50.0, 0.0, batched=False, kind="objective", max_high=3200.0),
            PassiveForce("passive_force", "scale", 0.0, 3.0, 1.0, batched=False)]


def test_a_grid_solved_as_one_batch_equals_its_points_solved_alone():
    """Each effect's grid in one batch, then every point alone on the same trial (through its
    memo), against every point on a fresh trial. Planted bugs caught: a grid point's scale shifted
    in the batched path (``Strength.factors`` with its rows rolled by one); a memo key without the
    values (a point alone would get the whole grid back)."""
    from mcmc_coord.solve.frame import IRLS_TOL

    trial = synthetic_trial(frames=8, per_leg=6, seed=4)
    trial.joints = ("hip_l", "knee_l", "ankle_l")
    trial.reaction_base = np.abs(trial.reaction_base[:, :1]).repeat(3, axis=1) + 500.0
    trial.reaction_map = 20 * np.abs(trial.reaction_map[:, :1]).repeat(3, axis=1)
    for eff in _effects_of_every_structure():
        values = eff.grid(5)
        ctx = TrialContext(trial)
        grid = eff.simulate(ctx, values)
        for g, v in enumerate(values):
            alone_memo = eff.simulate(ctx, np.array([v]))
            alone_fresh = eff.simulate(TrialContext(trial), np.array([v]))
            # the same problem; round-off differs (BLAS tiles rows by batch), and the cost exponent's
            # reweighting stops when the whole batch moves less than IRLS_TOL
            tol = 1e3 * IRLS_TOL if eff.name == "cost_exponent" else 1e-10
            for sim in (alone_memo, alone_fresh):
                assert sim.activations.shape[0] == 1
                np.testing.assert_allclose(grid.activations[g], sim.activations[0], rtol=0, atol=tol)
                for k in grid.loads:
                    np.testing.assert_allclose(grid.loads[k][g], sim.loads[k][0], rtol=tol)
        assert eff.simulate(ctx, values) is grid or not eff.batched  # a repeat is looked up, not re-solved


def _strip(res):
    """The result without its wall times (at any depth: the pair search keeps its own)."""
    if isinstance(res, dict):
        return {k: _strip(v) for k, v in res.items() if k != "seconds"}
    if isinstance(res, list):
        return [_strip(v) for v in res]
    return res


def test_solves_run_ahead_in_workers_give_the_serial_result_exactly():
    """Workers solve the grids and sparse fit ahead of the serial pass; every number must be
    the serial one bit for bit. Planted bug caught: a worker solving another trial than the one its
    results are filed under (``prefetch._solves`` on trial 0 for every trial)."""
    effects = _effects_of_every_structure()
    serial = diagnose(_planted_targets(KNEE, 0.7), effects, pairs=2, bootstrap=20, sparse=True, workers=1)
    ahead = diagnose(_planted_targets(KNEE, 0.7), effects, pairs=2, bootstrap=20, sparse=True, workers=2)
    assert repr(_strip(serial)) == repr(_strip(ahead))
    assert serial["pair_search"]["pairs"] and serial["sparse_strength"]["steps"]


def test_bootstrap_of_all_effects_at_once_equals_each_effect_alone():
    """Planted bugs caught: the stacked grids split at the wrong rows (an effect's minimum taken over
    a neighbour's grid points); a one-point grid stacked with the others (numpy sums one row in
    another order: 1 ulp)."""
    from mcmc_coord.diagnosis.engine import _replicates, bootstrap_gaps_many

    rng = np.random.default_rng(3)
    errors = {name: [rng.random((G, F)) ** 2 for F in (30, 41)] for name, G in (("a", 5), ("b", 25), ("c", 1), ("d", 200))}
    errors["b"][1][3, 7] = np.nan  # a missing frame
    reps = _replicates([30, 41], 40, seed=1)
    many = bootstrap_gaps_many(errors, reps)
    for name, errs in errors.items():
        alone = np.array([np.nanmin(np.mean([np.sqrt(np.nanmean(errs[t][:, idx], axis=1)) for t, idx in rep], axis=0))
                          for rep in reps])
        assert many[name].tobytes() == alone.tobytes()


def test_a_strength_groups_muscles_are_found_once_per_trial_and_are_that_trials():
    """``Strength.factors`` reads the group's muscles from a memo per trial object: the factors
    equal the groups found afresh, for each of two trials whose groups differ, and the memo goes
    with its trial. Planted bug caught: the memo keyed by the group alone (the second trial would
    get the first's muscles)."""
    import gc

    from mcmc_coord.diagnosis import effects as diag_effects
    from mcmc_coord.effects import all_groups

    a, b = synthetic_trial(frames=4, per_leg=6, seed=1), synthetic_trial(frames=4, per_leg=6, seed=2)
    assert all_groups(a)["knee_crossing"] != all_groups(b)["knee_crossing"]
    for trial in (a, b, a):
        members = set(all_groups(trial)["knee_crossing"])
        expected = np.where([m in members for m in trial.muscles], 0.6, 1.0)
        assert np.array_equal(KNEE.factors(trial, np.array([0.6]))[0], expected)
    assert id(a) in diag_effects._GROUPS
    key = id(a)
    del a, trial
    gc.collect()
    assert key not in diag_effects._GROUPS
