"""Effects on a prepared trial reproduce what OpenSim gives for the changed model."""
import numpy as np
import pytest

from mcmc_coord.config import load_config
from mcmc_coord.effects import GROUPS, SIMULATED_AGEING, muscle_groups, scale_strength, strength_factors
from mcmc_coord.errors import ConfigError
from mcmc_coord.solve.structure import interpolate_table, interpolation_weights

from conftest import CONFIGS

pytestmark = pytest.mark.slow


def test_groups_come_from_moment_arms(uhlrich):
    groups = muscle_groups(uhlrich)
    assert set(groups) == set(GROUPS)
    assert {"vasmed_l", "vaslat_l", "vasint_l", "recfem_l"} <= set(groups["knee_extensors"])
    assert {"soleus_l", "gasmed_l", "gaslat_l"} <= set(groups["ankle_plantarflexors"])
    assert {"tibant_l"} <= set(groups["ankle_dorsiflexors"])
    assert {"glmed1_l", "glmed2_l", "glmed3_l"} <= set(groups["hip_abductors"])
    assert "soleus_l" not in groups["knee_crossing"] and "gasmed_l" not in groups["hip_crossing"]
    assert all(m.endswith("_l") for ms in groups.values() for m in ms)
    assert set(groups["hip_flexors"]).isdisjoint(groups["hip_extensors"])


def test_strength_scaling_equals_opensim_with_the_changed_model(uhlrich, rng):
    """Scale max isometric forces in OpenSim, re-equilibrate, compare with the scaled tables."""
    from mcmc_coord.opensim_io.reference_tools import TrialModel
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    factors = strength_factors(uhlrich, SIMULATED_AGEING)
    assert (factors < 1).sum() > 20
    scaled = scale_strength(uhlrich, factors, "aged")
    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    model = TrialModel(prepare_spec(cfg), trial_files(cfg))
    for mu, f in zip(model.built.muscles, factors):
        mu.setMaxIsometricForce(mu.getMaxIsometricForce() * f)
    model.built.state = model.built.model.initSystem()
    a = rng.uniform(0.01, 1.0, uhlrich.n_muscles)
    for frame in (3, 25):
        eq = model.equilibrium(frame, a)
        cell, frac = interpolation_weights(uhlrich.activation_grid, a[None])
        tendon = interpolate_table(scaled.tendon_force[frame], cell, frac)[0]
        assert np.abs(tendon - eq["tendon"]).max() < 1.0
        direct = interpolate_table(scaled.active_capacity[frame], cell, frac)[0]
        np.testing.assert_allclose(direct, eq["capacity"], rtol=2e-3, atol=0.5)
    assert scaled.name == "walking_baseline1+aged"


def test_unknown_group_is_an_error(uhlrich):
    with pytest.raises(ConfigError, match="unknown muscle group"):
        strength_factors(uhlrich, {"quads": 0.5})


def test_contact_force_penalty_matches_moments_and_lowers_the_knee_load(uhlrich):
    """The jcf_penalty effect: alpha 0 is plain SO; a strong penalty still matches the moments
    and lowers the knee's peak. Planted bugs: the penalty on another joint; alpha ignored."""
    from mcmc_coord.diagnosis.effects import JcfPenalty, TrialContext, simulate_weights
    from mcmc_coord.solve import ContactTerm, SOProblem, simulate

    ctx = TrialContext(uhlrich)
    effect = JcfPenalty("jcf_penalty", "alpha", 0.0, 50.0, 0.0, batched=False, kind="objective")
    sims = effect.simulate(ctx, np.array([0.0, 50.0]))
    plain = simulate_weights(uhlrich, np.ones((1, uhlrich.n_muscles)), None)
    np.testing.assert_allclose(sims.loads["knee"][0], plain.loads["knee"][0], rtol=1e-6, atol=1e-3)
    bw = uhlrich.body_weight_n
    assert sims.loads["knee"][1].max() < sims.loads["knee"][0].max() - 0.1 * bw
    strong = simulate(uhlrich, SOProblem(np.ones((1, uhlrich.n_muscles)),
                                         contact=ContactTerm(ctx.joints["knee"], "squared", 50.0)))
    assert strong.is_optimal()
    np.testing.assert_allclose(strong.loads.resultant[0, :, uhlrich.joints.index(ctx.joints["knee"])],
                               sims.loads["knee"][1], rtol=1e-9)
