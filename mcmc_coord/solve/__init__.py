"""Batched weighted static optimisation (pure numpy; no OpenSim, no I/O).

An ``SOProblem`` carries every input of the optimisation (weights, bounds, linear term, reserve
weights, strengths, exponent, length variants, report mode) and checks itself against a trial;
``solve(trial, problem)`` returns a self-checking ``SOSolution`` and ``simulate(trial, problem)``
the solution with its joint contact forces. ``solve_window`` is the same solve with the problem
given as keywords; ``newton`` is the fast batched path, ``qp`` the general qpsolvers path that
cross-checks it.
"""
from .extended import ContactTerm, Ties
from .problem import Simulation, SOProblem, require_optimal, simulate, solve
from .window import SOSolution, SolveError, moment_residual, solve_window

__all__ = ["ContactTerm", "SOProblem", "Ties", "SOSolution", "Simulation", "SolveError", "moment_residual", "require_optimal", "simulate",
           "solve", "solve_window"]
