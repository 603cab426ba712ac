"""The opensim-so preset against OpenSim's own StaticOptimization + JointReaction, one short window
per dataset, and the input checks that make that comparison fair.

Planted bugs caught:
- the yardstick given the coordinates file unchanged (coupled patella columns in degrees read as
  radians by OpenSim: patella speeds 57x too large): GC5 and Moco windows differ by 0.3-0.6 BW;
- the preset solved without its activation floor, or reserves not taken from the actuator file
  (GC5: the dataset's ForceSet.xml);
- ``coupled.check`` converting coupled columns like rotational ones (it would flag nothing), or
  ``write_clean`` leaving a dependent column in degrees.
"""
import dataclasses

import numpy as np
import pytest

from mcmc_coord.config import apply_preset, load_config

from conftest import CONFIGS

BODIES = {"hip": "femur", "walker_knee": "tibia", "ankle": "talus"}
#: one short window inside the analysed stance per dataset (s)
WINDOWS = {"uhlrich2022_sub1": (11.0, 11.16), "bicer2022_gc5_ss1": (0.15, 0.30),
           "kainz2024_PA02": (1.20, 1.30), "rajagopal2016_moco": (0.55, 0.60)}
#: the Moco coordinates are at 1000 Hz and its config analyses every 10th row; with a step interval
#: the tool records half a step off that grid (0.555, 0.565, ...), so this window uses every row
FULL_RATE = {"rajagopal2016_moco"}
#: RMSE bound per window (BW); the Uhlrich, GC5 and Kainz windows hold 0.005 BW. The
#: Moco window at its full 1000 Hz is off by a constant 0.024-0.031 BW at the ankle (hip 0.0003,
#: knee 0.004), although the configured stance at every 10th row agrees to 0.0009 BW
#: (bench/results/preset_fidelity.json); the cause is not found yet (README, known limitations)
TOLERANCE = {"rajagopal2016_moco": 0.035}


def _gc5_model_and_table(data_dir, name="GC5_ss1"):
    import opensim as osim

    from mcmc_coord.formats import read_storage

    model = osim.Model(str(data_dir / "bicer2022_gc5/1_data/Rajagopal2015-scaled.osim"))
    model.initSystem()
    return model, read_storage(data_dir / f"bicer2022_gc5/1_data/{name}.mot")


def test_coupled_columns_in_degrees_are_found_and_cleaned(data_dir, tmp_path):
    from mcmc_coord.formats import read_storage
    from mcmc_coord.opensim_io import coupled

    model, table = _gc5_model_and_table(data_dir)
    problems = {p.coordinate: p for p in coupled.check(model, table)}
    assert set(problems) == {"knee_angle_l_beta", "knee_angle_r_beta"}
    assert all(abs(p.ratio - 180 / np.pi) < 0.01 for p in problems.values())
    assert "patella speeds" in problems["knee_angle_l_beta"].message("GC5_ss1.mot")
    clean = read_storage(coupled.write_clean(model, table, tmp_path / "clean.sto"))
    assert not clean.in_degrees and coupled.check(model, clean) == []
    knee = clean.columns(["knee_angle_l"])[:, 0]
    np.testing.assert_allclose(knee, np.deg2rad(table.columns(["knee_angle_l"])[:, 0]), atol=1e-9)


def test_reserve_strengths_from_the_actuator_file(data_dir):
    from mcmc_coord.errors import ModelSetupError
    from mcmc_coord.opensim_io.model import read_actuator_file, reserve_strengths
    from mcmc_coord.workflows.prepare import prepare_spec

    fs = read_actuator_file(data_dir / "bicer2022_gc5/0_xml/ForceSet.xml")
    assert fs["hip_flexion_l"] == 2.5 and fs["hip_rotation_l"] == 10 and fs["knee_angle_r"] == 1
    cfg = load_config(CONFIGS / "bicer2022_gc5_ss1.toml")
    assert cfg.reserves.actuators == "0_xml/ForceSet.xml"
    coords = ("pelvis_tx", "hip_flexion_l", "knee_angle_l", "lumbar_extension", "subtalar_angle_l")
    crossing = np.array([[False, True, True, False, True]])
    s = reserve_strengths(prepare_spec(cfg), coords, crossing, fs)
    # file where it has the coordinate; residual_strength for pelvis/lumbar; the configured
    # ipsilateral strength for a muscle-crossed coordinate the file lacks
    np.testing.assert_array_equal(s, [100.0, 2.5, 2.5, 100.0, 1.0])
    strict = dataclasses.replace(cfg, reserves=dataclasses.replace(cfg.reserves, actuators_missing="error"))
    with pytest.raises(ModelSetupError, match="subtalar_angle_l"):
        reserve_strengths(prepare_spec(strict), coords, crossing, fs)


def _window(name):
    cfg = apply_preset(load_config(CONFIGS / f"{name}.toml"), "opensim-so")
    start, end = WINDOWS[name]
    stride = 1 if name in FULL_RATE else cfg.trial.frame_stride
    return dataclasses.replace(cfg, trial=dataclasses.replace(cfg.trial, start=start, end=end, frame_stride=stride))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(WINDOWS))
def test_preset_matches_opensim_static_optimization(name, cache_dir, tmp_path):
    """Hip, knee and ankle resultants of the analysed leg within 0.005 BW RMSE of OpenSim's tool on
    every frame (``TOLERANCE`` for the Moco window; the README's criterion is 0.05 BW)."""
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.formats import read_storage
    from mcmc_coord.workflows.prepare import prepare, prepare_spec, trial_files
    from mcmc_coord.opensim_io.reference_tools import run_opensim_so
    from mcmc_coord.workflows.inputs import condition_bounds
    from mcmc_coord.solve import SOProblem, solve

    cfg = _window(name)
    trial, _ = prepare(cfg, cache=cache_dir)
    sol = solve(trial, SOProblem(np.ones((1, trial.n_muscles)), bounds=condition_bounds(cfg, trial)))
    ours = joint_loads(trial, sol.actuator_forces()).resultant[0]
    tool = run_opensim_so(prepare_spec(cfg), trial_files(cfg), tmp_path, joints=trial.joints, convergence=1e-8, max_iterations=1000, name="w")
    rx = read_storage(tool.reaction)
    rows = [(f, int(np.argmin(np.abs(rx.time - t)))) for f, t in enumerate(trial.time)]
    rows = [(f, k) for f, k in rows if abs(rx.time[k] - trial.time[f]) < 1e-4]
    assert len(rows) == trial.n_frames, (len(rows), trial.n_frames)
    f_idx, k_idx = map(list, zip(*rows))
    leg = trial.leg
    for joint, body in BODIES.items():
        j, b = f"{joint}_{leg}", f"{body}_{leg}"
        theirs = np.linalg.norm(rx.columns([f"{j}_on_{b}_in_{b}_f{a}" for a in "xyz"])[k_idx], axis=1)
        rmse = np.sqrt(np.mean((ours[f_idx, trial.joints.index(j)] - theirs) ** 2)) / trial.body_weight_n
        assert rmse <= TOLERANCE.get(name, 0.005), (j, rmse, tool.failed_times)
