"""Batched weighted static optimisation (pure numpy; no OpenSim, no I/O).

``solve_window`` is the entry point; ``newton`` is the fast batched path, ``qp`` the general
qpsolvers path that cross-checks it.
"""
from .window import SOSolution, SolveError, moment_residual, solve_window

__all__ = ["SOSolution", "SolveError", "moment_residual", "solve_window"]
