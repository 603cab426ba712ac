"""All weights 1 with the reference run's settings vs the published MATLAB outputs (reference_so/),
and the fast path vs qpsolvers/osqp on random weight vectors over the whole window."""
import numpy as np
import pytest

from mcmc_coord.contact import joint_loads
from mcmc_coord.formats import read_storage
from mcmc_coord.solve import SOProblem, moment_residual, solve

pytestmark = pytest.mark.slow

BODIES = {"hip": "femur", "walker_knee": "tibia", "patellofemoral": "patella", "ankle": "talus"}


@pytest.fixture(scope="module")
def reference(data_dir):
    base = data_dir / "uhlrich2022_sub1" / "reference_so"
    return {
        "forces": read_storage(base / "results_forces.sto"),
        "states": read_storage(base / "results_states.sto"),
        "reactions": read_storage(base / "results_JointReaction_JointRxn_ReactionLoads.sto"),
    }


@pytest.fixture(scope="module")
def reference_solution(prepared):
    trial = prepared("uhlrich2022_sub1_reference")
    return trial, solve(trial, SOProblem(np.ones((1, trial.n_muscles)), report="reference"))


def test_same_frames_as_the_reference(reference_solution, reference):
    trial, _ = reference_solution
    np.testing.assert_allclose(trial.time, reference["forces"].time, atol=1e-9)


def test_muscle_forces_of_the_twenty_strongest_muscles(reference_solution, reference):
    trial, sol = reference_solution
    ref = reference["forces"].columns(trial.muscles)
    ours = sol.reported_forces[0]
    top = np.argsort(-ref.max(axis=0))[:20]
    for m in top:
        r = np.corrcoef(ref[:, m], ours[:, m])[0, 1]
        rmse = np.sqrt(np.mean((ref[:, m] - ours[:, m]) ** 2)) / trial.max_isometric_force[m]
        assert r >= 0.99, (trial.muscles[m], r)
        assert rmse <= 0.02, (trial.muscles[m], rmse)


def test_activations(reference_solution, reference):
    trial, sol = reference_solution
    ref = reference["states"].columns([f"/forceset/{m}/activation" for m in trial.muscles])
    assert np.abs(ref - sol.reported_activations[0]).max() < 0.02


@pytest.mark.parametrize("side", ["l", "r"])
def test_hip_knee_ankle_contact_forces(reference_solution, reference, side):
    trial, sol = reference_solution
    loads = joint_loads(trial, sol.actuator_forces("reference"))
    for base in ("hip", "walker_knee", "ankle"):
        joint, body = f"{base}_{side}", f"{BODIES[base]}_{side}"
        ref = np.linalg.norm(reference["reactions"].columns([f"{joint}_on_{body}_in_{body}_f{a}" for a in "xyz"]), axis=1)
        ours = loads.resultant[0, :, trial.joints.index(joint)]
        assert np.abs(ref - ours).max() / trial.body_weight_n <= 0.015, joint


def test_consistent_forces_match_the_moments_the_reference_report_misses(reference_solution, reference):
    """Our default forces balance the ID moments to round-off; the reference's post-hoc report
    does not (it re-equilibrates after solving)."""
    trial, sol = reference_solution
    assert sol.moment_residual.max() < 1e-6
    ref = reference["forces"]
    ref_forces = ref.columns(trial.muscles)[None]
    ref_reserves = ref.columns([f"{c}_reserve" for c in trial.coordinates])[None]
    assert moment_residual(trial, ref_forces, ref_reserves).max() > 1.0


def test_fast_path_equals_osqp_on_200_weight_vectors(uhlrich):
    rng = np.random.default_rng(2024)
    weights = rng.choice([1.0, 10.0, 100.0], (200, uhlrich.n_muscles))
    fast = solve(uhlrich, SOProblem(weights))
    slow = solve(uhlrich, SOProblem(weights, backend="qp"))
    assert fast.converged.all() and fast.info["qp_fallbacks"] == 0
    assert np.abs(fast.activations - slow.activations).max() <= 1e-5
    assert fast.moment_residual.max() <= 1e-6 and slow.moment_residual.max() <= 1e-6
    assert fast.is_optimal() and slow.is_optimal(eps_dual=1e-5)
