"""The problem/solution pair: a problem checks itself, simulate = solve + contact forces, and a
production run refuses a solution that is not optimal. Synthetic trial, no OpenSim."""
import dataclasses

import numpy as np
import pytest

from mcmc_coord.contact import joint_loads
from mcmc_coord.solve import SOProblem, SolveError, require_optimal, simulate, solve

from synthetic import synthetic_trial


@pytest.fixture(scope="module")
def trial():
    return synthetic_trial()


def test_simulate_is_solve_then_contact_forces(trial, rng):
    w = rng.choice([1.0, 10.0, 100.0], (4, trial.n_muscles))
    sim = simulate(trial, SOProblem(w))
    direct = solve(trial, SOProblem(w))
    np.testing.assert_array_equal(sim.solution.activations, direct.activations)
    np.testing.assert_array_equal(sim.loads.forces, joint_loads(trial, direct.actuator_forces()).forces)
    assert sim.is_optimal() and sim.solution.info["problem"].weights is w


@pytest.mark.parametrize("change,match", [
    ({"weights": "negative"}, "positive"),
    ({"report": "posthoc"}, "unknown report"),
    ({"backend": "cvx"}, "unknown backend"),
    ({"reserve_weight": float("nan")}, "reserve weight"),
    ({"reserve_weights": np.ones(2)}, "one value per reserve"),
])
def test_problem_checks_itself(trial, change, match):
    base = SOProblem(np.ones((1, trial.n_muscles)))
    if change.get("weights") == "negative":  # the shape depends on the trial
        change = {"weights": -np.ones((1, trial.n_muscles))}
    with pytest.raises(SolveError, match=match):
        dataclasses.replace(base, **change).check(trial)


def test_require_optimal_refuses_a_planted_non_optimum(trial):
    """Planted bug: production code that checks only ``converged`` (a wrong solution passes)."""
    sim = simulate(trial, SOProblem(np.ones((2, trial.n_muscles))))
    assert require_optimal(sim, "ok") is sim
    sim.solution.dual_residual[1, 2] = 1e-3  # a stationarity violation the solver did not see
    with pytest.raises(SolveError, match="not optimal"):
        require_optimal(sim, "chunk 0")


def test_solve_keeps_its_problem(trial):
    problem = SOProblem(np.ones((1, trial.n_muscles)), reserve_weight=2.0)
    assert solve(trial, problem).info["problem"] is problem
