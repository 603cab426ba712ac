"""The batched dual Newton solver on synthetic problems with answers known by construction."""
import numpy as np
import pytest

from mcmc_coord.solve import newton, qp


def random_block(rng, B=40, n=14, m=4):
    MA = rng.normal(0, 0.04, (n, m)) * (rng.random((n, m)) < 0.6)
    cap = rng.uniform(200, 3000, (B, n))
    a_true = rng.uniform(0, 0.6, (B, n))
    b = np.einsum("bn,nm->bm", cap * a_true, MA) + rng.normal(0, 5, (B, m))
    ha = 2 * rng.choice([1.0, 10.0, 100.0], (B, n))
    hr = np.full(m, 2.0)
    s = np.ones(m)
    return MA, cap, b, ha, hr, s


def test_interior_solution_matches_closed_form(rng):
    """With no bound active the optimum is x = H^-1 A^T (A H^-1 A^T)^-1 b."""
    MA = rng.normal(0, 0.05, (10, 3))
    cap = np.full((1, 10), 1000.0)
    ha = np.full((1, 10), 2.0)
    hr, s = np.full(3, 2.0), np.ones(3)
    b = np.array([[5.0, -3.0, 2.0]])
    A = np.hstack([MA.T * cap[0], np.diag(s)])
    H = np.concatenate([ha[0], hr])
    x = (A / H) .T @ np.linalg.solve((A / H) @ A.T, b[0])
    assert np.all(np.abs(x[:10]) < 10)  # so the wide bounds below are inactive
    sol = newton.solve_block(MA, cap, b, ha, hr, s, lb=-10.0, ub=10.0)
    assert sol.converged.all()
    np.testing.assert_allclose(np.concatenate([sol.a[0], sol.r[0]]), x, atol=1e-10)


def test_matches_osqp_with_active_bounds(rng):
    MA, cap, b, ha, hr, s = random_block(rng)
    sol = newton.solve_block(MA, cap, b, ha, hr, s, 0.0, 1.0)
    assert sol.converged.all() and sol.residual.max() < 1e-9
    ref = qp.solve_frame(MA, cap, np.zeros_like(cap), b, ha, hr, s, np.zeros_like(cap), np.ones_like(cap))
    assert np.abs(sol.a - ref.a).max() < 1e-6
    assert np.abs(sol.r - ref.r).max() < 1e-5
    # some bounds really are active, otherwise the test would not test them
    assert ((sol.a <= 1e-12) | (sol.a >= 1 - 1e-12)).any()


def test_saturated_muscles_leave_the_rest_to_reserves(rng):
    """Moments no muscle set can reach are met exactly, by the reserves."""
    MA, cap, b, ha, hr, s = random_block(rng, B=5)
    b = b * 200.0
    sol = newton.solve_block(MA, cap, b, ha, hr, s, 0.0, 1.0)
    assert sol.converged.all()
    moments = (cap * sol.a) @ MA + s * sol.r
    np.testing.assert_allclose(moments, b, atol=1e-8)
    assert np.abs(sol.r).max() > 10.0


def test_warm_start_gives_same_answer_in_fewer_iterations(rng):
    MA, cap, b, ha, hr, s = random_block(rng)
    cold = newton.solve_block(MA, cap, b, ha, hr, s, 0.0, 1.0)
    warm = newton.solve_block(MA, cap, b * 1.01, ha, hr, s, 0.0, 1.0, lam0=cold.lam)
    again = newton.solve_block(MA, cap, b * 1.01, ha, hr, s, 0.0, 1.0)
    np.testing.assert_allclose(warm.a, again.a, atol=1e-9)
    assert warm.iterations.sum() <= again.iterations.sum()


def test_bound_per_problem_is_respected(rng):
    MA, cap, b, ha, hr, s = random_block(rng, B=8)
    lb = np.clip(rng.uniform(-0.1, 0.3, cap.shape), 0, None)
    ub = np.clip(lb + 0.04, None, 1)
    sol = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub)
    assert sol.converged.all()
    assert np.all(sol.a >= lb - 1e-15) and np.all(sol.a <= ub + 1e-15)
    ref = qp.solve_frame(MA, cap, np.zeros_like(cap), b, ha, hr, s, lb, ub)
    assert np.abs(sol.a - ref.a).max() < 1e-6


def test_qp_path_reports_missing_solver():
    with pytest.raises(qp.QPSolverError, match="not installed"):
        qp.solve_frame(np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 2)), np.ones(1), np.ones((1, 2)),
                       np.ones(1), np.ones(1), np.zeros((1, 2)), np.ones((1, 2)), solver="no-such-solver")


def test_linear_cost_term_matches_osqp(rng):
    """A linear term (EMG tracking: gamma (a - e)^2 = gamma a^2 - 2 gamma e a + const) in both paths."""
    MA, cap, b, ha, hr, s = random_block(rng, B=10)
    qa = -rng.uniform(0, 2, cap.shape)
    sol = newton.solve_block(MA, cap, b, ha, hr, s, 0.0, 1.0, qa=qa)
    assert sol.converged.all()
    ref = qp.solve_frame(MA, cap, np.zeros_like(cap), b, ha, hr, s, np.zeros_like(cap), np.ones_like(cap), qa=qa)
    assert np.abs(sol.a - ref.a).max() < 1e-6


@pytest.mark.parametrize("p", [1.5, 3.0, 4.0])
def test_cost_exponent_matches_a_general_nlp_solver(p):
    """min sum w a^p + w_r r^2 s.t. moments, 0 <= a <= 1 (iteratively reweighted QPs on the Newton
    path) vs scipy's SLSQP on the same problem: same cost to 0.1 %, activations to 0.01."""
    from scipy.optimize import minimize

    from mcmc_coord.solve import SOProblem, solve

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=1, per_leg=6, seed=7, tendon="rigid")
    weights = np.random.default_rng(1).choice([1.0, 10.0], (2, trial.n_muscles))
    sol = solve(trial, SOProblem(weights, exponent=p))
    assert sol.converged.all() and sol.moment_residual.max() < 1e-8
    MA, cap, pas = trial.moment_arms[0], trial.active_capacity[0, 0], trial.passive_force[0, 0]
    M, C = MA.shape
    s = trial.reserve_strength
    b = trial.id_moments[0] - pas @ MA
    for k in range(2):
        def cost(x):
            return (weights[k] * np.abs(x[:M]) ** p).sum() + (x[M:] ** 2).sum()

        cons = {"type": "eq", "fun": lambda x: (cap * x[:M]) @ MA + s * x[M:] - b}
        ref = minimize(cost, np.concatenate([np.full(M, 0.1), np.zeros(C)]), constraints=[cons],
                       bounds=[(0, 1)] * M + [(None, None)] * C, method="SLSQP", options={"ftol": 1e-15, "maxiter": 3000})
        ours = np.concatenate([sol.activations[k, 0], sol.reserves[k, 0]])
        assert cost(ours) <= cost(ref.x) * (1 + 1e-3) + 1e-9
        assert np.abs(sol.activations[k, 0] - ref.x[:M]).max() < 0.01


def test_line_search_finds_the_root_of_the_directional_derivative(rng):
    # random piecewise-linear derivatives, many with narrow bands and steep pieces (the EMG case
    # where halving and regula falsi both stalled)
    B, n = 400, 30
    h = rng.uniform(2, 200, (B, n))
    lb = rng.uniform(0, 0.5, (B, n)) * (rng.random((B, n)) < 0.5)
    width = np.where(rng.random((B, n)) < 0.3, rng.uniform(0, 0.03, (B, n)), rng.uniform(0, 1, (B, n)))
    ub = np.minimum(1.0, lb + width)
    t = rng.normal(0, 50, (B, n))
    g = rng.normal(0, 1, (B, n)) * 10 ** rng.uniform(0, 4, (B, n))
    k_reserve = rng.uniform(0, 10, B)
    shift = rng.uniform(-1e4, -1, B) - (g * np.clip(t / h, lb, ub)).sum(axis=1)

    def derivative(alpha):
        return (g * np.clip((t + alpha[:, None] * g) / h, lb, ub)).sum(axis=1) + k_reserve * alpha + shift

    slope0, slope1 = derivative(np.zeros(B)), derivative(np.ones(B))
    assert np.all(slope0 < 0)
    inside = slope1 > 0
    assert 50 < inside.sum() < B  # both cases occur
    root = newton._derivative_root(t[inside], g[inside], h[inside], lb[inside], ub[inside],
                                   k_reserve[inside], slope0[inside])
    alpha = np.ones(B)
    alpha[inside] = root
    assert np.all((alpha > 0) & (alpha <= 1))
    scale = np.abs(slope0) + np.abs(slope1)
    assert np.max(np.abs(derivative(alpha)[inside]) / scale[inside]) < 1e-10


@pytest.mark.parametrize("B", [1, 7, 40])
def test_fast_path_agrees_with_the_reference_implementation(rng, B):
    """``solve_block``'s numpy path (fewer numpy calls) against ``solve_block_reference`` (the plain numpy
    version it replaced): the same operations in the same order, so activations, reserves,
    multipliers and iteration counts agree bit for bit (the documented bound is 1e-12), on problems
    with active bounds, per-row bounds, a linear term, per-row reserve weights, a warm start, and
    rows that converge at different iterations. Planted bugs: the reserve curvature as s / hr
    (not s^2 / hr); the multipliers of a gathered subset not written back; converged rows still
    counted as iterating."""
    from mcmc_coord.solve.newton import solve_block_reference

    MA, cap, b, ha, hr, s = random_block(rng, B=B, n=30, m=6)
    lb = np.clip(rng.uniform(-0.2, 0.2, cap.shape), 0, None)
    ub = np.clip(lb + rng.uniform(0.05, 1.0, cap.shape), None, 1)
    qa = rng.normal(0, 0.5, cap.shape)
    hr_rows = rng.uniform(1.0, 4.0, (B, 6))
    s = rng.uniform(0.5, 2.0, 6)
    b[::3] *= 30.0  # some rows saturate and take longer
    cold = solve_block_reference(MA, cap, b, ha, hr_rows, s, lb, ub, qa=qa)
    cases = [dict(), dict(lam0=cold.lam * 0.9), dict(max_iter=2)]
    for kw in cases:
        fast = newton.solve_block(MA, cap, b, ha, hr_rows, s, lb, ub, qa=qa, kernel="numpy", **kw)
        ref = solve_block_reference(MA, cap, b, ha, hr_rows, s, lb, ub, qa=qa, **kw)
        for name in ("a", "r", "lam", "residual", "iterations", "converged"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=f"{name} {kw}")
        assert np.abs(fast.a - ref.a).max() <= 1e-12
    if B > 1:
        assert np.ptp(cold.iterations) > 0  # rows do leave the iteration at different times


def test_window_fast_path_matches_the_reference_on_a_trial(monkeypatch):
    """The whole window (41-frame-like synthetic trial, compliant tendons, warm starts across
    frames): activations and moment residuals of the numpy fast path agree with the reference's to 1e-12
    (in fact exactly)."""
    from mcmc_coord.solve import SOProblem, solve

    from synthetic import synthetic_trial

    trial = synthetic_trial()
    w = 10.0 ** np.random.default_rng(5).integers(0, 3, (12, trial.n_muscles))
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")  # the numpy path (the compiled kernel: test_kernel.py)
    fast = solve(trial, SOProblem(w))
    monkeypatch.setattr(newton, "solve_block", newton.solve_block_reference)
    ref = solve(trial, SOProblem(w))
    assert fast.iterations.max() >= 2
    np.testing.assert_array_equal(fast.activations, ref.activations)
    np.testing.assert_array_equal(fast.moment_residual, ref.moment_residual)
    assert np.abs(fast.activations - ref.activations).max() <= 1e-12


def test_the_one_frame_loop_gives_the_plain_arrays_through_its_other_paths():
    """The pair-constraint path with every tie inactive (NaN ratios) and the p = 2 rows of a
    mixed cost-exponent batch (the reweighted sweeps) run the same Newton frame loop as the plain
    problem, so they give its arrays bit for bit. Planted bugs (each checked): the pair path
    without the warm start across frames (iterations differ); the reweighted Hessian off by a
    factor (``p/2 w a^(p-2)``: the p = 2 rows differ)."""
    from mcmc_coord.solve import SOProblem, Ties, solve
    from mcmc_coord.solve.structure import coordinate_blocks

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=8, per_leg=6, seed=1)
    w = 10.0 ** np.random.default_rng(2).integers(0, 3, (6, trial.n_muscles))
    plain = solve(trial, SOProblem(w))
    ms = max(coordinate_blocks(trial.moment_arms), key=lambda b: b.muscles.size).muscles
    idle_ties = Ties(ms[:1], ms[1:2], np.full((trial.n_frames, 1), np.nan))
    tied = solve(trial, SOProblem(w, ties=idle_ties))
    p = np.array([2.0, 3.0, 2.0, 1.5, 2.0, 2.5])
    mixed = solve(trial, SOProblem(w, exponent=p))
    assert plain.iterations.max() >= 2 and mixed.converged.all() and not np.allclose(mixed.activations[1], plain.activations[1])
    names = ("activations", "forces", "reserves", "dual_residual", "moment_residual")
    for name in names + ("iterations", "converged"):
        np.testing.assert_array_equal(getattr(tied, name), getattr(plain, name), err_msg=f"ties: {name}")
    rows = p == 2.0
    for name in names:
        np.testing.assert_array_equal(getattr(mixed, name)[rows], getattr(plain, name)[rows], err_msg=f"p = 2: {name}")
    assert tied.info["pair_bound_conflicts"] == 0 and "pair_bound_conflicts" not in plain.info


@pytest.mark.parametrize("form", ["squared", "linear"])
def test_a_contact_term_over_several_blocks_is_solved_as_one_system(form):
    """The synthetic trial's knee force depends on both legs' muscles, which are separate
    coordinate blocks: the term couples them, so the Newton path must solve those blocks as one
    system and reach the QP's optimum. Planted bug (the old behaviour): each block solved alone
    with the others' current activations; activations then differed from the QP's by 0.14
    (squared form) while the squared form still reported itself optimal."""
    from synthetic import synthetic_trial

    from mcmc_coord.solve import ContactTerm, SOProblem, simulate

    trial = synthetic_trial()
    w = np.random.default_rng(1).choice([1.0, 10.0, 100.0], size=(3, trial.n_muscles))
    term = ContactTerm("knee_l", form, 2.0)
    fast = simulate(trial, SOProblem(w, contact=term))
    slow = simulate(trial, SOProblem(w, contact=term, backend="qp"))
    assert np.abs(fast.solution.activations - slow.solution.activations).max() < 1e-8
    assert len(fast.solution.info["blocks"]) < len(simulate(trial, SOProblem(w)).solution.info["blocks"])
    if form == "squared":
        assert fast.is_optimal()
