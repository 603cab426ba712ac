"""The cost exponent (p != 2) in the compiled window against the per-frame path, the one the numpy
reference agrees with (``frame.newton_frame_exponent``): the same reweighted sweeps, so every
array of the solution the same bits; numpy's ``power`` (its fast path for some shapes) mirrored
bit for bit; and the hand-over to the per-frame path where a frame does not converge, which for
a cost exponent ends in its ``SolveError``."""
import numpy as np
import pytest

from mcmc_coord.errors import SolveError
from mcmc_coord.solve import SOProblem, frame, solve, window
from mcmc_coord.solve.kkt import exponent_floor, stationarity_residual

from synthetic import synthetic_trial
from window_paths import SOLUTION_ARRAYS, per_frame, window_and_per_frame

pytest.importorskip("numba")
from mcmc_coord.solve import compiled  # noqa: E402

#: exponents the diagnosis' grid reaches, and the ones numpy's power fast path gives exact forms
#: for (p - 2 = -1, 0, 0.5, 1, 2: p = 1 is not a valid exponent)
EXPONENTS = (1.2, 1.5, 2.0, 2.5, 3.0, 3.7, 4.0)


def _both(monkeypatch, trial, problem):
    """(compiled window, per-frame path) solutions of ``problem``; asserts the window ran once."""
    fast, ref, calls = window_and_per_frame(monkeypatch, trial, problem)
    assert calls == [0]
    return fast, ref


def _problem(trial, p, seed=9, weak=None):
    """Weights over three decades, per-sample bounds, strength factors (``weak``: a muscle group
    at 0.3 of its strength in the rows ``weak[0]``), the reference report (a cost exponent takes
    no linear cost)."""
    S, F, M = len(p), trial.n_frames, trial.n_muscles
    rng = np.random.default_rng(seed)
    w = 10.0 ** rng.integers(0, 3, (S, M))
    lb = rng.uniform(0, 0.05, (S, F, M))
    strength = rng.uniform(0.8, 1.2, (S, M))
    if weak is not None:
        strength[np.ix_(weak[0], weak[1])] = 0.3
    return SOProblem(w, bounds=(lb, np.minimum(1.0, lb + rng.uniform(0.3, 1.0, lb.shape))),
                     strength=strength, exponent=np.asarray(p, float),
                     report="reference")


@pytest.mark.parametrize("tendon", ["compliant", "rigid"])
def test_exponent_window_gives_the_per_frame_paths_bits(monkeypatch, tendon):
    """A batch mixing p = 1.5, 3, 4 (with a weak muscle group), 2 and others, on two leg blocks,
    reserve-only coordinates and an idle muscle: every array of the solution the same bits as
    the per-frame path's, including the dual residual (the KKT check with the gradient of
    ``w a^p``) and the iterations (the largest over the sweeps). Planted bugs: no geometric
    damping for p > 2 (``h = h_new``), the stationarity checked as for p = 2 (``_stationarity``
    with the reweighted Hessian), the gradient of ``w a^p`` reassociated."""
    trial = synthetic_trial(frames=7, per_leg=7, seed=4, tendon=tendon)
    trial.moment_arms[:, 3] = 0.0  # an idle muscle
    p = [1.5, 3.0, 4.0, 4.0, 2.0, 2.5, 1.2, 3.7, 1.5, 3.0]
    fast, ref = _both(monkeypatch, trial, _problem(trial, p, weak=([3, 9], [0, 1, 2, 8, 9])))
    assert ref.is_optimal() and ref.converged.all() and ref.iterations.max() >= 2
    for name in SOLUTION_ARRAYS:
        assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), name


@pytest.mark.parametrize("p", [4.0, 2.5, 1.5])
def test_exponent_window_one_row_gives_the_per_frame_paths_bits(monkeypatch, p):
    """One row alone (the diagnosis' pair search re-solves failed batches row by row): numpy's
    ``power`` then takes its fast path (``x * x`` for p = 4, ``sqrt`` for p = 2.5, not libm's
    ``pow``), and the window must too. Planted bug: ``_npy_power`` always ``x ** y`` (p = 4 and
    2.5 then differ in the last bits: on this trial some of the rare values where ``x * x`` or
    ``sqrt(x)`` is not libm's ``pow`` reach the solution)."""
    trial = synthetic_trial(frames=10, per_leg=10, seed=1)  # values where x * x != pow(x, 2) reach the solution
    fast, ref = _both(monkeypatch, trial, _problem(trial, [p], seed=2, weak=([0], [0, 1, 2])))
    # converged, moments matched (not ``is_optimal``: at p = 2.5 the IRLS stop, 1e-9 on the
    # activations, leaves a dual residual of ~2e-6 on this trial, the per-frame path's own)
    assert ref.converged.all() and ref.moment_residual.max() <= 1e-6
    for name in SOLUTION_ARRAYS:
        assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), name


@pytest.mark.parametrize("S", [1, 6])
def test_compiled_reweighting_and_check_are_numpys(S):
    """The compiled reweighting (``irls_weights``, its damped update) and KKT check with the
    exponent give numpy's bits, for one row (numpy's power fast path) and several (libm's pow),
    at every exponent, with activations below and above the floor. Planted bugs: the fast path
    ignored; the gradient reassociated (``p * 0.5 * h * (x ** e * a)``, not numpy's left to right)."""
    rng = np.random.default_rng(S)
    n = 40
    for p0 in EXPONENTS:
        p = np.full(S, p0)
        a = rng.uniform(0, 1, (S, n))
        a[:, :4] = rng.uniform(0, 2e-2, (S, 4))  # below the floors
        w = 10.0 ** rng.integers(0, 3, (S, n))
        floor = np.ascontiguousarray(exponent_floor(p)[:, 0])
        fast = compiled.exponent_fast_path(S, n)
        h = np.empty((S, n))
        compiled._irls_weights(w, a, p, floor, fast, h)
        assert h.tobytes() == frame.irls_weights(w, a, p).tobytes(), p0
        a2 = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
        ref = np.where(p[:, None] > 2.0, np.sqrt(h * frame.irls_weights(w, a2, p)), frame.irls_weights(w, a2, p))
        compiled._damped_weights(w, a2, p, floor, fast, h)
        assert h.tobytes() == ref.tobytes(), p0
        t = rng.normal(0, 1, (S, n))
        lb, ub = np.zeros((S, n)), np.ones((S, n))
        a2[:, :3], a2[:, 3:6] = 0.0, 1.0  # at the bounds
        kkt = np.empty(S)
        compiled._stationarity_exponent(2.0 * w, t, a2, lb, ub, p, floor, fast, kkt)
        assert kkt.tobytes() == stationarity_residual(a2, 2.0 * w, t, lb, ub, p).tobytes(), p0
    assert compiled.exponent_fast_path(1, n) is True  # numpy 2.4's layout; the probe follows numpy's


def _window_stops(monkeypatch) -> list[int]:
    """The frames the compiled window stops at, appended as it runs (numba kernel)."""
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    stops: list[int] = []
    run = window._CompiledWindow.run
    monkeypatch.setattr(window._CompiledWindow, "run", lambda self, *a: stops.append(run(self, *a)) or stops[-1])
    return stops


def test_exponent_window_hands_over_to_the_per_frame_path(monkeypatch):
    """A frame where a Newton solve does not converge (a tolerance only some problems reach) is
    handed to the per-frame path, from the compiled window's activations and multipliers, and
    there a cost-exponent batch raises ``SolveError`` (``diagnosis.pairs._solve_rows`` then
    solves its rows alone): the same error, at the same frame with the same count of problems,
    as the per-frame path alone, after the compiled window solved the frames before it. Planted
    bugs: the compiled window storing the unconverged frame (no hand-over, no error); the IRLS
    limit not handed over (``settled`` ignored)."""
    trial = synthetic_trial(frames=8, per_leg=6, seed=5)
    S = 8
    w = 10.0 ** np.random.default_rng(2).integers(0, 3, (S, trial.n_muscles))
    problem = SOProblem(w, exponent=np.linspace(1.5, 3.5, S), tol=2e-14)
    stops = _window_stops(monkeypatch)
    with pytest.raises(SolveError) as fast:
        solve(trial, problem)
    monkeypatch.undo()
    per_frame(monkeypatch)
    with pytest.raises(SolveError) as ref:
        solve(trial, problem)
    assert str(fast.value) == str(ref.value)
    assert len(stops) == 1 and str(ref.value).startswith(f"frame {stops[0]}:") and stops[0] > 0


def test_exponent_window_hands_over_at_the_sweep_limit(monkeypatch):
    """A frame whose sweeps reach ``IRLS_MAX`` without settling goes to the per-frame path too
    (whose ``SolveError`` it is), at the same frame. Planted bug: the window storing a frame that
    did not settle."""
    trial = synthetic_trial(frames=5, per_leg=6, seed=5)
    S = 4
    w = 10.0 ** np.random.default_rng(3).integers(0, 3, (S, trial.n_muscles))
    problem = SOProblem(w, exponent=np.array([1.5, 3.0, 4.0, 3.5]))
    monkeypatch.setattr(window, "IRLS_MAX", 3)
    monkeypatch.setattr(frame, "IRLS_MAX", 3)
    stops = _window_stops(monkeypatch)
    with pytest.raises(SolveError) as fast:
        solve(trial, problem)
    monkeypatch.setattr(window._CompiledWindow, "of", classmethod(lambda cls, *args: None))
    with pytest.raises(SolveError) as ref:
        solve(trial, problem)
    assert str(fast.value) == str(ref.value) and stops == [0]


def test_exponent_window_uses_the_warmed_up_signature(monkeypatch):
    """A cost-exponent solve calls ``compiled.window`` with the argument types ``warm_up``
    compiles (so a worker loads the cached code instead of compiling another version, 30-60 s):
    no new signature after it. Planted bug: the resolved exponent passed as it is (a read-only
    broadcast, another array type), not through ``kernel_array``."""
    from mcmc_coord.solve import kernels

    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    kernels.warm_up()
    before = set(compiled.window.signatures)
    trial = synthetic_trial(frames=3, per_leg=5, seed=1)
    solve(trial, SOProblem(np.ones((2, trial.n_muscles)), exponent=3.0))
    assert set(compiled.window.signatures) == before
