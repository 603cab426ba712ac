"""EMG processing, EMG-constrained static optimisation, and the errors bad EMG input gives."""
import numpy as np
import pytest

from mcmc_coord.emg import ActivationDynamics, EMGMapping, emg_targets, tracking_bounds
from mcmc_coord.errors import ConfigError, DataFileError
from mcmc_coord.formats import Table
from mcmc_coord.solve import SOProblem, solve

from synthetic import synthetic_trial


def table(t, **channels):
    names = tuple(channels)
    return Table(np.asarray(t, float), names, np.column_stack([channels[n] for n in names]), source="emg.sto")


def test_activation_dynamics_by_hand():
    """Eq. 1 with C1 = C2 = -0.5 (alpha = 0.25, beta1 = -1, beta2 = 0.25), d = 1 sample; eq. 2 with A = -1."""
    dyn = ActivationDynamics(c1=-0.5, c2=-0.5, shape=-1.0, delay_s=0.01)
    e = np.array([[1.0], [1.0], [1.0], [0.0], [0.0]])
    u = dyn.neural(e, rate_hz=100.0)[:, 0]
    # u0 = 0 (delayed input not yet there); u1 = .25*1 + 1*u0 = .25; u2 = .25 + .25 - .25*0 = .5
    # u3 = .25 + .5 - .25*.25 = .6875; u4 = 0 + .6875 - .25*.5 = .5625
    np.testing.assert_allclose(u, [0.0, 0.25, 0.5, 0.6875, 0.5625])
    a = dyn.activation(u)
    np.testing.assert_allclose(a, (np.exp(-u) - 1) / (np.exp(-1.0) - 1))
    steady = dyn.neural(np.ones((400, 1)), 100.0)[-1, 0]
    assert abs(steady - 1.0) < 1e-9  # unit gain
    assert np.allclose(ActivationDynamics(shape=0.0).activation(u), u)


def test_the_configuration_s_activation_dynamics_are_the_emg_core_s():
    """One source of the activation-dynamics defaults and ranges: [emg] c1, c2, shape, delay_s
    default to ``ActivationDynamics()``'s, the configuration refuses exactly the values
    ``ActivationDynamics.check`` refuses, and calibration searches only valid filters.
    Planted: EMGSpec.shape = -0.2 (first assert); the config's C rule as -1 <= v < 1 (second)."""
    from mcmc_coord.calibration import C_BOUNDS, SHAPE_BOUNDS
    from mcmc_coord.config import RULES, EMGSpec

    spec, dyn = EMGSpec(), ActivationDynamics()
    assert (spec.c1, spec.c2, spec.shape, spec.delay_s) == (dyn.c1, dyn.c2, dyn.shape, dyn.delay_s)
    rule = {r.key: r.ok for r in RULES}

    def valid(**kw) -> bool:
        try:
            ActivationDynamics(**kw).check()
        except ConfigError:
            return False
        return True

    for v in (-1.0, -0.999, 0.0, 0.999, 1.0, -3.0001, -3.0, -0.1, 1e-9):
        assert rule["emg.c1"](v) == valid(c1=v) and rule["emg.c2"](v) == valid(c2=v), v
        assert rule["emg.shape"](v) == valid(shape=v), v
    for v in (-1e-9, 0.0, 0.04):
        assert rule["emg.delay_s"](v) == valid(delay_s=v), v
    corners = [dict(c1=c1, c2=c2, shape=a) for c1 in C_BOUNDS for c2 in C_BOUNDS for a in SHAPE_BOUNDS]
    assert all(valid(**kw) for kw in corners)


def test_targets_sync_clip_map_and_bounds():
    t = np.linspace(0, 1, 11)
    tab = table(t, vas=np.linspace(-0.1, 0.9, 11), sol=np.full(11, 0.3))
    mapping = EMGMapping({"vas": ("m0_l", "m1_l"), "sol": ("m2_l",)}, scale={"sol": 0.5})
    muscles = ("m0_l", "m1_l", "m2_l", "m3_l")
    tg = emg_targets(tab, mapping, muscles, np.array([0.0, 0.05, 0.5]))
    np.testing.assert_allclose(tg.values[:, 0], [0.0, 0.0, 0.4])  # clipped at 0, interpolated
    np.testing.assert_allclose(tg.values[:, 1], tg.values[:, 0])  # one channel, two muscles
    np.testing.assert_allclose(tg.values[:, 2], 0.15)  # scaled
    assert np.isnan(tg.values[:, 3]).all()
    lb, ub = tracking_bounds(tg, 0.02)
    np.testing.assert_allclose(lb[2], [0.38, 0.38, 0.13, 0.0])
    np.testing.assert_allclose(ub[2], [0.42, 0.42, 0.17, 1.0])


def test_bad_emg_input_is_named():
    t = np.linspace(0, 1, 11)
    tab = table(t, vas=np.full(11, 0.2), zero=np.zeros(11))
    muscles = ("m0_l", "m1_l")
    with pytest.raises(DataFileError, match="channel\\(s\\) sol not in the file"):
        emg_targets(tab, EMGMapping({"sol": ("m0_l",)}), muscles, t)
    with pytest.raises(ConfigError, match="not in the model: nope_l"):
        emg_targets(tab, EMGMapping({"vas": ("nope_l",)}), muscles, t)
    with pytest.raises(DataFileError, match="not the analysed window"):
        emg_targets(tab, EMGMapping({"vas": ("m0_l",)}), muscles, np.array([0.5, 1.5]))
    with pytest.raises(DataFileError, match="zero over the whole window"):
        emg_targets(tab, EMGMapping({"zero": ("m0_l",)}), muscles, t)
    with pytest.raises(ConfigError, match="two channels"):
        emg_targets(tab, EMGMapping({"vas": ("m0_l",), "zero": ("m0_l",)}), muscles, t)


def test_emg_constrained_fast_path_equals_osqp():
    trial = synthetic_trial(frames=6, per_leg=6, seed=3)
    rng = np.random.default_rng(4)
    lb = np.zeros((trial.n_frames, trial.n_muscles))
    ub = np.ones_like(lb)
    tracked = [0, 2, 3]
    emg = rng.uniform(0.05, 0.4, (trial.n_frames, len(tracked)))
    lb[:, tracked], ub[:, tracked] = np.clip(emg - 0.02, 0, 1), emg + 0.02
    weights = rng.choice([1.0, 10.0, 100.0], (12, trial.n_muscles))
    fast = solve(trial, SOProblem(weights, bounds=(lb, ub)))
    slow = solve(trial, SOProblem(weights, bounds=(lb, ub), backend="qp"))
    assert fast.is_optimal() and np.abs(fast.activations - slow.activations).max() < 1e-6
    assert np.all(fast.activations[:, :, tracked] >= lb[None, :, tracked] - 1e-12)
    assert np.all(fast.activations[:, :, tracked] <= ub[None, :, tracked] + 1e-12)


def test_the_emg_assisted_weights_default_alike_everywhere():
    """One default for the EMG-assisted weights (``specs.ASSISTED_WEIGHTS``): the mode, the
    calibration and the configuration give the same (planted: gamma 100 in one, 10 in another)."""
    import inspect

    from mcmc_coord.calibration import calibrate
    from mcmc_coord.config import EMGSpec
    from mcmc_coord.emg_modes import emg_assisted

    mode = tuple(inspect.signature(emg_assisted).parameters[k].default for k in ("alpha", "beta", "gamma"))
    configured = (EMGSpec().assisted_alpha, EMGSpec().assisted_beta, EMGSpec().assisted_gamma)
    assert mode == configured == inspect.signature(calibrate).parameters["assisted"].default == (1.0, 1.0, 100.0)
