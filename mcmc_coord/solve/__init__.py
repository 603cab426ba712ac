"""Batched weighted static optimisation (numpy, and numba kernels where installed; no OpenSim, no I/O).

An ``SOProblem`` carries every input of the optimisation (weights, bounds, linear term, reserve
weights, strengths, exponent, length variants, pair constraints, contact term, report mode) and
checks itself against a trial; ``solve(trial, problem)``, the one entry point, returns a
self-checking ``SOSolution`` and ``simulate(trial, problem)`` the solution with its joint contact
forces.

Modules, each importing only those before it: ``compiled`` (the numba kernels: the Newton loop,
the tables' interpolation, a plain window's frame loop), ``kernels`` (which implementation runs: numba, or the numpy reference;
``MCMC_COORD_KERNEL``), ``kkt`` (optimality residuals), ``terms`` (pair constraints, contact
term), ``structure`` (blocks, capacities), ``variants`` (length variants), ``newton`` (the batched
block solver), ``qp`` (qpsolvers), ``frame`` (one frame: the one Newton loop over blocks, the
qpsolvers path), ``window`` (frame by frame), ``problem`` (``SOProblem``, ``solve``, ``simulate``).
"""
from ..errors import SolveError
from .kkt import moment_residual
from .problem import Simulation, SOProblem, require_optimal, simulate, solve
from .terms import ContactTerm, Ties
from .window import SOSolution

__all__ = ["ContactTerm", "SOProblem", "Ties", "SOSolution", "Simulation", "SolveError", "moment_residual", "require_optimal",
           "simulate", "solve"]
