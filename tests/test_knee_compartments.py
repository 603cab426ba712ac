"""Medial and lateral knee contact forces: the two-point frontal-plane split (contact.compartment_forces),
its result columns, its configuration, and agreement with OpenSim's JointReaction on the same forces."""
import numpy as np
import pytest

from mcmc_coord.contact import compartment_forces, is_knee, joint_loads, knee_intercondylar_m

from synthetic import synthetic_trial


def test_hand_computed_frontal_plane_case():
    """Left knee, contact points 40 mm apart: the medial point is at z = +20 mm (z points to the
    model's right). 2000 N axial compression (F_y = -2000 N on the tibia) with a frontal-plane
    moment M_x = 8 N.m: F_m + F_l = 2000 and 0.02 F_m - 0.02 F_l = 8, so F_m = 1200, F_l = 800.
    The right knee with the same loads has its medial point at -20 mm: the shares swap. Shear
    forces and the other two moments (ligaments' loads in Winby's model) change nothing."""
    moment = np.array([8.0, 3.0, -5.0])
    force = np.array([150.0, -2000.0, -40.0])
    medial, lateral = compartment_forces(moment, force, "l", 0.040)
    assert medial == pytest.approx(1200.0, rel=1e-12) and lateral == pytest.approx(800.0, rel=1e-12)
    medial, lateral = compartment_forces(moment, force, "r", 0.040)
    assert medial == pytest.approx(800.0, rel=1e-12) and lateral == pytest.approx(1200.0, rel=1e-12)
    # moment balance about the lateral point: F_m d = M_about_lateral (Winby et al. 2009, eq. 1)
    medial, _ = compartment_forces(moment, force, "l", 0.050)
    assert medial * 0.050 == pytest.approx(8.0 + 2000.0 * 0.025, rel=1e-12)


def test_split_rejects_bad_geometry():
    with pytest.raises(ValueError, match="side"):
        compartment_forces(np.zeros(3), np.zeros(3), "x")
    with pytest.raises(ValueError, match="positive"):
        compartment_forces(np.zeros(3), np.zeros(3), "l", 0.0)


def test_knee_joints_named():
    assert [j for j in ("hip_l", "walker_knee_l", "patellofemoral_l", "knee_r", "ankle_r") if is_knee(j)] == \
        ["walker_knee_l", "knee_r"]


def test_result_columns_hold_the_split_of_the_stored_reaction():
    """jcf_<knee>_medial + _lateral is the stored axial compression -jcf_<knee>_y, and the
    stored moment balance (recomputed from the loads) gives them; the configured distance is used."""
    from mcmc_coord.solve import SOProblem, simulate
    from mcmc_coord.store import result_table

    trial = synthetic_trial()
    trial.meta["knee_intercondylar_m"] = 0.05
    sim = simulate(trial, SOProblem(np.ones((3, trial.n_muscles))))
    assert sim.loads.intercondylar_m == 0.05
    table = result_table(trial, "x", np.arange(3), sim.solution, sim.loads).to_pandas()
    for j, knee in enumerate(trial.joints):
        medial, lateral = table[f"jcf_{knee}_medial"].to_numpy(), table[f"jcf_{knee}_lateral"].to_numpy()
        np.testing.assert_allclose(medial + lateral, -table[f"jcf_{knee}_y"].to_numpy(), rtol=1e-5, atol=1e-2)
        z_med = 0.025 if knee.endswith("_l") else -0.025
        m_x = sim.loads.moments[:, :, j, 0].reshape(-1)
        np.testing.assert_allclose(z_med * medial - z_med * lateral, m_x, rtol=1e-4, atol=1e-3)


def test_no_split_for_reactions_not_in_the_tibia_frame():
    trial = synthetic_trial()
    trial.meta["spec"] = {"reactions_on": "child", "reactions_expressed_in": "ground"}
    assert joint_loads(trial, np.zeros((1, trial.n_frames, trial.reaction_map.shape[-1]))).compartments() == {}


def test_configured_distance_checked():
    import tomllib

    from mcmc_coord.config import config_from_dict
    from mcmc_coord.errors import ConfigError

    from conftest import CONFIGS

    base = tomllib.loads((CONFIGS / "uhlrich2022_sub1.toml").read_text())
    assert config_from_dict(base).reactions.knee_intercondylar_m == 0.040
    assert config_from_dict({**base, "reactions": {"knee_intercondylar_m": 0.045}}).reactions.knee_intercondylar_m == 0.045
    with pytest.raises(ConfigError, match="knee_intercondylar_m"):
        config_from_dict({**base, "reactions": {"knee_intercondylar_m": 40}})  # millimetres


@pytest.mark.slow
def test_split_agrees_with_opensim_joint_reaction_on_the_same_forces(prepared):
    """GC5 (instrumented left knee): our medial and lateral forces, put back at the two contact
    points, give OpenSim's JointReaction axial force and frontal-plane moment on the same
    actuator forces to 1e-6 relative (of the compression's and the moment's largest magnitude)."""
    from mcmc_coord.config import load_config
    from mcmc_coord.opensim_io.reference_tools import TrialModel
    from mcmc_coord.solve import SOProblem, solve
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    from conftest import CONFIGS

    trial = prepared("bicer2022_gc5_ss1")
    cfg = load_config(CONFIGS / "bicer2022_gc5_ss1.toml")
    model = TrialModel(prepare_spec(cfg), trial_files(cfg))
    rng = np.random.default_rng(3)
    forces = solve(trial, SOProblem(rng.choice([1.0, 10.0, 100.0], (2, trial.n_muscles)))).actuator_forces()
    split = joint_loads(trial, forces).compartments()
    d = knee_intercondylar_m(trial)
    for knee, body in (("walker_knee_l", "tibia_l"), ("walker_knee_r", "tibia_r")):
        z_med = 0.5 * d if knee.endswith("_l") else -0.5 * d
        for s in range(2):
            table = model.joint_reaction_analysis(forces[s], trial.joints)
            fy = table.column(f"{knee}_on_{body}_in_{body}_fy")
            mx = table.column(f"{knee}_on_{body}_in_{body}_mx")
            medial, lateral = split[knee][0][s], split[knee][1][s]
            assert np.abs(-(medial + lateral) - fy).max() <= 1e-6 * np.abs(fy).max()
            assert np.abs(z_med * medial - z_med * lateral - mx).max() <= 1e-6 * np.abs(mx).max()


def test_etibia_reader_gives_total_medial_and_lateral(data_dir):
    """GC5's instrumented knee carries about 70 % medially: each trial's medial peak is above its
    lateral peak, and medial + lateral (axial components) stays within 10 % of the total peak of
    the total force's magnitude."""
    from mcmc_coord.diagnosis.measured import read_etibia

    for trial in ("GC5_ss1", "GC5_ss3", "GC5_ss8", "GC5_ss9", "GC5_ss11"):
        m = read_etibia(data_dir / "bicer2022_gc5" / "eTibia_data.mat", trial).joints
        assert set(m) == {"knee", "knee_medial", "knee_lateral"}
        assert m["knee_medial"].max() > 1.4 * m["knee_lateral"].max()
        assert np.abs(m["knee_medial"] + m["knee_lateral"] - m["knee"]).max() < 0.1 * m["knee"].max()


def test_phase_gaps_known_answer():
    from mcmc_coord.diagnosis.gap import phase_gaps

    pct = np.linspace(0, 100, 101)
    meas = np.full(101, 1000.0)
    sim = meas + np.where(pct < 20, 200.0, 0.0) - np.where(pct > 80, 100.0, 0.0)
    g = phase_gaps(sim, meas, 1000.0, pct)
    assert g["loading response"]["mean_gap_bw"] == pytest.approx(0.2 * 20 / 21)
    assert g["mid-stance"] == {"mean_gap_bw": 0.0, "rmse_bw": 0.0}
    assert g["pre-swing"]["rmse_bw"] == pytest.approx(0.1 * np.sqrt(20 / 21))


def test_diagnosis_simulation_scores_the_analysed_knees_compartments():
    from mcmc_coord.diagnosis.effects import simulate_weights
    from mcmc_coord.solve import SOProblem, solve

    trial = synthetic_trial(frames=5)
    trial.joints = ("hip_l", "knee_l", "ankle_l")
    trial.reaction_base, trial.reaction_map = trial.reaction_base[:, [0, 1, 0]], trial.reaction_map[:, [0, 1, 0]]
    sim = simulate_weights(trial, np.ones((2, trial.n_muscles)), None)
    loads = joint_loads(trial, solve(trial, SOProblem(np.ones((2, trial.n_muscles)))).actuator_forces())
    medial, lateral = compartment_forces(loads.moments[:, :, 1], loads.forces[:, :, 1], "l")
    np.testing.assert_allclose(sim.loads["knee_medial"], medial, rtol=1e-9)
    np.testing.assert_allclose(sim.loads["knee_lateral"], lateral, rtol=1e-9)


def test_invivo_summary_reports_total_medial_and_lateral_per_trial():
    """bench/run.py's in-vivo summary: per held-out trial the RMSE of each measured kind, before
    and after, from that kind's own metrics (a made-up diagnosis result with distinct values)."""
    import importlib.util

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "bench" / "run.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def metrics(rmse):
        return {"rmse_bw": rmse, "peaks": [{"magnitude_error_pct": 100 * rmse}, {"magnitude_error_pct": 0.0}]}

    rows = [{"trial": f"GC5_ss{k}", "effect": "e", "params": [0.5],
             "before": {"knee": metrics(1.0 + k), "knee_medial": metrics(0.6 + k), "knee_lateral": metrics(0.4 + k)},
             "after": {"knee": metrics(0.2 + k), "knee_medial": metrics(0.15 + k), "knee_lateral": metrics(0.1 + k)}}
            for k in (1, 3)]
    res = {"verdict": "e", "verdict_effects": ["e"], "identifiable": True, "verdict_params": {},
           "held_out_best_physical": rows, "held_out_best_objective": rows}
    out = bench.invivo_summary(res)["held_out_best_physical"]
    ss3 = out["per_trial"]["GC5_ss3"]
    assert (ss3["before_bw"], ss3["after_bw"]) == (4.0, 3.2)
    assert ss3["compartments"]["after"]["knee_medial"]["rmse_bw"] == 3.15
    assert ss3["compartments"]["before"]["knee_lateral"] == {"rmse_bw": 3.4, "peak1_error_pct": 340.0}
    assert out["max_after_bw"] == 3.2 and not out["meets_target"]


def test_a_worker_reloading_the_trial_keeps_the_configured_distance(tmp_path):
    """runner.TrialRef (a worker without the scattered trial reads the cache entry): the
    configured distance is not in the cache entry, so the reference carries it."""
    from mcmc_coord.runner import TrialRef

    trial = synthetic_trial()
    trial.save(tmp_path / "t")
    assert knee_intercondylar_m(TrialRef(str(tmp_path / "t"), trial.cache_key, trial.name).load()) == 0.040
    assert knee_intercondylar_m(TrialRef(str(tmp_path / "t"), trial.cache_key, trial.name, None, 0.055).load()) == 0.055
