"""The compiled window against the per-frame path, for the tests that compare their bits
(``test_kernel``, ``test_irls_window``): one spy on the window's calls, one switch to the
per-frame path, one list of the solution's arrays."""
from mcmc_coord.solve import solve, window

SOLUTION_ARRAYS = ("activations", "reserves", "forces", "reserve_actuation", "moment_residual", "dual_residual",
                   "iterations", "converged", "reported_activations", "reported_forces")


def per_frame(monkeypatch):
    """Solve by the per-frame path only (the compiled window switched off)."""
    monkeypatch.setattr(window._CompiledWindow, "of", classmethod(lambda cls, *args: None))


def window_and_per_frame(monkeypatch, trial, problem):
    """(compiled window's solution, per-frame path's solution, the first frame of every compiled
    window call) of ``problem`` (numba kernel); the monkeypatches undone after."""
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    calls = []
    run = window._CompiledWindow.run
    monkeypatch.setattr(window._CompiledWindow, "run", lambda self, first, *a: calls.append(first) or run(self, first, *a))
    fast = solve(trial, problem)
    monkeypatch.undo()
    per_frame(monkeypatch)
    ref = solve(trial, problem)
    monkeypatch.undo()
    return fast, ref, calls
