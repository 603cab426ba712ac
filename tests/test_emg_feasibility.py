"""EMG amplitude scales, raw-EMG processing, feasibility flags and the seed's Table 1 (issue 20).

Known answers: a synthetic trial whose EMG is a static-optimisation solution divided by known
factors gets those factors back; a Gaussian burst on a 100 Hz carrier through the seed's chain
gives its analytic envelope (2/pi x amplitude, then 1 after normalisation); a band no muscle can
meet is flagged loudly, on the terminal and in the report.
"""
import numpy as np
import pytest

from mcmc_coord.stats import rank_biserial_paired as rank_biserial
from mcmc_coord.emg_processing import EnvelopeSpec, envelope, normalise, processed_table
from mcmc_coord.emg_scale import CalibrationFrames, ScaleSettings, fit_scales
from mcmc_coord.feasibility import leg_reserve_max, resolve_threshold, threshold_problem, verdict
from mcmc_coord.formats import Table
from mcmc_coord.solve import SOProblem, solve

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import run_settings

FACTORS = np.array([0.5, 2.0, 1.3, 0.8])
CHANNEL_MUSCLES = (0, 1, 5, 7)  # m0_l, m1_l, m5_r, m7_r: one muscle per channel


def _scaled_emg(trial, weights, factors):
    a = solve(trial, SOProblem(weights)).activations[0]
    emg = np.column_stack([a[:, m] / k for m, k in zip(CHANNEL_MUSCLES, factors)])
    return a, emg


@pytest.mark.parametrize("unmapped_weight", [1.0, 100.0])
def test_fitted_scales_recover_known_factors(unmapped_weight):
    """EMG = a*/k for the SO solution a* of the fit's own objective: the fit returns k (the
    minimiser is unique: a* is the least effort, and only s = k tracks it with zero misfit).
    Planted bugs caught: the (a, s) cross term halved, the compliant-tendon passes dropped (one
    pass from the initial activation)."""
    trial = synthetic_trial(frames=12, per_leg=6, seed=3)
    weights = np.full((1, trial.n_muscles), unmapped_weight)
    weights[0, list(CHANNEL_MUSCLES)] = 1.0
    a, emg = _scaled_emg(trial, weights, FACTORS)
    assert (a[:, list(CHANNEL_MUSCLES)].max(axis=0) > 0.05).all()  # every channel carries information
    frames = CalibrationFrames(trial, emg, tuple(np.array([m]) for m in CHANNEL_MUSCLES))
    fit = fit_scales(("c0", "c1", "c2", "c3"), [frames],
                     ScaleSettings(reserve_weight=1.0, tolerance=0.02, unmapped_weight=unmapped_weight))
    np.testing.assert_allclose(fit.scales, FACTORS, rtol=1e-3)  # what the QP reaches (the bar: 5 %)
    assert fit.at_bound == ()


def test_scales_stop_at_their_bounds():
    """A factor outside [lower, upper] is clipped to the bound and reported there. Planted bug
    caught: the configured upper bound not applied (the scale goes on to 8)."""
    trial = synthetic_trial(frames=12, per_leg=6, seed=3)
    factors = np.array([0.5, 8.0, 1.3, 0.8])  # 8 > upper = 5
    _, emg = _scaled_emg(trial, np.ones((1, trial.n_muscles)), factors)
    frames = CalibrationFrames(trial, emg, tuple(np.array([m]) for m in CHANNEL_MUSCLES))
    fit = fit_scales(("c0", "c1", "c2", "c3"), [frames], ScaleSettings(reserve_weight=1.0))
    assert fit.upper[1] == 5.0  # the data-derived cap (1 + tol) / max EMG lies above 5: the bound of 5 is the one met
    assert fit.scales[1] == pytest.approx(5.0)
    assert "c1" in fit.at_bound
    assert np.all(fit.scales * emg.max(axis=0) - 0.02 <= 1.0 + 1e-9)  # every band meets [0, 1]


def test_burst_through_the_seed_chain_gives_its_analytic_envelope():
    """A Gaussian burst A(t) on a 100 Hz carrier, over a 2 Hz movement artefact and an offset:
    band-pass 30-300 Hz removes the artefact and passes the carrier, rectification gives mean
    (2/pi) A, the 6 Hz low-pass removes the 200 Hz ripple; zero lag (double pass) keeps A in
    place. Planted bugs caught (error / peak): no band-pass 1.25, no rectification 1.0, single pass 0.098."""
    fs = 2000.0
    t = np.arange(0.0, 4.0, 1.0 / fs)
    amp = np.exp(-0.5 * ((t - 2.0) / 0.25) ** 2)
    raw = amp * np.sin(2 * np.pi * 100.0 * t) + 0.5 * np.sin(2 * np.pi * 2.0 * t) + 0.3
    env = envelope(raw[:, None], fs)[:, 0]
    core = (t > 0.5) & (t < 3.5)  # away from the filters' edge transients
    analytic = 2.0 / np.pi * amp
    assert np.abs(env - analytic)[core].max() <= 0.015 * analytic.max()
    # normalised to the channel's maximum over the subject's trials: a second, half-as-strong trial
    normed, peak = normalise([env[:, None], 0.5 * env[:, None]])
    assert peak[0] == pytest.approx(env.max())
    assert np.abs(normed[0][:, 0] - amp)[core].max() <= 0.015
    assert normed[1].max() == pytest.approx(0.5)


def test_raw_route_delay_and_its_record():
    fs = 1000.0
    t = np.arange(0.0, 3.0, 1.0 / fs)
    amp = np.exp(-0.5 * ((t - 1.5) / 0.2) ** 2)
    tab = Table(t, ("ch",), (amp * np.sin(2 * np.pi * 90.0 * t))[:, None], source="raw.sto")
    out, info = processed_table(tab, ["ch"], spec=EnvelopeSpec(delay_s=0.05))
    assert info["route"] == "raw" and info["electromechanical_delay_s"] == 0.05
    assert out.time[int(np.argmax(out.data[:, 0]))] == pytest.approx(1.55, abs=2e-3)  # the peak moved by the delay
    assert out.data.max() == pytest.approx(1.0)
    with pytest.raises(Exception, match="Nyquist"):  # an envelope file sampled at 100 Hz is no raw EMG
        envelope(np.ones((400, 1)), 100.0)


def test_leg_reserve_per_solution_and_threshold():
    res = np.zeros((2, 3, 4))
    res[0, 1, 2] = -3.0  # knee_l
    res[1, 2, 0] = 9.0  # pelvis: not the analysed leg
    res[1, 0, 3] = 1.0  # ankle_r
    ids = np.array([[0, 0, 60.0, 0], [0, 0, 20.0, 0], [0, 0, 5.0, 50.0]])
    nm, pct, coord = leg_reserve_max(res, ids, ("pelvis_tx", "hip_l", "knee_l", "ankle_r"), "l")
    np.testing.assert_allclose(nm, [3.0, 0.0])
    np.testing.assert_allclose(pct, [5.0, 0.0])
    assert coord[0] == 2
    assert resolve_threshold("auto", None).value_nm == 2.0
    assert resolve_threshold("auto", 1.93).value_nm == pytest.approx(2.123)
    assert resolve_threshold("auto", 0.5).value_nm == 2.0
    assert resolve_threshold("4%", None).exceeded(nm, pct).tolist() == [True, False]
    assert threshold_problem("x%") and threshold_problem(-1) and threshold_problem(True)
    assert threshold_problem("auto") is None and threshold_problem("3%") is None and threshold_problem(1.5) is None


def _infeasible_run(tmp_path):
    """Both conditions of the synthetic trial through the real runner; the "EMG" band pins the
    left leg's muscles at zero, so the leg's moments fall to its reserves."""
    import dataclasses

    from mcmc_coord.conditions import SolverConditions
    from mcmc_coord.config import load_config
    from mcmc_coord.datasets import CONFIG_DIR
    from mcmc_coord.runner import execute

    trial = synthetic_trial(frames=8, per_leg=5, seed=1)
    rng = np.random.default_rng(1)  # hip, knee and ankle joints of both legs, as the report reads them
    joints = tuple(f"{j}_{s}" for s in "lr" for j in ("hip", "knee", "ankle"))
    trial = dataclasses.replace(trial, joints=joints,
                                reaction_base=rng.normal(0, 50, (trial.n_frames, 6, 6)),
                                reaction_map=rng.normal(0, 0.5, (trial.n_frames, 6, 6, trial.n_muscles + 8)))
    cfg = load_config(CONFIG_DIR / "uhlrich2022_sub1.toml")
    weights = rng.choice([1.0, 10.0, 100.0], size=(40, trial.n_muscles))
    weights[0] = 1.0
    lb = np.zeros((trial.n_frames, trial.n_muscles))
    ub = np.ones_like(lb)
    ub[:, :5] = 0.0  # m0_l..m4_l cannot act
    for condition, bounds in (("unconstrained", None), ("emg_constrained", (lb, ub))):
        c = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, condition=condition, samples=40, chunk_size=20))
        execute(run_settings(c), trial, weights, tmp_path, condition=condition, sampler_info={"name": "iid"},
                conditions=SolverConditions(bounds=bounds))
    return cfg, trial


def test_infeasible_band_is_reported_not_silent(tmp_path):
    """The terminal gets a banner, the diagnostics a flagged verdict, the report a banner and the
    reserve section, all at one threshold (the run verdict's, also for a cohort unit). Planted bugs caught:
    the terminal line dropped (log only when not flagged), the report's "auto" threshold from its
    stance bands instead of the run's window,
    the report banner dropped, the verdict read from the unconstrained results."""
    import dataclasses
    import json

    from mcmc_coord.diagnostics import run_diagnostics
    from mcmc_coord.workflows.run import run_feasibility
    from mcmc_coord.report.run import build

    from mcmc_coord.diagnostics import run_threshold

    cfg, trial = _infeasible_run(tmp_path)
    lines = []
    for condition in ("unconstrained", "emg_constrained"):
        c = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, condition=condition))
        diag = run_diagnostics(tmp_path, trial, condition, run_threshold(tmp_path, trial, condition, "auto")[0])
        result = run_feasibility(c, tmp_path, trial, log=lines.append)
        assert diag["reserves"]["threshold"] == result["threshold"]  # one threshold: the verdict's
    assert result["flagged"] and result["share_above"] == 1.0
    assert result["unconstrained_max_nm"] is not None
    assert any("INFEASIBLE CONSTRAINT" in line for line in lines)
    stored = json.loads((tmp_path / "diagnostics" / f"{trial.name}-emg_constrained-feasibility.json").read_text())
    assert stored["flagged"] and stored["above"] == 40
    page = build(tmp_path).read_text()
    assert "INFEASIBLE CONSTRAINT" in page and "reserves and EMG constraint" in page
    report = json.loads((tmp_path / "report.json").read_text())[trial.name]["feasibility"]
    assert report["emg_constrained"]["flagged"] and not report["unconstrained"]["flagged"]
    assert report["threshold"] == result["threshold"]  # the report's threshold is the run verdict's
    assert "table1" in report  # both conditions: the seed's Table 1 is there
    # a cohort with reserve_threshold = "run" filters each unit at its run's threshold, not at 1 N.m
    from mcmc_coord.analysis.bands import load_bands
    from mcmc_coord.analysis.cohorts import load_cohort
    from mcmc_coord.workflows.cohort import unit_threshold
    from mcmc_coord.datasets import CONFIG_DIR

    from mcmc_coord.report.feasibility import report_threshold

    per = {c: load_bands(tmp_path, trial.name, c) for c in ("unconstrained", "emg_constrained")}
    # bands whose stance reserves differ from the window's: the threshold still is the run's
    per["unconstrained"] = dataclasses.replace(per["unconstrained"], reserve=10.0 * per["unconstrained"].reserve)
    runs = run_threshold(tmp_path, trial, "emg_constrained", "auto")[0].value_nm
    assert report_threshold("auto", per, tmp_path, trial.name).value_nm == pytest.approx(runs)
    assert report_threshold("auto", per).value_nm != pytest.approx(runs)  # (the bands alone would differ)
    unit = dataclasses.replace(cfg, trial=dataclasses.replace(cfg.trial, name=trial.name))
    assert unit_threshold("run", unit, per, tmp_path) == pytest.approx(runs)
    assert unit_threshold(1.5, cfg, per) == 1.5
    assert load_cohort(CONFIG_DIR / "cohorts" / "emg_strides.toml").reserve_threshold == "run"


def test_per_frame_reserve_note_uses_the_runs_threshold():
    """The diagnostics' per-frame reserve note and the feasibility verdict share one threshold
    (``resolve_threshold`` of ``[run] reserve_threshold``, with its unit). Planted bug caught: the
    old fixed 1 N.m (frame 2, at 1.5 N.m, is carried under "auto" = 2 N.m)."""
    import pyarrow as pa

    from mcmc_coord.diagnostics import reserve_columns, reserve_load

    trial = synthetic_trial(frames=8, per_leg=5, seed=1)
    cols = reserve_columns(trial)
    values = {c: np.zeros(2 * trial.n_frames) for c in cols}
    frames = np.tile(np.arange(trial.n_frames), 2)
    values["reserve_knee_angle_l"][2] = 1.5  # sample 0, frame 2: below 2 N.m, above 1
    values["reserve_hip_flexion_l"][trial.n_frames + 5] = -3.0  # sample 1, frame 5
    table = pa.table({"frame": frames, **values})
    auto = reserve_load(trial, table, resolve_threshold("auto", None))
    assert sorted(auto["frames_carried"]) == [5] and auto["threshold"] == "2.00 N.m"
    assert auto["frames_carried"][5]["coordinate"] == "hip_flexion_l" and auto["max"] == 3.0
    assert sorted(reserve_load(trial, table, resolve_threshold(1.2, None))["frames_carried"]) == [2, 5]
    knee_peak = np.abs(trial.id_moments[:, trial.coordinates.index("knee_angle_l")]).max()
    pct = 1.5 / knee_peak * 100.0
    assert sorted(reserve_load(trial, table, resolve_threshold(f"{pct * 0.99}%", None))["frames_carried"]) == [2, 5]


def test_feasible_run_is_not_flagged():
    nm = np.array([0.1] * 96 + [3.0] * 4)  # 4 % above: within the 5 % allowance
    v = verdict(nm, np.zeros_like(nm), resolve_threshold(2.0, None))
    assert v["above"] == 4 and not v["flagged"] and "message" not in v
    v = verdict(np.array([0.1] * 94 + [3.0] * 6), np.zeros(100), resolve_threshold(2.0, None))
    assert v["flagged"]


def test_rank_biserial_by_hand():
    """(R+ - R-)/(R+ + R-): ranks of |d| = 1, 2, 3 for d = 1, -2, 3 -> (4 - 2)/6."""
    assert rank_biserial(np.array([1.0, -2.0, 3.0])) == pytest.approx(1 / 3)
    assert rank_biserial(np.array([1.0, 2.0, 0.0])) == 1.0
    assert rank_biserial(np.array([-1.0, -2.0])) == -1.0


@pytest.mark.parametrize("value, ok", [("fit", True), ("none", True), ({"soleus_l_activation": 1.5}, True),
                                       ("fitted", False), ({"soleus_l_activation": 8.0}, False),
                                       ({"soleus_l_activation": 0.1}, False)])
def test_scale_setting(value, ok):
    from mcmc_coord.config import load_config
    from mcmc_coord.datasets import CONFIG_DIR
    from mcmc_coord.errors import ConfigError

    path = CONFIG_DIR / "uhlrich2022_sub1.toml"
    if ok:
        assert load_config(path, overrides={"emg.scale": value}).emg.scale == value
    else:
        with pytest.raises(ConfigError, match="emg.scale") as info:  # outside [0.2, 5] too: one line
            load_config(path, overrides={"emg.scale": value})
        assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="reserve_threshold"):
        load_config(path, overrides={"run.reserve_threshold": "lots"})


def test_the_run_info_states_the_route(tmp_path):
    """``emg_route``: "processed" for the shipped envelopes; "raw" with its settings and the
    trials it normalised over for a raw file, whose envelopes then reach the EMG checks."""
    from mcmc_coord.workflows.inputs import check_inputs
    from mcmc_coord.config import load_config
    from mcmc_coord.datasets import CONFIG_DIR
    from mcmc_coord.workflows.inputs import emg_for, emg_route
    from mcmc_coord.formats import write_storage

    path = CONFIG_DIR / "uhlrich2022_sub1.toml"
    assert emg_route(load_config(path))["route"] == "processed"
    fs = 2000.0
    t = np.arange(10.0, 12.5, 1.0 / fs)
    names = tuple(load_config(path).emg.channels)
    amp = np.exp(-0.5 * ((t - 11.3) / 0.15) ** 2)
    burst = np.column_stack([(0.2 + amp) * np.sin(2 * np.pi * (80.0 + 10 * k) * t) for k in range(len(names))])
    write_storage(tmp_path / "raw.sto", t, names, burst)
    write_storage(tmp_path / "strong.sto", t, names, 2.0 * burst)  # another trial, twice as strong
    cfg = load_config(path, overrides={"run.condition": "emg_constrained", "emg.file": str(tmp_path / "raw.sto"),
                                       "emg.processing": "raw", "emg.normalise_over": [str(tmp_path / "strong.sto")]})
    route = emg_route(cfg)
    assert route["route"] == "raw" and route["bandpass_hz"] == [30.0, 300.0] and route["lowpass_hz"] == 6.0
    assert len(route["normalised_over"]) == 2
    table, _ = emg_for(cfg)
    inside = (table.time > 10.5) & (table.time < 12.0)
    assert table.data[inside].max() == pytest.approx(0.5, rel=0.02)  # normalised to the stronger trial
    check_inputs(cfg, log=lambda m: None)  # the envelopes pass the window checks


def test_one_definition_of_the_analysed_legs_coordinates():
    """An arm coordinate with the leg's side suffix (arm_flex_l) is no part of the analysed leg:
    not in the diagnostics' reserve columns nor in the modes' moment metrics and largest reserve.
    Planted bug caught: either place back on ``endswith("_" + leg)``."""
    import dataclasses

    from mcmc_coord.diagnostics import reserve_columns
    from mcmc_coord.feasibility import leg_coordinates
    from mcmc_coord.emg_modes import mode_metrics, static_optimisation

    trial = synthetic_trial(frames=8, per_leg=5, seed=1)
    trial = dataclasses.replace(trial, coordinates=("arm_flex_l", *trial.coordinates[1:]),
                                reserve_strength=np.ones_like(trial.reserve_strength))  # the arm as a leg-strength reserve
    leg = [trial.coordinates[i] for i in leg_coordinates(trial.coordinates, trial.leg)]
    assert leg == ["hip_flexion_l", "knee_angle_l", "ankle_angle_l"]
    assert reserve_columns(trial) == [f"reserve_{c}" for c in leg]
    result = static_optimisation(trial)
    metrics = mode_metrics(trial, result, None)
    assert list(metrics["moments"]) == leg
    cols = [trial.coordinates.index(c) for c in metrics["moments"]]
    assert metrics["max_reserve_nm"] == float(np.abs(result.reserve_actuation[0][:, cols]).max())
