"""prepare against OpenSim itself: moment arms, equilibria, joint reactions (Uhlrich subject)."""
import numpy as np
import pytest

from mcmc_coord.config import load_config
from mcmc_coord.contact import joint_loads
from mcmc_coord.solve import SOProblem, solve
from mcmc_coord.solve.structure import interpolate_table, interpolation_weights

from conftest import CONFIGS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def model(data_dir):
    from mcmc_coord.opensim_io.reference_tools import TrialModel
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    return TrialModel(prepare_spec(cfg), trial_files(cfg))


def test_shapes_names_and_reserves(uhlrich):
    t = uhlrich
    assert t.n_frames == 41 and t.n_muscles == 80 and len(t.coordinates) == 21
    assert not any("beta" in c or "mtp" in c for c in t.coordinates)
    strength = dict(zip(t.coordinates, t.reserve_strength))
    assert strength["pelvis_ty"] == 100 and strength["lumbar_extension"] == 100 and strength["knee_angle_l"] == 1
    assert t.joints[:4] == ("hip_l", "walker_knee_l", "patellofemoral_l", "ankle_l")
    assert abs(t.body_weight_n - 86.04 * 9.80665) < 1e-6
    assert abs(t.time[0] - 10.9) < 1e-9 and abs(t.time[-1] - 11.7) < 1e-9


def test_moment_arms_equal_opensim_and_the_crossing_topology(uhlrich, model):
    """Every stored arm is OpenSim's computeMomentArm; the topology marks every arm above the
    wrapping solver's sub-millimetre noise (which OpenSim reports for the gastrocnemii)."""
    crossing = np.array(uhlrich.meta["crossing"])
    cset = model.built.model.getCoordinateSet()
    for f in (0, 20, 40):
        model.set_frame(f)
        direct = np.array([[mu.computeMomentArm(model.built.state, cset.get(c)) for c in uhlrich.coordinates]
                           for mu in model.built.muscles])
        np.testing.assert_allclose(uhlrich.moment_arms[f], direct, atol=1e-12)
        assert np.abs(direct[~crossing]).max() < 1e-3
        assert np.abs(direct[crossing]).max() > 0.05


def test_equilibrium_tables_reproduce_opensim(uhlrich, model, rng):
    """Interpolated capacity and tendon force vs OpenSim equilibrating at arbitrary activations."""
    worst = 0.0
    for f in (0, 13, 27, 40):
        a = rng.uniform(0.01, 1.0, uhlrich.n_muscles)
        eq = model.equilibrium(f, a)
        cell, frac = interpolation_weights(uhlrich.activation_grid, a[None])
        tendon = interpolate_table(uhlrich.tendon_force[f], cell, frac)[0]
        active = interpolate_table(uhlrich.active_capacity[f], cell, frac)[0] * a
        worst = max(worst, np.abs(tendon - eq["tendon"]).max(), np.abs(active - eq["capacity"] * a).max())
    assert worst < 1.0  # newtons, for muscles of up to 5 kN


def test_affine_contact_forces_match_opensim_joint_reaction(uhlrich, model, rng):
    """Our map applied to solved forces vs OpenSim's JointReaction analysis on the same forces."""
    weights = rng.choice([1.0, 10.0, 100.0], (3, uhlrich.n_muscles))
    sol = solve(uhlrich, SOProblem(weights))
    forces = sol.actuator_forces()
    ours = joint_loads(uhlrich, forces)
    bodies = {"hip": "femur", "walker_knee": "tibia", "patellofemoral": "patella", "ankle": "talus"}
    worst = 0.0
    for s in range(3):
        table = model.joint_reaction_analysis(forces[s], uhlrich.joints)
        for j, joint in enumerate(uhlrich.joints):
            base, side = joint.rsplit("_", 1)
            body = f"{bodies[base]}_{side}"
            theirs = table.columns([f"{joint}_on_{body}_in_{body}_f{a}" for a in "xyz"])
            worst = max(worst, np.abs(theirs - ours.forces[s, :, j]).max() / uhlrich.body_weight_n)
    assert worst < 1e-3  # 0.1 % BW


def test_reaction_map_is_affine(uhlrich, model, rng):
    """Direct reactions at random forces equal base + map @ forces."""
    from mcmc_coord.opensim_io.reactions import ReactionProbe

    probe = ReactionProbe(model.built, uhlrich.joints, "child", "child")
    f = 17
    model.set_frame(f)
    probe.override(True)
    u = rng.uniform(-200, 800, uhlrich.reaction_map.shape[-1])
    direct = probe.reactions(u)
    probe.override(False)
    predicted = uhlrich.reaction_base[f] + uhlrich.reaction_map[f] @ u
    assert np.abs(direct - predicted).max() < 1e-6


def test_prepare_is_cached_and_invalidated_by_input_changes(tmp_path, data_dir, monkeypatch):
    """A second prepare reuses the cache; changing an input file prepares again."""
    import shutil

    from mcmc_coord.config import config_from_dict
    from mcmc_coord.workflows.prepare import prepare

    root = tmp_path / "data"
    shutil.copytree(data_dir / "uhlrich2022_sub1", root / "uhlrich2022_sub1")
    import tomllib

    raw = tomllib.loads((CONFIGS / "uhlrich2022_sub1.toml").read_text())
    raw["trial"]["start"], raw["trial"]["end"] = 11.0, 11.1
    cfg = config_from_dict(raw, "cache-test")
    first, folder1 = prepare(cfg, cache=tmp_path / "cache", data_root=root)
    import mcmc_coord.opensim_io.prepare as prepare_module

    def no_opensim(*args, **kwargs):  # a cache hit must not extract again
        raise AssertionError("cache miss: prepare ran OpenSim for an unchanged trial")

    monkeypatch.setattr(prepare_module, "extract_trial", no_opensim)
    again, folder2 = prepare(cfg, cache=tmp_path / "cache", data_root=root)
    monkeypatch.undo()
    assert folder1 == folder2
    np.testing.assert_array_equal(again.id_moments, first.id_moments)
    id_file = root / "uhlrich2022_sub1" / "results_id.sto"
    id_file.write_text(id_file.read_text().replace("endheader", "endheader", 1) + "\n")
    changed, folder3 = prepare(cfg, cache=tmp_path / "cache", data_root=root)
    assert folder3 != folder1
    np.testing.assert_allclose(changed.id_moments, first.id_moments)


def test_importing_the_adapter_leaves_opensims_log_level_alone():
    """A library sets no global state on import: OpenSim's log level is the caller's after the
    adapter is imported; ``quiet_opensim`` (what the entry points call) lowers OpenSim's default
    "info" to "error" and leaves a level its user chose. Planted bugs:
    ``osim.Logger.setLevelString("error")`` back at the top of ``opensim_io/model.py``;
    ``quiet_opensim`` overriding a chosen level."""
    import subprocess
    import sys

    code = ("import opensim as o; o.Logger.setLevelString('debug'); "
            "import mcmc_coord.opensim_io.prepare, mcmc_coord.opensim_io.reference_tools, mcmc_coord.opensim_io.lengths; "
            "from mcmc_coord.opensim_io.model import quiet_opensim; "
            "assert o.Logger.getLevelString() == 'Debug', o.Logger.getLevelString(); "
            "quiet_opensim(); assert o.Logger.getLevelString() == 'Debug', 'a chosen level is kept'; "
            "o.Logger.setLevelString('info'); quiet_opensim(); assert o.Logger.getLevelString() == 'Error'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
