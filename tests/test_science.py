"""The papers' options against cases with a known answer (each test names the planted bug it catches).

Pair constraints and the contact-force objective (fast path vs qpsolvers), metric definitions,
repeated-measures statistics, reserve filtering of bands, stance peaks, calibrated
configurations and the EMG cohort tables.
"""

import numpy as np
import pytest

from mcmc_coord.analysis.bands import Bands, filter_reserves, reserve_dependence
from mcmc_coord.curves import stance_peaks
from mcmc_coord.metrics import peak_errors, r2_correlation, r2_determination, rmse
from mcmc_coord.stats import bonferroni_posthoc, rm_anova
from mcmc_coord.config import load_config
from mcmc_coord.emg import pair_ties
from mcmc_coord.errors import ConfigError
from mcmc_coord.solve import ContactTerm, SOProblem, Ties, simulate

from conftest import CONFIGS


def _weights(trial, n=2, seed=3):
    w = np.random.default_rng(seed).choice([1.0, 10.0, 100.0], size=(n, trial.n_muscles))
    w[0] = 1.0
    return w


def _ties(trial, ratio=0.7):
    i, j = trial.muscles.index("gasmed_l"), trial.muscles.index("gaslat_l")
    k, l = trial.muscles.index("vasmed_l"), trial.muscles.index("vaslat_l")
    r = np.column_stack([np.full(trial.n_frames, ratio), np.ones(trial.n_frames)])
    r[:5, 0] = np.nan  # pair 0 free in the first frames
    return Ties(np.array([i, k]), np.array([j, l]), r), (i, j, k, l)


def test_ratio_and_equal_pairs_hold_and_the_fast_path_equals_qpsolvers(uhlrich):
    """Planted bugs: the merged weight w_i rho + w_j instead of w_i rho^2 + w_j, or the merged
    bounds not intersected (both make the fast path differ from the explicit equality QP); the
    tie not written back to the first muscle (the pair would not hold)."""
    ties, (i, j, k, l) = _ties(uhlrich)
    w = _weights(uhlrich)
    fast = simulate(uhlrich, SOProblem(w, ties=ties))
    slow = simulate(uhlrich, SOProblem(w, ties=ties, backend="qp"))
    a = fast.solution.activations
    assert np.abs(a[:, 5:, i] - 0.7 * a[:, 5:, j]).max() < 1e-9
    assert np.abs(a[:, :, k] - a[:, :, l]).max() < 1e-9
    assert fast.is_optimal() and fast.solution.info["qp_fallbacks"] == 0
    assert np.abs(a - slow.solution.activations).max() < 1e-6
    free = simulate(uhlrich, SOProblem(w))  # the constraint does something
    assert np.abs(free.solution.activations[:, :, k] - free.solution.activations[:, :, l]).max() > 1e-3


def test_emg_ratio_pairs_take_the_emg_ratio_and_drop_quiet_frames():
    """``[m1, m2, "emg"]`` gives rho = EMG1/EMG2 per frame, NaN where EMG1 + EMG2 <= threshold or
    one is zero. Planted bugs: the MATLAB fraction EMG1/(EMG1+EMG2) used as the ratio; the
    threshold ignored."""
    muscles = ("a_l", "b_l", "c_l", "d_l")
    emg = np.array([[0.2, 0.1, np.nan, np.nan], [0.05, 0.05, np.nan, np.nan], [0.3, 0.0, np.nan, np.nan]])
    ties = pair_ties([("a_l", "b_l", "emg")], [("c_l", "d_l")], muscles, emg, threshold=0.15)
    np.testing.assert_allclose(ties.ratio[:, 0], [2.0, np.nan, np.nan])
    np.testing.assert_allclose(ties.ratio[:, 1], [1.0, 1.0, 1.0])
    assert list(ties.first) == [0, 2] and list(ties.second) == [1, 3]


def test_pair_configuration_is_validated():
    base = CONFIGS / "uhlrich2022_sub1.toml"
    ok = load_config(base, {"emg.ratio_pairs": [["gasmed_l", "gaslat_l", "emg"]], "emg.equal_pairs": [["vasmed_l", "vaslat_l"]]})
    assert ok.emg.ratio_pairs == (("gasmed_l", "gaslat_l", "emg"),)
    for bad in ({"emg.ratio_pairs": [["gasmed_l", "gaslat_l", -1.0]]}, {"emg.ratio_pairs": [["gasmed_l", "gaslat_l"]]},
                {"emg.equal_pairs": [["vasmed_l", "vasmed_l"]]},
                {"emg.ratio_pairs": [["gasmed_l", "glmax1_l", "emg"]]},  # glmax1 has no EMG channel
                {"emg.equal_pairs": [["vasmed_l", "vaslat_l"], ["vaslat_l", "recfem_l"]]}):
        with pytest.raises(ConfigError):
            load_config(base, bad)


def test_contact_term_alpha_zero_is_plain_so_and_linear_lowers_the_peak_hip_force(uhlrich):
    """Planted bugs: alpha = 0 still adding the term (or changing the path); the linear term's
    gradient with the wrong sign (it would raise the hip force)."""
    w = _weights(uhlrich, 3)
    base = simulate(uhlrich, SOProblem(w))
    zero = simulate(uhlrich, SOProblem(w, contact=ContactTerm("hip_l", "linear", 0.0)))
    np.testing.assert_array_equal(zero.solution.activations, base.solution.activations)
    hip = uhlrich.joints.index("hip_l")
    lin = simulate(uhlrich, SOProblem(w, contact=ContactTerm("hip_l", "linear", 1.0)))
    assert lin.is_optimal()
    peak0 = base.loads.in_body_weights()[:, :, hip].max(axis=1)
    peak1 = lin.loads.in_body_weights()[:, :, hip].max(axis=1)
    assert np.all(peak1 < peak0 - 0.01)


@pytest.mark.parametrize("form", ["squared", "linear"])
def test_contact_term_fast_path_equals_qpsolvers(uhlrich, form):
    """The squared term as three extra Newton rows, the linear one by iterative linearisation,
    both against qpsolvers (dense Hessian term / the same linearisation with osqp), and the
    linear optimum against the exact objective. Planted bugs: the extra rows' weight alpha/BW
    instead of alpha/BW^2; Geff without the reserve correction G_r MA^T; stopping the
    linearisation after one step."""
    w = _weights(uhlrich, 1)
    term = ContactTerm("hip_l", form, 2.0)
    fast = simulate(uhlrich, SOProblem(w, contact=term))
    slow = simulate(uhlrich, SOProblem(w, contact=term, backend="qp"))
    assert fast.is_optimal()
    assert np.abs(fast.solution.activations - slow.solution.activations).max() < 1e-5
    if form == "linear":  # frame 0's problem depends on nothing earlier: compare the exact objective
        from mcmc_coord.solve.terms import ContactTerm as CT
        from mcmc_coord.solve.structure import frame_capacity

        geff, c0 = CT("hip_l").maps(uhlrich)
        cap, passive = frame_capacity(uhlrich, 0, np.full((1, uhlrich.n_muscles), uhlrich.initial_activation))
        sol = fast.solution

        def cost(a, r):
            force = c0[0] + geff[0] @ (cap[0] * a + passive[0])
            return (w[0] * a ** 2).sum() + (r ** 2).sum() + 2.0 * np.linalg.norm(force) / uhlrich.body_weight_n

        a0, r0 = sol.activations[0, 0], sol.reserves[0, 0]
        best = cost(a0, r0)
        rng = np.random.default_rng(0)
        MA, s = uhlrich.moment_arms[0], uhlrich.reserve_strength
        for _ in range(50):  # feasible perturbations (reserves absorb the moment change) never do better
            da = rng.normal(0, 1e-3, a0.size)
            a1 = np.clip(a0 + da, 0, 1)
            r1 = r0 - ((cap[0] * (a1 - a0)) @ MA) / s
            assert cost(a1, r1) >= best - 1e-9


def test_r2_definitions_on_a_hand_computed_curve():
    """measured 1,2,3,4 vs predicted 2,3,4,5 (offset by one): r^2 = 1 (same shape) but
    1 - SS_res/SS_tot = 1 - 4/5 = 0.2. Planted bugs: the two definitions swapped; r instead of r^2
    (predicted 4,3,2,1 has r = -1, r^2 = 1)."""
    m, p = np.array([1.0, 2, 3, 4]), np.array([2.0, 3, 4, 5])
    assert r2_correlation(m, p) == pytest.approx(1.0)
    assert r2_determination(m, p) == pytest.approx(0.2)
    assert r2_correlation(m, m[::-1]) == pytest.approx(1.0)
    assert r2_determination(m, m[::-1]) == pytest.approx(1 - 20 / 5)
    assert rmse(m, p) == pytest.approx(1.0)
    assert rmse(m, np.array([1.0, 2, 3, 8]), mask=np.array([1, 1, 1, 0], bool)) == pytest.approx(0.0)
    grf = np.array([100, 800, 500, 300, 500, 800, 100.0])  # GRF peaks at points 1 and 5: the windows 0-2, 4-6
    pk = peak_errors(np.array([0, 3, 1, 0, 2, 5, 1.0]), np.array([0, 1, 4, 0, 2, 6, 1.0]), grf)
    assert pk["peak1"]["abs_error"] == pytest.approx(1.0) and pk["peak1"]["timing_error_points"] == 1
    assert pk["peak2"]["abs_error"] == pytest.approx(1.0) and pk["peak2"]["rel_error_pct"] == pytest.approx(20.0)
    assert peak_errors(np.array([0, 3, 0, 5.0]), np.array([0, 2, 0, 4.0]),
                       np.array([100, 800, 300, 800.0]))["peak1"]["abs_error"] == pytest.approx(1.0)  # |2 - 3|


def test_rm_anova_equals_the_paired_t_test_for_two_conditions_and_bonferroni_multiplies():
    """Known identity: with k = 2 the one-way RM-ANOVA F equals the paired t squared, same p.
    Planted bugs: error df (n - 1) instead of (k - 1)(n - 1); the subject sum of squares not
    removed; Bonferroni not applied."""
    from scipy.stats import ttest_rel

    y = np.array([[45, 50, 55], [42, 42, 45], [36, 41, 43], [39, 35, 40], [51, 55, 59], [44, 49, 56.0]])
    two = rm_anova(y[:, :2], units="subjects")
    t = ttest_rel(y[:, 0], y[:, 1])
    assert two["F"] == pytest.approx(t.statistic ** 2) and two["p"] == pytest.approx(t.pvalue)
    three = rm_anova(y, units="subjects")
    assert three["df"] == [2, 10]
    # by hand: condition means 42.83, 45.33, 49.67; SS_cond = 6 * sum((m - 45.94)^2) = 143.44
    assert three["ss"]["conditions"] == pytest.approx(143.444, abs=1e-3)
    assert three["F"] == pytest.approx(12.534, abs=1e-3)
    post = bonferroni_posthoc(y, units="subjects")
    raw = ttest_rel(y[:, 0], y[:, 2]).pvalue
    assert post[1]["p_bonferroni"] == pytest.approx(min(1.0, 3 * raw))


def _bands(n=40, seed=0):
    rng = np.random.default_rng(seed)
    pct = np.linspace(0, 1, 101)
    curves = {k: 2 + np.sin(np.pi * pct)[None] * rng.uniform(0.5, 1.5, (n, 1)) for k in ("hip", "knee", "ankle")}
    reserve = rng.uniform(0, 0.5, (n, 101))
    return Bands("t", "unconstrained", "l", 800.0, (0.0, 1.0), {"hip": "hip_l", "knee": "walker_knee_l", "ankle": "ankle_l"},
                 np.arange(n), curves, np.sin(np.pi * pct) * 1.1, np.ones((n, 3)), ("a", "b", "c"), {}, reserve)


def test_reserve_filter_removes_exactly_the_planted_samples():
    """Plant reserves above 1 N.m in samples 3, 7 and 11 (at one stance point each) and in the
    reference: the filter removes 3, 7 and 11, keeps the reference and says it was flagged.
    Planted bugs: a filter on the mean instead of the max over stance; dropping the reference;
    a threshold compared with >= on the wrong side."""
    b = _bands()
    for s, point in ((3, 10), (7, 50), (11, 100), (0, 20)):
        b.reserve[s, point] = 2.5
    b.reserve[5, :] = 1.0  # exactly at the threshold: kept
    kept = filter_reserves(b, 1.0)
    assert sorted(set(b.samples) - set(kept.samples)) == [3, 7, 11]
    dep = reserve_dependence(b, 1.0)
    assert dep["flagged_samples"] == 4 and dep["reference_flagged"] and dep["points_with_flagged_samples"] == 4
    assert set(dep["bandwidth_mean_bw"]) == {"hip", "knee", "ankle"}


def test_hip_contact_peaks_are_found_in_stance():
    """A curve whose largest values lie in the swing padding: the peaks are the maxima around the
    GRF peaks of stance (GRF > 20 N). Planted bug: one maximum over the whole window."""
    grf = np.array([0, 0, 30, 600, 800, 700, 650, 800, 600, 30, 0, 0.0])
    hjcf = np.array([9, 9, 1, 3.5, 4, 3, 2, 3.8, 3, 1, 9, 9.0])
    pk = stance_peaks(hjcf, grf)
    assert (pk["peak1"], pk["peak2"]) == (4.0, 3.8)
    assert pk["frame1"] == 4 and pk["frame2"] == 7


def test_mode_metrics_hip_peaks_lie_in_stance(uhlrich):
    from mcmc_coord.emg_modes import mode_metrics, static_optimisation

    m = mode_metrics(uhlrich, static_optimisation(uhlrich), None)
    grf = uhlrich.grf_vertical[:, 0]
    for k in ("time1_s", "time2_s"):
        f = int(np.argmin(np.abs(uhlrich.time - m["contact_peaks_bw"]["hip_l"][k])))
        assert grf[f] > 20.0
    assert m["contact_peaks_bw"]["hip_l"]["peak1"] <= m["peak_contact_bw"]["hip_l"] + 1e-12
    assert "r2_corr" in m["moments"]["hip_flexion_l"]


def test_calibrated_configuration_runs_with_its_strengths(uhlrich, tmp_path, cache_dir):
    """A configuration written as ``calibrate --write-config`` writes it, with a planted factor
    1.5 on the soleus: the run's forces are those of the solver with that factor (exactly), and
    the EMG-driven forces scale by exactly 1.5. Planted bugs: [calibrated] read but not passed to
    the chunks; the factor applied to capacity but not to passive force."""
    from mcmc_coord import api
    from mcmc_coord.calibration import CalibrationReport, CalibrationResult
    from mcmc_coord.workflows.calibrate import calibrated_config_text
    from mcmc_coord.emg_modes import emg_driven
    from mcmc_coord.store import read_results

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    res = CalibrationResult(("soleus_l",), {"soleus_l": 1.5}, {"shape": -0.2, "c1": -0.6, "c2": -0.4}, 1.0, 0.5, 10, 1.0)
    text = calibrated_config_text(cfg, CalibrationReport(res, ["s1"], {}, "minMoments", "emg_hybrid"))
    path = tmp_path / "cal.toml"
    path.write_text(text)
    cal = load_config(path)
    assert cal.calibrated.strength == {"soleus_l": 1.5} and cal.emg.activation_dynamics and cal.emg.c1 == -0.6
    out = tmp_path / "run"
    api.run(path, out, overrides={"run.samples": 3, "run.chunk_size": 3}, cache=cache_dir)
    table = read_results(out, columns=["sample", "frame", "force_soleus_l", "force_vasmed_l"]).to_pandas()
    table = table.sort_values(["sample", "frame"])
    from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles

    sampled = leg_muscles(uhlrich.muscles, uhlrich.leg)
    w = expand_weights(uhlrich.muscles, sampled, IIDSampler(len(sampled), cal.run.levels, cal.run.seed).draw(3))
    factors = np.ones(uhlrich.n_muscles)
    factors[uhlrich.muscles.index("soleus_l")] = 1.5
    ref = simulate(uhlrich, SOProblem(w, strength=np.broadcast_to(factors, w.shape)))
    sol_idx = uhlrich.muscles.index("soleus_l")
    np.testing.assert_allclose(table["force_soleus_l"].to_numpy().reshape(3, -1),
                               ref.solution.forces[:, :, sol_idx].astype(np.float32), rtol=1e-6)
    emg = np.full((uhlrich.n_frames, uhlrich.n_muscles), 0.3)
    f1 = emg_driven(uhlrich, emg).forces
    f15 = emg_driven(uhlrich, emg, factors[None]).forces
    np.testing.assert_allclose(f15[..., sol_idx], 1.5 * f1[..., sol_idx], rtol=1e-12)
    np.testing.assert_array_equal(np.delete(f15, sol_idx, -1), np.delete(f1, sol_idx, -1))


def test_emg_cohort_tables_star_and_test_across_units():
    """Table 1 stars a unit only when the within-unit Wilcoxon says EMG-constrained is larger;
    the across-unit test pairs each unit's two conditions. Planted bugs: a star for significant
    decreases; the across-unit test unpaired."""
    from mcmc_coord.analysis.cohorts import Cohort, emg_cohort_tables, emg_markdown

    def comp(p, larger, ratio):
        return {"samples": 100, "rad_knee_pct": {"increase": {"mean": 5.0, "sd": 1.0, "n": 60},
                                                  "decrease": {"mean": 2.0, "sd": 1.0, "n": 40}, "mean": 2.2},
                "wilcoxon_knee_area": {"p": p, "constrained_larger": larger, "verdict": "tested"},
                "bandwidth_ratio": {"hip": ratio, "knee": ratio, "ankle": ratio},
                "bandwidth_ratio_between_peaks": {"hip": ratio, "knee": ratio, "ankle": ratio}}

    units = [f"s@{k}" for k in range(6)]
    comps = {u: comp(0.01 if k % 2 else 0.5, k != 3, 0.5 + 0.05 * k) for k, u in enumerate(units)}
    summaries = {u: {"unconstrained": {"table3_stance": {j: {"mean": 3.0 + k} for j in ("hip", "knee", "ankle")}},
                     "emg_constrained": {"table3_stance": {j: {"mean": 1.5 + k} for j in ("hip", "knee", "ankle")}}}
                 for k, u in enumerate(units)}
    cohort = Cohort("c", {"g": ("s",)}, conditions=("unconstrained", "emg_constrained"))
    out = emg_cohort_tables(cohort, comps, summaries, {u: "ds/s" for u in units}, {"g": units})
    assert [out["table1"][u]["star"] for u in units] == [False, True, False, False, False, True]
    knee = out["across_units"]["knee_stance_bw"]
    assert knee["test"] == "Wilcoxon signed-rank" and knee["p"] == pytest.approx(0.03125)
    assert "one person" in out["scope"] and out["subjects"] == 1
    assert "Table 1" in emg_markdown(out)


def test_shipped_emg_cohort_expands_uhlrich_strides(data_dir):
    from mcmc_coord.workflows.cohort import expand_members
    from mcmc_coord.analysis.cohorts import load_cohort

    c = load_cohort(CONFIGS / "cohorts" / "emg_strides.toml")
    assert c.emg and c.strides == {"uhlrich2022_sub1": 6} and not c.compare_groups
    units = expand_members(c, CONFIGS, samples=10)
    names = [u for u, _ in units["uhlrich2022_sub1_strides"]]
    assert len(names) == 6 and all(n.startswith("uhlrich2022_sub1@") for n in names)
    assert [u for u, _ in units["moco"]] == ["rajagopal2016_moco"]
    assert units["moco"][0][1].emg.channels  # the Moco config maps its 10 channels


def test_amiri_bull_strength_config_is_labelled_as_the_papers_reductions():
    cfg = load_config(CONFIGS / "uhlrich2022_sub1_amiri_bull_2022_strength.toml")
    assert cfg.effects.strength == {"ankle_muscles": 0.70, "knee_muscles": 0.70, "hip_adductor_muscles": 0.75,
                                    "hip_extensor_muscles": 0.75, "hip_abductor_muscles": 0.50}  # the paper's groups
    text = (CONFIGS / "uhlrich2022_sub1_simulated_ageing.toml").read_text()
    assert "NOT the reductions that paper applied" in text


def test_diagnosis_starts_from_the_calibrated_model_and_refuses_an_objective_term():
    """``[calibrated] strength`` in a diagnosed configuration: the diagnosis' trial solves as the
    run's solver with those strengths does (so every effect is fitted on top of the calibrated
    model); an ``[objective]`` contact term, which the diagnosis fits itself, is refused before
    any OpenSim work. Planted bugs: the calibrated factors not applied; passive force not scaled."""
    from mcmc_coord.config import config_from_dict
    from mcmc_coord.workflows.diagnose import calibrated_trial, diagnosis_targets

    from synthetic import synthetic_trial

    trial = synthetic_trial()
    raw = {"name": "cal", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                    "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                    "external_loads": "x.xml"},
           "calibrated": {"strength": {"m1_l": 1.5, "m3_l": 0.7}}}
    cal = calibrated_trial(config_from_dict(raw, "cal"), trial)
    factors = np.ones(trial.n_muscles)
    factors[[trial.muscles.index("m1_l"), trial.muscles.index("m3_l")]] = (1.5, 0.7)
    w = 10.0 ** np.random.default_rng(5).integers(0, 3, (3, trial.n_muscles))
    direct = simulate(trial, SOProblem(w, strength=np.broadcast_to(factors, w.shape)))
    scaled = simulate(cal, SOProblem(w))
    np.testing.assert_allclose(scaled.solution.forces, direct.solution.forces, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(scaled.loads.resultant, direct.loads.resultant, rtol=1e-7, atol=1e-6)
    assert np.abs(simulate(trial, SOProblem(w)).solution.forces - direct.solution.forces).max() > 1.0

    with_term = config_from_dict({**raw, "objective": {"contact": {"alpha": 1.0}}}, "obj")
    with pytest.raises(ConfigError, match="jcf_penalty"):
        diagnosis_targets([with_term], "emg")
