"""Neural-solution modes and calibration on the Uhlrich subject, with answers known by construction."""
import numpy as np
import pytest

from mcmc_coord.calibration import CalibrationTrial, calibrate, moment_error
from mcmc_coord.effects import scale_strength
from mcmc_coord.emg_modes import emg_assisted, emg_driven, emg_hybrid, mode_metrics, static_optimisation
from mcmc_coord.solve import SOProblem, solve
from mcmc_coord.workflows.prepare import prepare_spec, trial_files

pytestmark = pytest.mark.slow


def test_emg_driven_with_emg_from_a_known_solution_reproduces_its_moments(uhlrich):
    sol = solve(uhlrich, SOProblem(np.ones((1, uhlrich.n_muscles))))
    driven = emg_driven(uhlrich, sol.activations[0])
    np.testing.assert_allclose(driven.forces[0], sol.forces[0], atol=1e-9)
    muscle_part = uhlrich.id_moments - sol.reserve_actuation[0]
    np.testing.assert_allclose(driven.muscle_moments[0], muscle_part, atol=1e-8)
    metrics = mode_metrics(uhlrich, driven, sol.activations[0])
    assert all(v["r2"] > 0.999 for v in metrics["moments"].values())


def test_hybrid_fixes_the_mapped_muscles_and_assisted_trades_off(uhlrich):
    emg = np.full((uhlrich.n_frames, uhlrich.n_muscles), np.nan)
    so = static_optimisation(uhlrich)
    k = uhlrich.muscles.index("soleus_l")
    emg[:, k] = np.clip(so.activations[0][:, k] * 0.5, 0, 1)
    hybrid = emg_hybrid(uhlrich, emg)
    np.testing.assert_allclose(hybrid.activations[0][:, k], emg[:, k], atol=1e-12)
    loose = emg_assisted(uhlrich, emg, gamma=1e-6)
    tight = emg_assisted(uhlrich, emg, gamma=1e3)
    dev = lambda r: np.abs(r.activations[0][:, k] - emg[:, k]).mean()  # noqa: E731
    assert dev(tight) < 0.1 * dev(loose)
    assert np.abs(loose.activations[0] - so.activations[0]).max() < 0.05  # gamma -> 0: close to SO


def test_calibration_recovers_planted_strength(uhlrich):
    planted = {"soleus_l": 0.6, "vasmed_l": 1.5, "glmed1_l": 0.8}
    factors = np.ones(uhlrich.n_muscles)
    for m, f in planted.items():
        factors[uhlrich.muscles.index(m)] = f
    truth = scale_strength(uhlrich, factors)
    emg = solve(truth, SOProblem(np.ones((1, uhlrich.n_muscles)))).activations[0]  # "measured" EMG of every muscle
    result = calibrate([CalibrationTrial(uhlrich, fixed_emg=emg)], tuple(planted), mode="emg_driven",
                       maxiter=40, popsize=8, seed=1)
    for m, f in planted.items():
        assert abs(result.strength[m] - f) <= 0.1 * f, (m, result.strength[m])
    assert result.objective_after < 1e-3 * result.objective_before


def test_moment_error_is_zero_for_exact_moments(uhlrich):
    assert moment_error(uhlrich, uhlrich.id_moments[None])[0] == 0.0


@pytest.fixture(scope="module")
def uhlrich_cfg():
    from conftest import CONFIGS
    from mcmc_coord.config import load_config

    return load_config(CONFIGS / "uhlrich2022_sub1.toml")


PLANTED_LENGTHS = {"soleus_l": (1.0, 0.96), "vasmed_l": (1.05, 1.0)}  # (fibre, tendon slack) factors


@pytest.fixture(scope="module")
def length_grid(uhlrich, uhlrich_cfg, tmp_path_factory):
    from mcmc_coord.opensim_io.lengths import length_tables

    folder = tmp_path_factory.mktemp("lengths")
    made = length_tables(prepare_spec(uhlrich_cfg), trial_files(uhlrich_cfg), uhlrich, tuple(PLANTED_LENGTHS), points=(5, 9), bounds=(0.92, 1.08),
                         cache=folder)
    # the second call reads the cache: same tables, and no OpenSim (the model would need data)
    (entry,) = (folder / "lengths").glob("*.npz")
    again = length_tables(None, None, uhlrich, tuple(PLANTED_LENGTHS), points=(5, 9), bounds=(0.92, 1.08), cache=folder)
    assert again.muscles == made.muscles
    for name in ("fibre_factors", "tendon_factors", "active_capacity", "passive_force", "tendon_force"):
        assert np.array_equal(getattr(again, name), getattr(made, name))
    assert entry.is_file()
    return again


def test_length_variants_on_grid_nodes_solve_like_opensim_tables(uhlrich, uhlrich_cfg, length_grid):
    from mcmc_coord.opensim_io.lengths import with_lengths

    # grid node (fibre 1.04, tendon 0.96) for soleus and (0.96, 1.06) for vasmed: the surrogate is
    # OpenSim's own table there, so the solve must equal the one on the re-tabulated trial
    nodes = {"soleus_l": (1.04, 0.96), "vasmed_l": (0.96, 1.06)}
    exact = with_lengths(prepare_spec(uhlrich_cfg), trial_files(uhlrich_cfg), uhlrich, nodes)
    fibre = np.array([[nodes[m][0] for m in length_grid.muscles]])
    tendon = np.array([[nodes[m][1] for m in length_grid.muscles]])
    variants = length_grid.variants(uhlrich.muscles, fibre, tendon)
    weights = np.ones((1, uhlrich.n_muscles))
    a = solve(uhlrich, SOProblem(weights, variants=variants, report="reference"))
    b = solve(exact, SOProblem(weights, report="reference"))
    assert np.abs(a.forces - b.forces).max() < 1e-6 * uhlrich.max_isometric_force.max()
    assert np.abs(a.reported_forces - b.reported_forces).max() < 1e-6 * uhlrich.max_isometric_force.max()
    # and the lengths matter: the plain trial differs
    plain = solve(uhlrich, SOProblem(weights))
    assert np.abs(plain.forces - b.forces).max() > 10.0


def test_length_surrogate_between_nodes_is_close_to_opensim(uhlrich, uhlrich_cfg, length_grid):
    from mcmc_coord.opensim_io.lengths import LengthTabulator
    from mcmc_coord.solve.variants import TABLES

    tab = LengthTabulator(prepare_spec(uhlrich_cfg), trial_files(uhlrich_cfg), uhlrich, length_grid.muscles)
    mid_f = 0.5 * (length_grid.fibre_factors[1:] + length_grid.fibre_factors[:-1])  # cell centres: worst case
    mid_t = 0.5 * (length_grid.tendon_factors[1:] + length_grid.tendon_factors[:-1])
    fmax = uhlrich.max_isometric_force[[uhlrich.muscles.index(m) for m in length_grid.muscles]]
    errors = []
    for f, t in ((mid_f[0], mid_t[2]), (mid_f[2], mid_t[5]), (mid_f[3], mid_t[7])):
        k = len(length_grid.muscles)
        exact = tab.tables(np.full(k, f), np.full(k, t))
        v = length_grid.variants(uhlrich.muscles, np.full((1, k), f), np.full((1, k), t))
        for frame in range(0, uhlrich.n_frames, 4):
            for g in range(0, uhlrich.activation_grid.size, 6):
                act = np.full((1, k), uhlrich.activation_grid[g])
                for n, name in enumerate(TABLES):
                    errors.append(np.abs(v.value(name, frame, uhlrich.activation_grid, act)[0] - exact[n, frame, g]) / fmax)
    errors = np.concatenate(errors)
    assert np.percentile(errors, 95) < 0.005 and errors.max() < 0.03, (np.percentile(errors, 95), errors.max())


def test_calibration_recovers_planted_lengths(uhlrich, uhlrich_cfg, length_grid):
    from mcmc_coord.calibration import objective_at
    from mcmc_coord.opensim_io.lengths import with_lengths

    truth = with_lengths(prepare_spec(uhlrich_cfg), trial_files(uhlrich_cfg), uhlrich, PLANTED_LENGTHS)
    emg = solve(truth, SOProblem(np.ones((1, uhlrich.n_muscles)))).activations[0]  # "measured" EMG of every muscle
    result = calibrate([CalibrationTrial(uhlrich, fixed_emg=emg, lengths=length_grid)], tuple(PLANTED_LENGTHS),
                       mode="emg_driven", maxiter=60, popsize=8, seed=1, calibrate_lengths=True)
    for m, (fibre, tendon) in PLANTED_LENGTHS.items():
        assert abs(result.lengths[m][0] - fibre) < 0.01 and abs(result.lengths[m][1] - tendon) < 0.01, result.lengths
        assert abs(result.strength[m] - 1.0) < 0.05
    assert result.objective_after < 1e-4 * result.objective_before
    calibrated = with_lengths(prepare_spec(uhlrich_cfg), trial_files(uhlrich_cfg), uhlrich, result.lengths)  # exact tables at the calibrated lengths
    exact = objective_at([CalibrationTrial(calibrated, fixed_emg=emg)], result, mode="emg_driven")
    assert exact < 1e-4 * result.objective_before


def test_cubic_weights_reproduce_linear_and_quadratic_functions():
    from mcmc_coord.solve.variants import cubic_weights

    nodes = np.linspace(0.85, 1.15, 7)
    x = np.linspace(0.85, 1.15, 301)[None, :]
    w = cubic_weights(nodes, x)
    assert np.allclose(w.sum(axis=2), 1.0)
    assert np.allclose(w @ (3 * nodes - 2), 3 * x - 2)  # linear: everywhere, end cells included
    inner = (x > nodes[1]) & (x < nodes[-2])
    assert np.allclose((w @ nodes ** 2)[inner], (x ** 2)[inner])  # quadratic: away from the ends
    assert np.allclose(cubic_weights(nodes, nodes[None, 2:3])[0, 0], np.eye(7)[2])  # nodes are exact


def test_calibrate_command_with_lengths_reports_the_exact_objective(tmp_path, cache_dir, data_dir):
    import json

    from conftest import CONFIGS
    from mcmc_coord.cli import main
    from mcmc_coord.config import load_config

    out = tmp_path / "calibration.json"
    code = main(["calibrate", str(CONFIGS / "uhlrich2022_sub1.toml"), "--strides", "2", "--calibrate-on", "1",
                 "--lengths", "--length-grid", "3x5", "--maxiter", "2", "--json", str(out), "--cache", str(cache_dir)])
    assert code == 0
    res = json.loads(out.read_text())
    cal = res["calibration"]
    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    mapped = [m for muscles in cfg.emg.channels.values() for m in muscles]  # the EMG-mapped muscles
    assert sorted(cal["muscles"]) == sorted(mapped) and set(cal["lengths"]) == set(mapped)
    # strict, and away from the start: differential_evolution seeds its population with x0, so
    # "<=" holds even for a search that found nothing (planted bug: returning x0, or ignoring res.x)
    assert cal["objective_after"] < 0.99 * cal["objective_before"]
    assert any(abs(f - 1.0) > 1e-6 for f in cal["strength"].values()) or \
        any(abs(f - 1.0) > 1e-6 or abs(t - 1.0) > 1e-6 for f, t in cal["lengths"].values())
    # the gain holds with OpenSim's own tables at the calibrated lengths, not only on the grid's
    # surrogate (planted bug: the exact objective evaluated at the initial lengths)
    assert cal["objective_after_exact"] < 0.99 * cal["objective_before"]
    (held,) = res["held_out"].values()
    assert set(held) == {"static_optimisation", "emg_driven", "emg_hybrid", "emg_assisted"}
    for mode, metrics in held.items():
        # static optimisation matches the moments with either model; every mode's held-out
        # solution changes with the calibrated model (planted bug: "after" solved on the
        # uncalibrated trial, without the fitted strengths and lengths)
        if mode == "static_optimisation":
            assert all(v["r2"] > 0.9999 for m in metrics.values() for v in m["moments"].values())
        assert metrics["after"]["peak_contact_bw"] != metrics["before"]["peak_contact_bw"], mode
    assert res["calibration_trials"][0] not in res["held_out"]
