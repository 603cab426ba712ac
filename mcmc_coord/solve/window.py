"""Weighted static optimisation over a trial window, for a batch of weight vectors at once.

Frames are solved in order because compliant tendons carry state: at frame k each muscle is
equilibrated at its own activation of frame k-1 (frame 0: ``initial_activation``), exactly the
reference procedure, but for every weight vector of the batch in one vectorised step. The
solution keeps its own optimality residuals so it can be asked whether it is optimal.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from ..errors import SolveError
from ..trial import PreparedTrial
from . import newton
from .frame import IRLS_MAX, IRLS_TOL, Frame, FrameResult, newton_frame, newton_frame_exponent, qp_frame
from .kkt import exponent_floor, moment_residual
from .newton import default_kernel
from .structure import frame_capacity, merged_blocks, reported_tendon_force, trial_blocks
from .terms import ContactTerm, FrameContact, Ties
from .variants import LengthVariants


@dataclass
class SOSolution:
    """Result of ``solve(trial, SOProblem)``; S weight vectors x F frames.

    activations (S,F,M), reserves (S,F,C) reserve controls, forces (S,F,M) tendon forces that
    balance the moments (``cap * a + passive``), reserve_actuation (S,F,C) in N.m or N.
    moment_residual (S,F): max |moment error| over coordinates (N.m); dual_residual (S,F): max
    violation of stationarity/bound-multiplier signs; iterations, converged (S,F).
    reported_* : the reference implementation's post-hoc report (activations clamped at the
    muscle's minimum, tendon force after re-equilibrating at that activation), when asked for.
    """

    activations: np.ndarray
    reserves: np.ndarray
    forces: np.ndarray
    reserve_actuation: np.ndarray
    moment_residual: np.ndarray
    dual_residual: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    reported_activations: np.ndarray | None = None
    reported_forces: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def is_optimal(self, eps_moment: float = 1e-6, eps_dual: float = 1e-6) -> bool:
        return bool(np.all(self.moment_residual <= eps_moment) and np.all(self.dual_residual <= eps_dual))

    def reported(self, report: str = "consistent") -> tuple[np.ndarray, np.ndarray]:
        """(activations, muscle forces), each (S, F, M), as ``report`` says they are reported:
        ``"consistent"`` (they match the moments) or ``"reference"`` (the reference procedure's)."""
        if report == "consistent":
            return self.activations, self.forces
        if self.reported_forces is None:
            raise SolveError("no reference-style report was computed (solve with report='reference')")
        return self.reported_activations, self.reported_forces

    def actuator_forces(self, report: str = "consistent") -> np.ndarray:
        """(S, F, M + C): muscle forces then reserve actuations, the order of the reaction map."""
        return np.concatenate([self.reported(report)[1], self.reserve_actuation], axis=2)


def check_problem_arrays(trial: PreparedTrial, weights: np.ndarray, bounds, strength):
    """Weights (S, M) positive and finite, bounds (F, M) or (S, F, M) within [0, 1], strengths
    positive; returns them as arrays (bounds broadcast to (1 or S, F, M))."""
    weights = np.atleast_2d(np.asarray(weights, dtype=float))
    if weights.shape[1] != trial.n_muscles:
        raise SolveError(f"weights have {weights.shape[1]} columns; the trial has {trial.n_muscles} muscles")
    if not np.all(np.isfinite(weights)) or np.any(weights <= 0):
        raise SolveError("weights must be positive and finite")
    S, F, M = weights.shape[0], trial.n_frames, trial.n_muscles
    if bounds is None:
        lb, ub = np.zeros((1, F, M)), np.ones((1, F, M))
    else:
        lb, ub = (np.asarray(x, dtype=float) for x in bounds)
        lb, ub = (x[None] if x.ndim == 2 else x for x in (lb, ub))
        try:
            lb, ub = np.broadcast_to(lb, (lb.shape[0], F, M)), np.broadcast_to(ub, (ub.shape[0], F, M))
        except ValueError:
            raise SolveError(f"bounds must have shape (F, M) or (S, F, M) with F={F}, M={M}") from None
        if lb.shape[0] not in (1, S) or ub.shape[0] not in (1, S):
            raise SolveError("per-sample bounds need one (F, M) block per weight vector")
        if np.any(lb > ub + 1e-12) or np.any(lb < 0) or np.any(ub > 1):
            raise SolveError("activation bounds must satisfy 0 <= lb <= ub <= 1")
    if strength is not None:
        strength = np.broadcast_to(np.asarray(strength, dtype=float), (S, M))
        if np.any(strength <= 0):
            raise SolveError("strength factors must be positive")
    return weights, lb, ub, strength


@dataclass(frozen=True)
class WindowProblem:
    """An ``SOProblem`` resolved against its trial (``SOProblem.resolved``): arrays of fixed
    shape, defaults filled in, what the frame loop reads.

    weights (S, M); lb, ub, linear (1 or S, F, M); strength (S, M) or None; exponent (S,) or None
    (p = 2); reserve_weights (C,); contact None when absent or alpha = 0.
    """

    weights: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    linear: np.ndarray
    reserve_weights: np.ndarray
    strength: np.ndarray | None = None
    exponent: np.ndarray | None = None
    variants: LengthVariants | None = None
    ties: Ties | None = None
    contact: ContactTerm | None = None
    report: str = "consistent"
    backend: str = "newton"
    qp_solver: str = "osqp"
    tol: float = 1e-9

    @property
    def extended(self) -> bool:
        return self.ties is not None or self.contact is not None


@dataclass
class _Window:
    """The outputs being filled frame by frame."""

    activations: np.ndarray
    forces: np.ndarray
    reserves: np.ndarray
    dual: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    reported_activations: np.ndarray | None
    reported_forces: np.ndarray | None
    fallbacks: int = 0
    conflicts: int = 0

    @classmethod
    def empty(cls, S: int, F: int, M: int, C: int, reference: bool) -> _Window:
        return cls(np.zeros((S, F, M)), np.zeros((S, F, M)), np.zeros((S, F, C)), np.zeros((S, F)),
                   np.zeros((S, F), dtype=np.int32), np.ones((S, F), dtype=bool),
                   np.zeros((S, F, M)) if reference else None, np.zeros((S, F, M)) if reference else None)


def _solve_window(trial: PreparedTrial, problem: WindowProblem) -> SOSolution:
    """Solve ``min sum_i w_i a_i^2 + w_r sum_c r_c^2`` s.t. moments matched, ``lb <= a <= ub``
    (and the problem's other terms) frame by frame. Frames are solved in order because compliant
    tendons carry state: frame k's capacities are equilibrated at frame k-1's activations."""
    S, M = problem.weights.shape
    F, C = trial.n_frames, len(trial.coordinates)
    blocks, idle = trial_blocks(trial.moment_arms)
    maps = None if problem.contact is None else problem.contact.maps(trial)
    if maps is not None:  # the joint's force couples the muscles it depends on, whatever block they are in
        blocks = merged_blocks(blocks, np.nonzero(np.any(maps[0] != 0.0, axis=(0, 1)))[0])
    blocks = tuple(blocks)
    fixed = _FixedParts.of(trial, problem, blocks)
    out = _Window.empty(S, F, M, C, problem.report == "reference")
    a_prev = np.full((S, M), trial.initial_activation)
    warm: dict = {}
    compiled = _CompiledWindow.of(trial, problem, blocks, idle, fixed)
    f = 0
    while f < F:
        if compiled is not None:
            f = compiled.run(f, a_prev, warm, out)
            if f == F:
                break
        frame = _frame(trial, f, problem, a_prev, blocks, maps, fixed)
        a = np.zeros((S, M)) if f == 0 or problem.exponent is None else out.activations[:, f - 1].copy()
        if idle.size:
            a[:, idle] = np.clip(-frame.q[:, idle] / frame.ha[:, idle], frame.lb[:, idle], frame.ub[:, idle])
        r = np.empty((S, C))
        res = _solve_frame(frame, problem, a_prev, a, r, warm, out)
        _store(trial, problem, out, f, frame, a, r, res)
        a_prev = a
        f += 1
    if compiled is not None and out.reported_forces is not None:
        for f in range(F):  # the reference report, from the stored activations (as ``_store``)
            _report(trial, problem, out, f, out.activations[:, f])
    actuation = out.reserves * trial.reserve_strength
    info = {"blocks": [b.coordinates.tolist() for b in blocks], "qp_fallbacks": out.fallbacks,
            "kernel": default_kernel() if problem.backend == "newton" else None}
    if problem.extended:
        info["pair_bound_conflicts"] = int(out.conflicts)
    return SOSolution(out.activations, out.reserves, out.forces, actuation,
                      moment_residual(trial, out.forces, actuation), out.dual, out.iterations, out.converged,
                      out.reported_activations, out.reported_forces, info)


@dataclass(frozen=True)
class _FixedParts:
    """What every frame of one solve reads that does not change from frame to frame, formed once
    per solve instead of once per frame (the per-call cost a small batch pays): the Hessian
    ``2 w``, ``2 w_r``, the (S, F, M) views of the linear cost and bounds, and each block's moment
    arms (F, n, c; formed when first read: the compiled window reads its own, cached, copy). The
    same values, so the same bits, as forming them frame by frame."""

    ha: np.ndarray
    hr: np.ndarray
    linear: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    moment_arms: np.ndarray
    blocks: tuple
    kernel: str  # ``default_kernel()``, read once per solve

    @classmethod
    def of(cls, trial: PreparedTrial, problem: WindowProblem, blocks) -> _FixedParts:
        S, M = problem.weights.shape
        F = trial.n_frames
        return cls(2.0 * problem.weights, 2.0 * problem.reserve_weights,
                   *(np.broadcast_to(x, (S, F, M)) for x in (problem.linear, problem.lb, problem.ub)),
                   trial.moment_arms, blocks, default_kernel())

    @functools.cached_property
    def block_arms(self) -> tuple[np.ndarray, ...]:
        return tuple(np.ascontiguousarray(self.moment_arms[:, b.muscles][:, :, b.coordinates]) for b in self.blocks)


def _frame(trial: PreparedTrial, f: int, problem: WindowProblem, a_prev: np.ndarray, blocks, maps,
           fixed: _FixedParts) -> Frame:
    """Frame ``f``'s QP data, with capacities equilibrated at the previous activations ``a_prev``."""
    cap, passive = frame_capacity(trial, f, a_prev, problem.variants, fixed.kernel)
    if problem.strength is not None:
        cap, passive = cap * problem.strength, passive * problem.strength
    contact = None
    if problem.contact is not None:
        contact = FrameContact(maps[0][f], maps[1][f], problem.contact.form, problem.contact.alpha,
                               trial.body_weight_n)
    return Frame(f, trial.moment_arms[f], trial.id_moments[f], trial.reserve_strength, blocks, cap, passive,
                 fixed.ha, fixed.hr, fixed.linear[:, f], fixed.lb[:, f], fixed.ub[:, f],
                 None if problem.ties is None else problem.ties.at(f), contact,
                 tuple(x[f] for x in fixed.block_arms))


def _solve_frame(frame: Frame, problem: WindowProblem, a_prev, a, r, warm: dict, out: _Window) -> FrameResult:
    """The Newton path for every problem, then qpsolvers for those it left (backend "qp": all)."""
    S = a.shape[0]
    if problem.backend == "newton":
        if problem.exponent is None:
            res = newton_frame(frame, a, r, warm, problem.tol)
        else:
            res = newton_frame_exponent(frame, problem.weights, problem.exponent, a_prev, a, r, warm, problem.tol)
        stuck = np.nonzero(~res.converged)[0]
        if stuck.size and problem.exponent is not None:
            raise SolveError(f"frame {frame.index}: {stuck.size} cost-exponent problems did not converge")
        out.fallbacks += stuck.size
    else:
        res = FrameResult(np.zeros(S), np.zeros(S, dtype=np.int32), np.ones(S, dtype=bool))
        stuck = np.arange(S)
    out.conflicts += res.conflicts
    if stuck.size:
        a[stuck], r[stuck], res.stationarity[stuck] = qp_frame(frame.rows(stuck), problem.qp_solver)
        res.converged[stuck] = True
    return res


def _store(trial: PreparedTrial, problem: WindowProblem, out: _Window, f: int, frame: Frame, a, r,
           res: FrameResult):
    out.activations[:, f], out.forces[:, f], out.reserves[:, f] = a, frame.cap * a + frame.passive, r
    out.dual[:, f], out.iterations[:, f], out.converged[:, f] = res.stationarity, res.iterations, res.converged
    if out.reported_forces is not None:
        _report(trial, problem, out, f, a)


def _report(trial: PreparedTrial, problem: WindowProblem, out: _Window, f: int, a: np.ndarray):
    """The reference implementation's report of frame ``f`` at the solved activations ``a``."""
    out.reported_activations[:, f] = np.clip(a, trial.min_activation, 1.0)
    force = reported_tendon_force(trial, f, a, problem.variants)
    out.reported_forces[:, f] = force * (1.0 if problem.strength is None else problem.strength)


def _irls_args(problem: WindowProblem, block_sizes: list[int], compiled) -> tuple | None:
    """The cost exponent's arguments of ``compiled.window``: the exponents (S,), their activation
    floors (S,), whether numpy's ``power`` takes its fast path for the (S, M) reweighting and for
    each muscle block's (S, n) check (``compiled.exponent_fast_path``), ``IRLS_TOL``, ``IRLS_MAX``;
    empty ones for p = 2. None when numpy's power is not one loop for these shapes (the per-frame
    path then solves the window)."""
    S, M = problem.weights.shape
    if problem.exponent is None:
        return np.zeros(0), np.zeros(0), False, np.zeros(len(block_sizes), dtype=bool), IRLS_TOL, IRLS_MAX
    fast = [compiled.exponent_fast_path(S, n) for n in (M, *block_sizes)]
    if any(x is None for x in fast):
        return None
    p = compiled.kernel_array(problem.exponent)
    return (p, compiled.kernel_array(exponent_floor(p)[:, 0]), fast[0], np.array(fast[1:], dtype=bool),
            IRLS_TOL, IRLS_MAX)


@dataclass
class _CompiledWindow:
    """A window on the Newton backend and the numba kernel, without pair constraints, contact
    term or length variants (with or without a cost exponent), solved frame after frame inside
    ``compiled.window``: one call instead of 41 frames of Python (per frame and block: the
    capacities, the right-hand side, the kernel's gathers, the stores; 12 ms of a 10-sample
    solve's 22; for a cost exponent, per frame about 24 reweighted sweeps of them). The same
    operations, so the same bits, as the per-frame path (``tests/test_kernel.py``,
    ``tests/test_irls_window.py``), which takes over at a frame where a problem does not converge
    (its qpsolvers fallback; for a cost exponent its ``SolveError``) and hands back after it."""

    keys: tuple  # the per-frame path's ``warm`` key of each muscle block: (its index, its coordinates)
    args: tuple  # the plan's arrays
    fixed_args: tuple  # the trial's and the problem's arrays, between the plan's and the outputs
    lam: np.ndarray  # (K, S, c) each muscle block's multipliers at the last frame solved here

    @classmethod
    def of(cls, trial: PreparedTrial, problem: WindowProblem, blocks, idle, fixed: _FixedParts):
        if (problem.backend != "newton" or problem.extended or problem.variants is not None
                or fixed.kernel != "numba"):
            return None
        from . import kernels

        compiled = kernels.compiled()
        S, M = problem.weights.shape
        F = trial.n_frames
        muscled = [k for k, b in enumerate(blocks) if b.muscles.size]
        if not muscled:
            return None
        irls = _irls_args(problem, [blocks[k].muscles.size for k in muscled], compiled)
        if irls is None:
            return None
        plan = compiled.WindowPlan.of(blocks, lambda: (tuple(fixed.block_arms[k] for k in muscled),
                                                       tuple(blocks[k].muscles for k in muscled),
                                                       tuple(blocks[k].coordinates for k in muscled)))
        reserve_only = np.array([c for b in blocks if not b.muscles.size for c in b.coordinates], dtype=np.int64)
        idle_a = np.zeros((S, F, idle.size))
        for f in range(F if idle.size else 0):  # numpy's clip, as the per-frame path (the sign of zero on a tie)
            idle_a[:, f] = np.clip(-fixed.linear[:, f][:, idle] / fixed.ha[:, idle], fixed.lb[:, f][:, idle],
                                   fixed.ub[:, f][:, idle])
        f64 = compiled.kernel_array
        strength = np.zeros((0, M)) if problem.strength is None else f64(problem.strength)
        fixed_args = (trial.tendon != "rigid",
                      f64(trial.activation_grid), f64(trial.active_capacity), f64(trial.passive_force),
                      f64(np.broadcast_to(trial.min_activation, (M,))), strength, f64(trial.id_moments),
                      f64(trial.reserve_strength), reserve_only, compiled.kernel_array(idle, np.int64), idle_a,
                      f64(fixed.ha), f64(fixed.hr), f64(problem.linear), f64(problem.lb), f64(problem.ub),
                      f64(problem.weights), *irls, float(problem.tol), newton.MAX_ITER)
        lam = np.zeros((len(muscled), S, plan.coordinates.shape[1]))
        return cls(tuple((k, blocks[k].coordinates.size) for k in muscled), plan.kernel_args(), fixed_args, lam)

    def run(self, first: int, a_prev: np.ndarray, warm: dict, out: _Window) -> int:
        """Frames ``first`` onwards, from the activations ``a_prev`` (updated in place) and the
        multipliers in ``warm`` (the per-frame path's, when it solved the frame before); returns
        the frame it stopped at (the number of frames, or one the per-frame path must solve, with
        ``warm`` holding the multipliers it starts from)."""
        from . import kernels

        for i, key in enumerate(self.keys):
            if key in warm:
                self.lam[i, :, :key[1]] = warm[key]
        stop = kernels.compiled().window(first, a_prev, self.lam, *self.args, *self.fixed_args, out.activations,
                                         out.forces, out.reserves, out.dual, out.iterations, out.converged)
        for i, key in enumerate(self.keys):
            warm[key] = self.lam[i, :, :key[1]].copy()
        return int(stop)
