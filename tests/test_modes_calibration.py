"""Neural-solution modes and calibration on the Uhlrich subject, with answers known by construction."""
import numpy as np
import pytest

from mcmc_coord.calibration import CalibrationTrial, calibrate, moment_error
from mcmc_coord.effects import scale_strength
from mcmc_coord.modes import emg_assisted, emg_driven, emg_hybrid, mode_metrics, static_optimisation
from mcmc_coord.solve import solve_window

pytestmark = pytest.mark.slow


def test_emg_driven_with_emg_from_a_known_solution_reproduces_its_moments(uhlrich):
    sol = solve_window(uhlrich, np.ones((1, uhlrich.n_muscles)))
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
    emg = solve_window(truth, np.ones((1, uhlrich.n_muscles))).activations[0]  # "measured" EMG of every muscle
    result = calibrate([CalibrationTrial(uhlrich, fixed_emg=emg)], tuple(planted), mode="emg_driven",
                       maxiter=40, popsize=8, seed=1)
    for m, f in planted.items():
        assert abs(result.strength[m] - f) <= 0.1 * f, (m, result.strength[m])
    assert result.objective_after < 1e-3 * result.objective_before


def test_moment_error_is_zero_for_exact_moments(uhlrich):
    assert moment_error(uhlrich, uhlrich.id_moments[None])[0] == 0.0
