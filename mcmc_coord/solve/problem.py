"""The static-optimisation problem as one object, and the simulation it gives (solution + loads).

As in qpsolvers, a problem carries every input of the optimisation and can check itself before
any solve; its solution keeps the problem and can say whether it is optimal. ``simulate`` is the
one place where a solve is followed by the contact forces, for every caller (runs, targets,
modes, the diagnosis).

Shapes: S weight vectors, F frames, M muscles, C reserves (the trial's matched coordinates).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..contact import JointLoads, joint_loads
from ..errors import SolveError
from ..trial import PreparedTrial
from .kkt import OPTIMAL_DUAL, OPTIMAL_MOMENT_NM, moment_residual
from .structure import idle_muscles, trial_blocks
from .terms import ContactTerm, Ties
from .variants import LengthVariants
from .window import SOSolution, WindowProblem, _solve_window, check_problem_arrays


@dataclass(frozen=True)
class SOProblem:
    """``min sum_i w_i a_i^p + q.a + sum_c w_r,c r_c^2`` s.t. moments matched, ``lb <= a <= ub``.

    weights: (S, M) per-muscle weights w (> 0).
    bounds: optional (lb, ub), each (F, M) or (S, F, M); default [0, 1].
    linear: optional (F, M) or (S, F, M) linear cost q on activations (EMG tracking).
    reserve_weight: w_r of every reserve, or reserve_weights (C,) per reserve.
    strength: optional (S, M) factors on the maximum isometric force (exact for Millard muscles).
    exponent: the muscles' cost exponent p (scalar or (S,); default 2).
    variants: optional ``variants.LengthVariants``, one per weight vector.
    report: ``"consistent"`` (forces that match the moments) or ``"reference"`` (the reference
        implementation's post-hoc report).
    backend: ``"newton"`` (batched, fast) or ``"qp"`` (qpsolvers per problem, ``qp_solver``).
    ties: optional ``terms.Ties``: pair constraints ``a_i = rho a_j`` (EMG ratio and
        equal-activation pairs), exact, fast path.
    contact: optional ``terms.ContactTerm``: ``alpha |F_joint| / BW`` (linear, by iterative
        linearisation) or ``alpha |F_joint|^2 / BW^2`` (squared, exact) in the objective.
    """

    weights: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    linear: np.ndarray | None = None
    reserve_weight: float = 1.0
    reserve_weights: np.ndarray | None = None
    strength: np.ndarray | None = None
    exponent: Any = None
    variants: LengthVariants | None = None
    report: str = "consistent"
    backend: str = "newton"
    qp_solver: str = "osqp"
    tol: float = 1e-9
    ties: Ties | None = None
    contact: ContactTerm | None = None

    @property
    def n_samples(self) -> int:
        return int(np.atleast_2d(self.weights).shape[0])

    def check(self, trial: PreparedTrial) -> SOProblem:
        """Raise ``SolveError`` naming the first input that does not fit ``trial``; returns self."""
        if self.report not in ("consistent", "reference"):
            raise SolveError(f"unknown report {self.report!r} (consistent or reference)")
        if self.backend not in ("newton", "qp"):
            raise SolveError(f"unknown backend {self.backend!r} (newton or qp)")
        check_problem_arrays(trial, self.weights, self.bounds, self.strength)
        if self.reserve_weights is not None and np.shape(self.reserve_weights) != (len(trial.coordinates),):
            raise SolveError(f"reserve_weights need one value per reserve ({len(trial.coordinates)})")
        if not np.isfinite(self.reserve_weight) or self.reserve_weight <= 0:
            raise SolveError("the reserve weight must be positive and finite")
        return self

    def resolved(self, trial: PreparedTrial) -> WindowProblem:
        """Check the problem against ``trial`` and resolve it into the arrays the solver reads."""
        self.check(trial)
        weights, lb, ub, strength = check_problem_arrays(trial, self.weights, self.bounds, self.strength)
        S, F, M, C = weights.shape[0], trial.n_frames, trial.n_muscles, len(trial.coordinates)
        contact = None if self.contact is None or self.contact.alpha == 0 else self.contact  # alpha = 0 is plain SO
        if self.variants is not None and self.variants.n_samples != S:
            raise SolveError(f"{self.variants.n_samples} length variants for {S} weight vectors")
        p = self._exponent(S)
        if self.ties is not None or contact is not None:
            if p is not None:
                raise SolveError("pair constraints and contact terms need the cost exponent 2")
            if self.ties is not None:
                self.ties.check(trial)
                if np.isin(np.concatenate([self.ties.first, self.ties.second]), idle_muscles(trial.moment_arms)).any():
                    raise SolveError("a pair constraint names a muscle that crosses no matched coordinate")
            if contact is not None:
                contact.check(trial)
        wr = (np.full(C, float(self.reserve_weight)) if self.reserve_weights is None
              else np.asarray(self.reserve_weights, float))
        linear = np.zeros((1, F, M)) if self.linear is None else np.asarray(self.linear, float)
        linear = linear[None] if linear.ndim == 2 else linear
        return WindowProblem(weights, lb, ub, linear, wr, strength, p, self.variants, self.ties, contact,
                             self.report, self.backend, self.qp_solver, self.tol)

    def _exponent(self, S: int) -> np.ndarray | None:
        """The cost exponent per weight vector (S,), or None where it is 2 for all."""
        if self.exponent is None:
            return None
        p = np.broadcast_to(np.asarray(self.exponent, dtype=float), (S,))
        if np.all(p == 2.0):
            return None
        if np.any(p <= 1.0):
            raise SolveError("cost exponent must be > 1")
        if self.backend == "qp" or self.linear is not None:
            raise SolveError("a cost exponent other than 2 is solved by the Newton path without linear terms only")
        return p


@dataclass
class Simulation:
    """A solved problem and the joint loads of its forces."""

    problem: SOProblem
    solution: SOSolution
    loads: JointLoads
    info: dict = field(default_factory=dict)

    def is_optimal(self, eps_moment: float = OPTIMAL_MOMENT_NM, eps_dual: float = OPTIMAL_DUAL) -> bool:
        return self.solution.is_optimal(eps_moment, eps_dual)

    def residuals(self) -> dict:
        """The solver's own checks, for manifests: max moment and dual residual, iterations, fallbacks."""
        sol = self.solution
        return {"max_moment_residual": float(sol.moment_residual.max()),
                "max_dual_residual": float(sol.dual_residual.max()),
                "max_iterations": int(sol.iterations.max()),
                "qp_fallbacks": int(sol.info.get("qp_fallbacks", 0))}


def solve(trial: PreparedTrial, problem: SOProblem) -> SOSolution:
    """Solve ``problem`` on every frame of ``trial`` (the solution keeps its problem in ``info``)."""
    resolved = problem.resolved(trial)
    rewritten = contact_as_coordinates(trial, resolved)
    if rewritten is None:
        sol = _solve_window(trial, resolved)
    else:
        sol = _real_coordinates(trial, _solve_window(*rewritten))
    sol.info["problem"] = problem
    return sol


def contact_as_coordinates(trial: PreparedTrial, problem: WindowProblem) -> tuple[PreparedTrial, WindowProblem] | None:
    """The squared contact term as three more coordinates of ``trial``, or None where that is not
    the same problem (the per-frame contact path then solves it).

    The Newton path adds the term to the block that carries the joint's force as three rows with
    moment arms ``Geff^T``, right-hand side ``-(c0 + Geff (others' forces) + Geff passive)`` and a
    reserve of weight ``alpha / BW^2`` and strength 1 (``frame._newton_block``). A coordinate's
    row is ``M_ID - passive . MA`` with its own reserve. So when no muscle outside that block has a
    nonzero ``Geff`` (no idle muscle carries the force: the window merges every block that does)
    and the block carries it at every frame, the term is exactly three pseudo-coordinates with
    moment arms ``Geff^T`` (F, M, 3), "inverse-dynamics moments" ``-c0``, reserve strength 1 and
    reserve weight ``alpha / BW^2``: a problem without a contact term, which the compiled window
    solves in one call (``window._CompiledWindow``) instead of frame by frame in Python.
    The extended trial is for the window only (its reaction maps stay the trial's: the window
    does not read them); ``_real_coordinates`` cuts the solution back to the trial's. Not
    rewritten: the linear form (a linearisation, not a quadratic), the qpsolvers backend (its own
    extended path) and length variants (untested with it).
    """
    term = problem.contact
    if term is None or term.form != "squared" or problem.backend != "newton" or problem.variants is not None:
        return None
    geff, c0 = term.maps(trial)
    carries = np.any(geff != 0.0, axis=(0, 1))  # (M,)
    _, idle = trial_blocks(trial.moment_arms)
    # an idle muscle is held at its bound, its force fixed in the term; a frame where the block
    # carries no force has no rows
    if carries[idle].any() or not np.all(np.abs(geff[:, :, carries]).max(axis=(1, 2), initial=0.0) > 0.0):
        return None
    extended = dataclasses.replace(
        trial, coordinates=tuple(trial.coordinates) + tuple(f"{term.joint}:force_{x}" for x in "xyz"),
        moment_arms=np.concatenate([trial.moment_arms, geff.transpose(0, 2, 1)], axis=2),
        id_moments=np.concatenate([trial.id_moments, -c0], axis=1),
        reserve_strength=np.concatenate([trial.reserve_strength, np.ones(3)]))
    weights = np.concatenate([problem.reserve_weights, np.full(3, term.alpha / trial.body_weight_n ** 2)])
    return extended, dataclasses.replace(problem, contact=None, reserve_weights=weights)


def _real_coordinates(trial: PreparedTrial, sol: SOSolution) -> SOSolution:
    """A solution on ``contact_as_coordinates``' extended trial as the per-frame contact path
    gives it on ``trial``: its reserves, their actuation and the moment residual of the real
    coordinates, the blocks' real coordinates in ``info``. The reference report reads only muscle
    tables, which the extended trial shares, so it stands as solved."""
    C = len(trial.coordinates)
    reserves = np.ascontiguousarray(sol.reserves[:, :, :C])
    actuation = reserves * trial.reserve_strength
    info = dict(sol.info, blocks=[[c for c in b if c < C] for b in sol.info["blocks"]],
                pair_bound_conflicts=sol.info.get("pair_bound_conflicts", 0))
    return dataclasses.replace(sol, reserves=reserves, reserve_actuation=actuation,
                               moment_residual=moment_residual(trial, sol.forces, actuation), info=info)


def simulate(trial: PreparedTrial, problem: SOProblem) -> Simulation:
    """Solve, then apply the trial's contact-force maps to the reported forces."""
    sol = solve(trial, problem)
    return Simulation(problem, sol, joint_loads(trial, sol.actuator_forces(problem.report)))


def require_optimal(sim: Simulation, what: str) -> Simulation:
    """Raise ``SolveError`` unless every (sample, frame) converged and passes the KKT check."""
    sol = sim.solution
    if not sol.converged.all():
        raise SolveError(f"{what}: {int((~sol.converged).sum())} (sample, frame) problems did not converge")
    if not sim.is_optimal():
        r = sim.residuals()
        raise SolveError(f"{what}: solution not optimal (moment residual {r['max_moment_residual']:.2e} N.m, "
                         f"dual residual {r['max_dual_residual']:.2e}; bounds {OPTIMAL_MOMENT_NM:g} / {OPTIMAL_DUAL:g})")
    return sim
