"""The compiled Newton kernel (numba) against the numpy path, the reference implementation: the same
optimum to 1e-12 on activations, reserves, multipliers and moments, the same iteration counts, and
the kernel selection with its fallback."""
import numpy as np
import pytest

from mcmc_coord.errors import SolveError
from mcmc_coord.solve import kernels, newton

from window_paths import SOLUTION_ARRAYS, per_frame, window_and_per_frame

pytest.importorskip("numba")
from mcmc_coord.solve import compiled  # noqa: E402


def two_legs(rng, B=60, per_leg=24, leg=5, pelvis=3):
    """A block shaped like the Uhlrich one: two legs' muscles, each crossing a few coordinates of
    its own leg, all with small moment arms about the pelvis coordinates that couple the legs (so
    the Jacobian's Cholesky factor has fill, and the elimination order matters)."""
    m = pelvis + 2 * leg
    n = 2 * per_leg
    MA = np.zeros((n, m))
    for side in range(2):
        for k in range(per_leg):
            i = side * per_leg + k
            crossed = pelvis + side * leg + rng.choice(leg, size=rng.integers(1, 4), replace=False)
            MA[i, crossed] = rng.normal(0, 0.05, crossed.size)
            MA[i, :pelvis] = rng.normal(0, 5e-4, pelvis)
    cap = rng.uniform(200, 3000, (B, n))
    a_true = rng.uniform(0, 0.6, (B, n))
    b = (cap * a_true) @ MA + rng.normal(0, 5, (B, m))
    ha = 2 * rng.choice([1.0, 10.0, 100.0], (B, n))
    lb = np.clip(rng.uniform(-0.2, 0.2, (B, n)), 0, None)
    ub = np.clip(lb + rng.uniform(0.02, 1.0, (B, n)), None, 1)
    hr = rng.uniform(1.0, 4.0, (B, m))
    s = np.concatenate([np.full(pelvis, 100.0), np.ones(2 * leg)])
    qa = rng.normal(0, 0.5, (B, n))
    return MA, cap, b, ha, hr, s, lb, ub, qa


def agree(fast, ref, MA, cap, s):
    """The kernel's solution equals the reference's: to 1e-12 on activations and moments (muscles'
    and reserves', relative to the largest) where both reached the round-off floor (residual
    <= 1e-11: most rows), and everywhere within what the stopping test allows (both stop at the
    first iterate with a moment residual <= tol, 1e-9 N.m, so two such iterates may differ by
    ~tol / (cap |MA|) ~ 1e-11). Multipliers to 1e-12 relative; iterations and convergence equal."""
    exact = (fast.residual <= 1e-11) & (ref.residual <= 1e-11)
    assert exact.mean() > 0.5
    da = np.abs(fast.a - ref.a).max(axis=1)
    moments = lambda sol: (cap * sol.a) @ MA + s * sol.r  # noqa: E731
    dm = np.abs(moments(fast) - moments(ref)).max(axis=1) / np.abs(moments(ref)).max()
    assert da[exact].max() <= 1e-12 and dm[exact].max() <= 1e-12
    assert da.max() <= 1e-10 and dm.max() <= 1e-10
    assert np.abs(fast.lam - ref.lam).max() <= 1e-12 * np.abs(ref.lam).max()
    np.testing.assert_array_equal(fast.iterations, ref.iterations)
    np.testing.assert_array_equal(fast.converged, ref.converged)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_agrees_with_the_numpy_path_on_coupled_legs(seed):
    """Active bounds, narrow per-row bands, a linear term, per-row reserve weights, a cold and a
    warm start: the compiled kernel finds the numpy path's optimum to 1e-12, in the same number
    of iterations, and its moments (muscles and reserves) match the targets to round-off. Planted
    bugs (each checked): a sign flip of the reserves' term in the moment residual; the reserve
    curvature dropped from the Jacobian's diagonal; the Cholesky factor without its fill (the
    symbolic factorisation's update of the coupled rows removed); a muscle leaving the free set
    added to the kept Jacobian instead of taken away."""
    rng = np.random.default_rng(seed)
    MA, cap, b, ha, hr, s, lb, ub, qa = two_legs(rng)
    ref = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa, kernel="numpy")
    fast = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa, kernel="numba")
    assert ref.converged.all() and ref.iterations.max() >= 3 and np.ptp(ref.iterations) > 0
    assert ((ref.a <= lb + 1e-12) | (ref.a >= ub - 1e-12)).any()  # bounds really are active
    agree(fast, ref, MA, cap, s)
    assert np.abs((cap * fast.a) @ MA + s * fast.r - b).max() <= 1e-9  # the moments are matched
    np.testing.assert_allclose(fast.t, cap * (fast.lam @ MA.T) - qa, rtol=0, atol=1e-12 * np.abs(fast.t).max())
    warm = dict(lam0=ref.lam * 0.9)
    agree(newton.solve_block(MA, cap, b * 1.01, ha, hr, s, lb, ub, qa=qa, kernel="numba", **warm),
          newton.solve_block(MA, cap, b * 1.01, ha, hr, s, lb, ub, qa=qa, kernel="numpy", **warm), MA, cap, s)


def test_kernel_stops_where_the_numpy_path_stops():
    """``max_iter`` caps both the same way: the rows that have not converged are reported so, with
    the same residual order of magnitude and the same iteration counts."""
    rng = np.random.default_rng(3)
    MA, cap, b, ha, hr, s, lb, ub, qa = two_legs(rng, B=30)
    ref = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa, max_iter=1, kernel="numpy")
    fast = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa, max_iter=1, kernel="numba")
    assert not ref.converged.all()
    np.testing.assert_array_equal(fast.converged, ref.converged)
    np.testing.assert_array_equal(fast.iterations, ref.iterations)
    np.testing.assert_allclose(fast.residual, ref.residual, rtol=1e-8)


def ring(rng, n=30, m=9):
    """Muscles crossing neighbouring coordinates of a ring: any elimination order makes fill."""
    MA = np.zeros((n, m))
    for i in range(n):
        MA[i, [i % m, (i + 1) % m]] = rng.normal(0, 0.05, 2)
    return MA


@pytest.mark.parametrize("shape", ["two_legs", "ring"])
def test_symbolic_factor_holds_every_nonzero_of_the_cholesky_factor(shape):
    """On the elimination order, the structural nonzeros (with fill) cover numpy's Cholesky factor
    of a Jacobian with that coupling, and the kernel's factorisation solves it to round-off.
    Planted bug: the fill update dropped (the ring's factor then misses entries)."""
    rng = np.random.default_rng(4)
    MA = two_legs(rng)[0] if shape == "two_legs" else ring(rng)
    st = compiled.Structure.of(MA)
    MAo = MA[:, st.order]
    w = rng.uniform(0.5, 2.0, MA.shape[0])
    J = (MAo.T * w) @ MAo + np.diag(rng.uniform(1e-3, 1e-2, MA.shape[1]))
    U = np.linalg.cholesky(J).T
    pattern = compiled.symbolic_factor(MAo != 0.0)
    assert np.all(np.abs(U[np.triu(~pattern, 1)]) <= 1e-15 * np.abs(U).max())
    assert pattern.sum() < MA.shape[1] * (MA.shape[1] - 1) // 2  # the order keeps some zeros
    F = rng.normal(size=MA.shape[1])
    step = np.empty_like(F)
    assert compiled._cholesky_solve(J.copy(), st.factor_cols, st.factor_count, F, step)
    np.testing.assert_allclose(step, -np.linalg.solve(J, F), rtol=1e-10)


def test_window_kernel_agrees_with_the_numpy_path(monkeypatch):
    """A whole compliant-tendon window (warm starts across frames, capacities equilibrated at the
    previous frame's activations): activations, forces, reserves and moments from the compiled
    kernel and the numpy path agree to 1e-12, with the same iterations."""
    from mcmc_coord.solve import SOProblem, solve

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=8, per_leg=8, seed=3)
    w = 10.0 ** np.random.default_rng(6).integers(0, 3, (16, trial.n_muscles))
    fast = solve(trial, SOProblem(w))
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")
    ref = solve(trial, SOProblem(w))
    assert ref.iterations.max() >= 2 and ref.is_optimal() and fast.is_optimal()
    assert np.abs(fast.activations - ref.activations).max() <= 1e-12
    fmax = trial.max_isometric_force.max()
    assert np.abs(fast.forces - ref.forces).max() <= 1e-12 * fmax
    moments = lambda sol: np.einsum("sfm,fmc->sfc", sol.forces, trial.moment_arms) + sol.reserve_actuation  # noqa: E731
    scale = np.abs(trial.id_moments).max()
    assert np.abs(moments(fast) - moments(ref)).max() <= 1e-12 * scale
    assert np.abs(moments(fast) - trial.id_moments[None]).max() <= 1e-12 * scale
    np.testing.assert_array_equal(fast.iterations, ref.iterations)


def test_kernel_selection_and_fallback(monkeypatch):
    """MCMC_COORD_KERNEL picks the kernel; without it numba is used when installed and numpy
    otherwise; a bad value, or numba asked for where it is missing, is a one-line SolveError."""
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    assert kernels.default_kernel() == "numba"
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")
    assert kernels.default_kernel() == "numpy"
    monkeypatch.setenv("MCMC_COORD_KERNEL", "cuda")
    with pytest.raises(SolveError, match="expected one of numba, numpy"):
        kernels.default_kernel()
    monkeypatch.setattr(kernels, "_load", lambda: None)
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numba")
    with pytest.raises(SolveError, match="numba is not installed"):
        kernels.default_kernel()
    monkeypatch.delenv("MCMC_COORD_KERNEL")
    assert kernels.default_kernel() == "numpy"
    rng = np.random.default_rng(5)
    MA, cap, b, ha, hr, s, lb, ub, qa = two_legs(rng, B=4)
    sol = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa)  # the numpy path, no kernel
    assert sol.converged.all() and sol.t is None


def test_compiled_interpolation_gives_the_numpy_bits(monkeypatch):
    """The capacities and passive forces at the previous activations (compliant tendons), compiled
    and in numpy: the same operations, so the same bits, at grid points, between them, and beyond
    the grid on both sides. Planted bug: the lower weight as ``(grid[hi] - x) / (grid[hi] -
    grid[lo])`` (equal to ``1 - frac`` in exact arithmetic, not in the last bits)."""
    from mcmc_coord.solve.structure import frame_capacity

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=3, per_leg=6, seed=2)
    rng = np.random.default_rng(7)
    a = rng.uniform(-0.1, 1.1, (40, trial.n_muscles))
    a[:5] = trial.activation_grid[rng.integers(0, trial.activation_grid.size, (5, trial.n_muscles))]
    for f in range(trial.n_frames):
        monkeypatch.setenv("MCMC_COORD_KERNEL", "numba")
        fast = frame_capacity(trial, f, a)
        monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")
        ref = frame_capacity(trial, f, a)
        for x, y in zip(fast, ref):
            np.testing.assert_array_equal(x, y)


def test_kernel_stationarity_is_the_kkt_check():
    """The stationarity residual the kernel returns is ``kkt.stationarity_residual`` of its own
    solution, bit for bit (the window's dual residual comes from it). Planted bug: the upper
    bound's sign test flipped (``max(-g, 0)`` at the upper bound)."""
    from mcmc_coord.solve.kkt import stationarity_residual

    rng = np.random.default_rng(8)
    MA, cap, b, ha, hr, s, lb, ub, qa = two_legs(rng, B=40)
    sol = newton.solve_block(MA, cap, b, ha, hr, s, lb, ub, qa=qa, kernel="numba")
    assert (sol.a >= ub - 1e-12).any() and (sol.a <= lb + 1e-12).any()
    np.testing.assert_array_equal(sol.stationarity, stationarity_residual(sol.a, ha, sol.t, lb, ub))
    assert sol.stationarity.max() < 1e-12


def test_warm_up_compiles_the_kernels(monkeypatch):
    """``kernels.warm_up`` (a run's parent calls it before starting workers) readies the numba
    kernels (the compiled window too), and does nothing but name the kernel on the numpy path."""
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    assert kernels.warm_up() == "numba"
    assert compiled._rows.signatures and compiled.interpolate_tables.signatures and compiled.window.signatures
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numpy")
    assert kernels.warm_up() == "numpy"


def test_numba_is_imported_by_the_first_solve_not_by_the_package():
    """``import mcmc_coord.solve`` stays numpy-only (numba takes about a second to import); the
    first solve on the numba kernel imports it. Planted bug: ``from . import compiled`` at the top
    of ``solve/kernels.py``."""
    import subprocess
    import sys

    code = ("import sys, numpy as np, mcmc_coord, mcmc_coord.solve; assert 'numba' not in sys.modules; "
            "from mcmc_coord.solve import newton; "
            "newton.solve_block(np.ones((2, 1)), np.ones((1, 2)), np.ones((1, 1)), np.ones((1, 2)), np.ones(1), "
            "np.ones(1), 0.0, 1.0, kernel='numba'); assert 'numba' in sys.modules")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("tendon", ["compliant", "rigid"])
def test_compiled_window_gives_the_per_frame_paths_bits(monkeypatch, tendon):
    """The whole window in one compiled call (``window._CompiledWindow``) against the per-frame
    path (the one the numpy reference agrees with): every array of the solution the same bits, on
    two leg blocks, reserve-only coordinates, an idle muscle, per-sample bounds, a linear cost,
    strengths and the reference report. Planted bugs: the right-hand side summed in a loop instead
    of numpy's BLAS (``np.dot``: other last bits), the strengths left off the passive forces."""
    from mcmc_coord.solve import SOProblem, solve

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=7, per_leg=7, seed=4, tendon=tendon)
    trial.moment_arms[:, 3] = 0.0  # an idle muscle: its activation is its bound or the linear term's
    S, F, M = 12, trial.n_frames, trial.n_muscles
    rng = np.random.default_rng(9)
    w = 10.0 ** rng.integers(0, 3, (S, M))
    lb = rng.uniform(0, 0.05, (S, F, M))
    problem = SOProblem(w, bounds=(lb, np.minimum(1.0, lb + rng.uniform(0.3, 1.0, lb.shape))),
                        linear=rng.normal(0, 0.3, (F, M)), strength=rng.uniform(0.8, 1.2, (S, M)), report="reference")
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    fast = solve(trial, problem)
    per_frame(monkeypatch)
    ref = solve(trial, problem)
    assert ref.is_optimal() and ref.iterations.max() >= 2 and not ref.info["qp_fallbacks"]
    for name in SOLUTION_ARRAYS:
        assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), name


def test_compiled_window_hands_over_to_the_per_frame_path_and_back(monkeypatch):
    """A frame where a problem does not converge goes to the per-frame path (its qpsolvers
    fallback), which hands its activations and multipliers back to the compiled window for the
    next frame: at a tolerance only some (sample, frame) problems reach, the same bits as the
    per-frame path throughout. Planted bug: the compiled window restarts from its own multipliers,
    not the per-frame path's (``warm``)."""
    from mcmc_coord.solve import SOProblem

    from synthetic import synthetic_trial

    trial = synthetic_trial(frames=8, per_leg=6, seed=5)
    w = 10.0 ** np.random.default_rng(2).integers(0, 3, (10, trial.n_muscles))
    problem = SOProblem(w, tol=5e-15)
    fast, ref, calls = window_and_per_frame(monkeypatch, trial, problem)
    assert 0 < ref.info["qp_fallbacks"] < ref.converged.size // 2 and len(calls) > 2
    assert fast.info["qp_fallbacks"] == ref.info["qp_fallbacks"]
    for name in SOLUTION_ARRAYS[:8]:
        assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), name
