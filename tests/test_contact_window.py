"""The squared contact term solved as three pseudo-coordinates (``problem.contact_as_coordinates``):
the compiled window solves it in one call, and its solution is the per-frame contact path's
(``window._solve_window`` on the problem with its contact term, ``frame._newton_block``'s three
rows). Synthetic trial (no OpenSim), and one prepared trial."""
import numpy as np
import pytest

from mcmc_coord.contact import joint_loads
from mcmc_coord.solve import ContactTerm, SOProblem, Ties, solve, window
from mcmc_coord.solve.problem import contact_as_coordinates

from synthetic import synthetic_trial

ARRAYS = ("activations", "forces", "reserves", "reserve_actuation", "moment_residual", "dual_residual",
          "reported_activations", "reported_forces")


def _problem(trial, joint, alpha, seed, S=8, **kw):
    """Weights over two decades, per-sample bounds, strengths, a linear cost, the reference report."""
    rng = np.random.default_rng(seed)
    F, M = trial.n_frames, trial.n_muscles
    lb = rng.uniform(0, 0.05, (S, F, M))
    return SOProblem(10.0 ** rng.integers(0, 3, (S, M)), bounds=(lb, np.minimum(1.0, lb + rng.uniform(0.3, 1.0, lb.shape))),
                     linear=rng.normal(0, 0.2, (F, M)), strength=rng.uniform(0.7, 1.3, (S, M)), report="reference",
                     contact=ContactTerm(joint, "squared", alpha), **kw)


def _per_frame_contact(trial, problem):
    """The per-frame contact path: the window on the problem as resolved, with its contact term."""
    return window._solve_window(trial, problem.resolved(trial))


def _frames_in_python(monkeypatch, trial, problem):
    """``solve`` and how many frames it sent through the per-frame path (``window._frame``)."""
    calls = []
    frame = window._frame
    monkeypatch.setattr(window, "_frame", lambda *a: calls.append(a[1]) or frame(*a))
    sol = solve(trial, problem)
    monkeypatch.setattr(window, "_frame", frame)
    return sol, len(calls)


def _assert_same(trial, joint, new, old):
    """Every array of the two solutions and the joint's force agree to 1e-12 of their scale (the
    moment residual: of the moments'; the scaled dual residual: 1e-12 absolute). On this machine
    they are the same bits at even batch sizes. At odd ones OpenBLAS rounds the extended block's
    right-hand side, one product ``P @ [MA, Geff^T]`` where the per-frame path has two, in other
    last bits, and activations differ by up to 3e-14 (the diagnosis' 367 contact solves: 296 the
    same bits, the rest within 1.2e-13 in activation)."""
    for name in ARRAYS:
        a, b = getattr(new, name), getattr(old, name)
        # the residuals are round-off themselves: the moment residual's scale is the moments'
        scale = {"moment_residual": np.abs(trial.id_moments).max(), "dual_residual": 0.0}.get(name, np.abs(b).max())
        assert a.shape == b.shape, name
        assert np.abs(a - b).max() <= 1e-12 * (1.0 + scale), name
    j = trial.joints.index(joint)
    knee_new, knee_old = (joint_loads(trial, s.actuator_forces("reference")).resultant[..., j] for s in (new, old))
    assert np.abs(knee_new - knee_old).max() <= 1e-12 * np.abs(knee_old).max()
    np.testing.assert_array_equal(new.iterations, old.iterations)
    assert new.converged.all() and old.converged.all()
    assert new.info["blocks"] == old.info["blocks"] and new.info["pair_bound_conflicts"] == old.info["pair_bound_conflicts"]


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
@pytest.mark.parametrize("alpha,S", [(0.5, 8), (5.0, 5), (50.0, 8)])
def test_squared_contact_term_as_coordinates_is_the_per_frame_contact_path(monkeypatch, kernel, alpha, S):
    """The synthetic trial's knee force depends on both legs (two blocks, merged), with reserve-only
    coordinates; with the numba kernel no frame goes through Python. Planted bugs: the
    pseudo-reserves' weight ``2 alpha / BW^2`` (the Hessian's, not the weight's), ``+c0`` as their
    "inverse-dynamics moment"; they move activations by 0.2 and by 0.09 to 0.4."""
    monkeypatch.setenv("MCMC_COORD_KERNEL", kernel)
    trial = synthetic_trial(frames=7, per_leg=7, seed=4)
    problem = _problem(trial, "knee_l", alpha, seed=int(alpha * 10), S=S)
    assert contact_as_coordinates(trial, problem.resolved(trial)) is not None
    new, python_frames = _frames_in_python(monkeypatch, trial, problem)
    old = _per_frame_contact(trial, problem)
    assert python_frames == (0 if kernel == "numba" else trial.n_frames)
    assert old.is_optimal() and new.is_optimal() and not old.info["qp_fallbacks"] and new.info["kernel"] == kernel
    assert new.reserves.shape == (S, trial.n_frames, len(trial.coordinates))
    _assert_same(trial, "knee_l", new, old)
    plain = solve(trial, SOProblem(problem.weights, bounds=problem.bounds, linear=problem.linear,
                                   strength=problem.strength))
    assert np.abs(new.activations - plain.activations).max() > 1e-3  # the term did something


def test_pair_constraints_with_the_contact_term_as_coordinates():
    """Pair constraints merge columns of the extended block the same way (the per-frame path, the
    compiled window refusing ties)."""
    trial = synthetic_trial(frames=6, per_leg=6, seed=2)
    ratio = np.where(np.arange(trial.n_frames)[:, None] == 3, np.nan, [[1.0, 0.5]])  # pair 0 free at frame 3
    problem = _problem(trial, "knee_r", 5.0, seed=7, ties=Ties(np.array([0, 7]), np.array([2, 9]), ratio))
    new, old = solve(trial, problem), _per_frame_contact(trial, problem)
    tied = np.arange(trial.n_frames) != 3
    np.testing.assert_allclose(new.activations[:, tied, 0], new.activations[:, tied, 2], rtol=1e-12)
    _assert_same(trial, "knee_r", new, old)


def test_where_it_is_not_the_same_problem_the_per_frame_contact_path_solves_it():
    """An idle muscle (no moment arm) that carries the knee force is held at its bound by the
    per-frame path, with its force fixed in the term; as a coordinate it would become a variable
    of the block: another problem. So are the linear form and the qpsolvers backend. Planted bug:
    no check of the idle muscles (activations then differ by 0.33)."""
    trial = synthetic_trial(frames=6, per_leg=6, seed=3)
    trial.moment_arms[:, 4] = 0.0
    problem = _problem(trial, "knee_l", 5.0, seed=1)
    new, old = solve(trial, problem), _per_frame_contact(trial, problem)
    for name in ARRAYS:
        assert getattr(new, name).tobytes() == getattr(old, name).tobytes(), name
    assert contact_as_coordinates(trial, problem.resolved(trial)) is None
    plain = synthetic_trial(frames=6, per_leg=6, seed=3)
    for change in ({"contact": ContactTerm("knee_l", "linear", 5.0)}, {"backend": "qp"}):
        changed = SOProblem(problem.weights, **{"contact": problem.contact, **change})
        assert contact_as_coordinates(plain, changed.resolved(plain)) is None
    assert contact_as_coordinates(plain, SOProblem(problem.weights).resolved(plain)) is None


@pytest.mark.slow
def test_prepared_trial_knee_penalty_as_coordinates(prepared):
    """GC5_ss1 (the diagnosis' trial, one block of 16 coordinates and 80 muscles) with the
    jcf_penalty effect's knee and alphas."""
    from mcmc_coord.diagnosis.effects import TrialContext

    trial = prepared("bicer2022_gc5_ss1")
    knee = TrialContext(trial).joints["knee"]
    for alpha, S in ((2.0, 1), (40.0, 4)):
        problem = _problem(trial, knee, alpha, seed=int(alpha), S=S)
        assert contact_as_coordinates(trial, problem.resolved(trial)) is not None
        _assert_same(trial, knee, solve(trial, problem), _per_frame_contact(trial, problem))
