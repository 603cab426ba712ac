"""The one peak finder (``curves.stance_peaks``) and the honest statistics
(``stats``) on inputs whose answers are known by construction or by hand."""
import numpy as np
import pytest

from mcmc_coord.curves import grf_peaks, stance_peaks
from mcmc_coord.stats import bonferroni_posthoc, cohens_dz, describe, paired_test, pointwise_one_sample_t, rank_biserial_paired, rm_anova, rm_anova_with_posthoc, significant, unpaired_test

# a 0.8 s window at 100 Hz; the analysed foot is on the ground on frames 10-69 (60 frames)
FRAMES = np.arange(81)
ON, OFF = 10, 69
TRUE1, TRUE2 = 23, 56  # the contact force's loading-response and push-off peaks
SPIKE = 12  # the heel-strike transient, 0.02 s after foot contact


def _bump(centre, width):
    return np.exp(-((FRAMES - centre) / width) ** 2)


def synthetic_stance():
    """Vertical GRF (N): M-shaped, peaks at frames 25 and 54, with its own small impact transient
    at frame 12; contact force (BW): true peaks 4.0 at frame 23 and 5.0 at frame 56, a heel-strike
    spike of 6.0 at frame 12 (larger than either true peak) and 8 BW in the swing padding."""
    stance = (FRAMES >= ON) & (FRAMES <= OFF)
    grf = np.where(stance, 100 + 700 * _bump(25, 6) + 700 * _bump(54, 6) + 300 * _bump(SPIKE, 1.0), 0.0)
    jcf = 1.0 + 3.0 * _bump(TRUE1, 4) + 4.0 * _bump(TRUE2, 4) + 5.0 * _bump(SPIKE, 0.7)
    jcf = np.where(stance, jcf, 8.0)
    return grf, jcf


def test_the_peak_finder_picks_the_true_peaks_not_the_heel_strike_transient():
    """Peak 1 and 2 are the contact force's maxima around the two vertical-GRF peaks: frames 23
    and 56, not the heel-strike spike at frame 12 (0.02 s after contact) nor the swing padding;
    per row of a batch as for one curve. Planted bugs, each fails here: a peak-1 window that
    starts at foot contact (finds the spike); maxima of the halves of stance (the spike);
    one maximum over the window (the swing); GRF peaks from the whole window's halves."""
    grf, jcf = synthetic_stance()
    assert grf_peaks(grf, np.arange(ON, OFF + 1)) == (25, 54)
    pk = stance_peaks(jcf, grf)
    assert (int(pk["frame1"]), int(pk["frame2"])) == (TRUE1, TRUE2)
    assert pk["peak1"] == jcf[TRUE1] and pk["peak2"] == jcf[TRUE2]
    assert pk["peak1"] < jcf[SPIKE]  # the spike is the larger value: only the window keeps it out
    assert pk["stance_frames"] == (ON, OFF) and pk["grf_frames"] == (25, 54)
    (a1, b1), (a2, b2) = pk["windows"]
    assert ON + 2 < a1 <= TRUE1 <= b1 < a2 <= TRUE2 <= b2 <= OFF
    batch = np.vstack([jcf, 2.0 * jcf, jcf + 4.0 * _bump(30, 1.0)])  # row 2: its peak 1 moves to frame 30
    pb = stance_peaks(batch, grf)
    np.testing.assert_array_equal(pb["frame1"], [TRUE1, TRUE1, 30])
    np.testing.assert_array_equal(pb["frame2"], [TRUE2] * 3)
    np.testing.assert_allclose(pb["peak2"], [jcf[TRUE2], 2 * jcf[TRUE2], batch[2, TRUE2]])


def test_modes_and_diagnosis_peaks_come_from_the_same_finder():
    """The diagnosis' gap metrics and the curve metrics find the same frames as ``stance_peaks``
    on the synthetic stance (a copy with its own halves would pick the spike)."""
    from mcmc_coord.metrics import peak_errors
    from mcmc_coord.diagnosis.gap import gap_metrics

    grf, jcf = synthetic_stance()
    on = slice(ON, OFF + 1)
    pct = np.linspace(0, 100, FRAMES.size)
    m = gap_metrics(jcf[on] * 700, jcf[on] * 700, 700.0, pct[on], grf[on])
    assert [p["measured"] for p in m["peaks"]] == pytest.approx([jcf[TRUE1] * 700, jcf[TRUE2] * 700])
    pe = peak_errors(jcf, 1.1 * jcf, grf)
    assert pe["peak1"]["measured"] == jcf[TRUE1] and pe["peak1"]["rel_error_pct"] == pytest.approx(10.0)


def test_a_two_stride_test_is_refused_and_never_starred():
    """The calibration's held-out statistics over 2 strides (strides 6, calibrate on 4): every
    RM-ANOVA is refused (no p, no post-hoc), labelled as strides of one subject, and the output
    says why. 4 pairs are refused, 5 are tested. Planted bug: the minimum at 2 units (the old
    rule) makes these tests, with p = 0.0 for the hand-made difference."""
    from mcmc_coord.calibration import held_out_statistics
    from mcmc_coord.emg_modes import MODES

    def metrics(r2, p1, p2):
        return {"moments": {"hip_flexion_l": {"r2": r2}}, "contact_peaks_bw": {"walker_knee_l": {"peak1": p1, "peak2": p2}}}

    held = {f"s{k}": {m: {"before": metrics(0.9 + 0.01 * k + 0.001 * j, 2.0 + k, 3.0),
                          "after": metrics(0.95 + 0.01 * k + 0.002 * j, 2.5 + k, 3.4)} for j, m in enumerate(MODES)}
            for k in range(2)}
    out = held_out_statistics(held, "knee", "l")
    tests = [t for group in ("across_modes", "across_calibrations") for per in out[group].values() for t in per.values()]
    assert len(tests) == 3 * (2 + len(MODES))
    for t in tests:
        assert t["verdict"].startswith("refused: 2 strides of one subject")
        assert np.isnan(t["p"]) and not significant(t) and "posthoc_bonferroni" not in t
        assert t["units"] == "strides of one subject"
    assert "refused" in out["note"] and "strides" in out["units"]
    d = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert paired_test(d[:4] + 1, d[:4], units="strides of one subject")["verdict"].startswith("refused: 4 strides")
    assert paired_test(d + [1, 1.1, 0.9, 1, 1.2], d, units="strides of one subject", method="t")["verdict"] == "tested"
    assert unpaired_test([1, 2, 3], [4, 5, 6, 7, 8], units="subjects")["verdict"].startswith("refused")
    assert "refused" in describe(rm_anova(np.ones((2, 2)) + [[0, 1], [0, 1.1]], units="strides of one subject"))


def test_differences_within_numerical_noise_are_flagged_not_tested():
    """Hip R^2 of 6 strides, 0.99999990-ish, 'calibrated' lower by 4.5e-8 +- 1e-9: far below the
    noise floor (1e-6 of the values), so no p and no star, though a t-test would call it
    p < 1e-6. The same design with a difference of 1e-3 is tested and significant. Planted bug:
    a zero noise floor lets the 4.5e-8 difference through as significant."""
    rng = np.random.default_rng(1)
    before = 0.9999999 + rng.normal(0, 1e-8, 6)
    after = before - 4.5e-8 + rng.normal(0, 1e-9, 6)
    for t in (rm_anova(np.column_stack([before, after]), units="strides of one subject"),
              paired_test(after, before, units="strides of one subject", method="t"),
              paired_test(after, before, units="strides of one subject")):
        assert t["verdict"].startswith("flagged") and np.isnan(t["p"]) and not significant(t)
        assert abs(t["difference"]) == pytest.approx(4.5e-8, rel=0.1)  # the raw difference is still shown
    real = rm_anova_with_posthoc(np.column_stack([before, before - 1e-3 + rng.normal(0, 1e-4, 6)]),
                                 units="strides of one subject")
    assert real["verdict"] == "tested" and significant(real) and real["posthoc_bonferroni"][0]["verdict"] == "tested"
    x = np.full((8, 4), 1e-9)
    x[:, 2] = 1.0 + rng.normal(0, 0.1, 8)
    pw = pointwise_one_sample_t(x, units="trials")
    assert pw["flagged"].tolist() == [True, True, False, True] and np.isfinite(pw["p"][2])


def test_effect_sizes_match_the_hand_computation():
    """By hand. Wilcoxon, differences 1, -2, 3, 4, 5: ranks of |d| 1-5, T+ = 13, T- = 2,
    r = 11/15. Paired t, differences 1, 2, 3, 4, 6: mean 3.2, SD sqrt(14.8 / 4), d_z = 3.2 /
    sqrt(3.7) = 1.6636. Mann-Whitney, a = 6-10 vs b = 1, 2, 3, 4, 11: a wins 20 of 25 pairs,
    r = 2 x 20 / 25 - 1 = 0.6. RM-ANOVA: partial eta^2 = F df1 / (F df1 + df2). Planted bugs:
    r from T+ alone (13/15); d with the SD of a instead of the differences; eta^2 over SS_total."""
    b = np.zeros(5) + 10
    w = paired_test(b + [1, -2, 3, 4, 5], b, units="subjects")
    assert w["effect_size"] == pytest.approx(11 / 15) and w["effect_size_name"] == "rank-biserial r"
    assert np.isfinite(w["p"]) and w["statistic"] == pytest.approx(2.0)  # scipy's T = min(T+, T-)
    assert rank_biserial_paired([0, 1, -2, 3, 4, 5]) == pytest.approx(11 / 15)  # zero differences dropped
    t = paired_test(b + [1, 2, 3, 4, 6], b, units="subjects", method="t")
    assert t["effect_size"] == pytest.approx(3.2 / np.sqrt(3.7)) == pytest.approx(1.6636, abs=1e-4)
    assert t["difference"] == pytest.approx(3.2) and cohens_dz([1, 2, 3, 4, 6]) == t["effect_size"]
    mw = unpaired_test([6, 7, 8, 9, 10], [1, 2, 3, 4, 11], units="subjects")
    assert mw["statistic"] == 20.0 and mw["effect_size"] == pytest.approx(0.6) and mw["n_per_group"] == [5, 5]
    y = np.array([[45, 50, 55], [42, 42, 45], [36, 41, 43], [39, 35, 40], [51, 55, 59], [44, 49, 56.0]])
    a = rm_anova(y, units="subjects")
    assert a["effect_size"] == pytest.approx(a["F"] * 2 / (a["F"] * 2 + 10))
    assert a["effect_size"] == pytest.approx(a["ss"]["conditions"] / (a["ss"]["conditions"] + a["ss"]["error"]))
    for post in bonferroni_posthoc(y, units="subjects"):
        assert np.isfinite(post["effect_size"]) and np.isfinite(post["p"]) and post["effect_size_name"] == "Cohen's d_z"
    assert "rank-biserial r = 0.733" in describe(w) and "5 subjects" in describe(w)


def test_cohort_tests_label_strides_and_star_only_tested_results():
    """An EMG cohort of 6 strides of one person: the across-unit tests say 'strides of one
    subject'; a within-unit Wilcoxon that was refused is never starred, whatever its p."""
    from mcmc_coord.analysis.cohorts import Cohort, compare, emg_cohort_tables

    units = [f"s@{k}" for k in range(6)]
    comps = {u: {"samples": 100, "rad_knee_pct": {"increase": {"mean": 5.0, "sd": 1.0, "n": 60},
                                                  "decrease": {"mean": 2.0, "sd": 1.0, "n": 40}, "mean": 2.2},
                 "wilcoxon_knee_area": {"p": 0.001, "constrained_larger": True,
                                        "verdict": "tested" if k else "refused: 3 weight vectors"},
                 "bandwidth_ratio": {j: 0.5 for j in ("hip", "knee", "ankle")},
                 "bandwidth_ratio_between_peaks": {j: 0.5 for j in ("hip", "knee", "ankle")}}
             for k, u in enumerate(units)}
    summaries = {u: {"unconstrained": {"table3_stance": {j: {"mean": 3.0 + k} for j in ("hip", "knee", "ankle")}},
                     "emg_constrained": {"table3_stance": {j: {"mean": 1.5 + k} for j in ("hip", "knee", "ankle")}}}
                 for k, u in enumerate(units)}
    out = emg_cohort_tables(Cohort("c", {"g": ("s",)}, conditions=("unconstrained", "emg_constrained")),
                            comps, summaries, {u: "ds/s" for u in units}, {"g": units})
    assert [out["table1"][u]["star"] for u in units] == [False] + [True] * 5
    knee = out["across_units"]["knee_stance_bw"]
    assert knee["units"] == "strides of one subject" and knee["effect_size"] == pytest.approx(1.0)
    assert compare([1.0, 2.0], [3.0, 4.0], paired=False)["verdict"].startswith("refused: 2 subjects")


def test_calibration_minjcf_peak_is_the_finders_not_the_heel_strike_spike():
    """Eq. 4's peak term on a synthetic trial with an M-shaped GRF and a 50 kN knee reaction
    planted 1 frame after contact: the objective's peak is max(peak 1, peak 2) of
    ``stance_peaks`` on the same loads, far below the spike. Planted bug: the old maximum over
    every stance frame (returns the spike)."""
    import dataclasses

    from synthetic import synthetic_trial

    from mcmc_coord.calibration import CalibrationTrial, Objective
    from mcmc_coord.contact import joint_loads

    F = 30
    t = synthetic_trial(frames=F)
    s = np.linspace(0, 1, F)
    grf = 100 + 700 * np.exp(-((s - 0.25) / 0.1) ** 2) + 700 * np.exp(-((s - 0.75) / 0.1) ** 2)
    base = t.reaction_base.copy()
    base[1, 0, 3:] = 5e4 / np.sqrt(3)  # the left knee force (components 3-5), frame 1
    t = dataclasses.replace(t, grf_vertical=np.column_stack([grf, grf]), reaction_base=base)
    emg = np.full((F, t.n_muscles), 0.2)
    obj = Objective([CalibrationTrial(t, fixed_emg=emg)], ("m0_l",), mode="emg_driven", objective="minJCF")
    x = np.array([[1.0, 1.3]])
    _, peak = obj.parts(x)
    from mcmc_coord.emg_modes import emg_driven

    strength = np.ones((2, t.n_muscles))
    strength[:, 0] = x[0]
    res = emg_driven(t, np.broadcast_to(emg, (2, F, t.n_muscles)), strength)
    knee = joint_loads(t, res.actuator_forces()).resultant[:, :, 0]
    assert knee[:, 1].min() > 4e4 > 10 * peak.max()
    pk = stance_peaks(knee, grf)
    np.testing.assert_allclose(peak, np.maximum(pk["peak1"], pk["peak2"]), rtol=1e-12)


def test_diagnosis_phases_are_refused_below_five_trials_and_carry_their_effect_size():
    """A planted gap of 1 BW on 30-50 % of stance (noise SD 0.1): with 8 or 5 trials the phase is
    found, with its d_z = mean / SD of the trials' mean gaps over the phase (by hand); with 4
    trials no phase is reported. Planted bug: the old minimum of 3 trials (4 trials find it)."""
    from mcmc_coord.diagnosis.gap import significant_phases

    rng = np.random.default_rng(0)
    gaps = rng.normal(0, 0.1, (8, 101))
    gaps[:, 30:51] += 1.0
    (phase,) = significant_phases(gaps)
    m = gaps[:, phase["from_pct"]:phase["to_pct"] + 1].mean(axis=1)
    assert phase["effect_size_dz"] == pytest.approx(m.mean() / m.std(ddof=1))
    assert phase["n"] == 8 and phase["units"] == "trials"
    assert len(significant_phases(gaps[:5])) == 1
    assert significant_phases(gaps[:4]) == []
