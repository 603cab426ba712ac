"""Weighted static optimisation over a trial window, for a batch of weight vectors at once.

Frames are solved in order because compliant tendons carry state: at frame k each muscle is
equilibrated at its own activation of frame k-1 (frame 0: ``initial_activation``), exactly the
reference procedure, but for every weight vector of the batch in one vectorised step. The
solution keeps its own optimality residuals so it can be asked whether it is optimal.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import SolveError
from ..trial import PreparedTrial
from . import newton, qp
from .structure import coordinate_blocks, frame_capacity, idle_muscles, reported_tendon_force



@dataclass
class SOSolution:
    """Result of ``solve_window``; S weight vectors x F frames.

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


def moment_residual(trial: PreparedTrial, forces: np.ndarray, reserve_actuation: np.ndarray) -> np.ndarray:
    """Max |sum_i F_i r_ic + reserve_c - M_ID,c| per (sample, frame), from forces alone."""
    out = np.empty(forces.shape[:2])
    for f in range(forces.shape[1]):
        moments = forces[:, f] @ trial.moment_arms[f] + reserve_actuation[:, f]
        out[:, f] = np.abs(moments - trial.id_moments[f]).max(axis=1)
    return out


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


def solve_window(trial: PreparedTrial, weights: np.ndarray, *, reserve_weight: float = 1.0,
                 bounds=None, backend: str = "newton", qp_solver: str = "osqp", report: str = "consistent",
                 tol: float = 1e-9, linear: np.ndarray | None = None,
                 reserve_weights: np.ndarray | None = None, strength: np.ndarray | None = None,
                 exponent=None, variants=None, ties=None, contact=None) -> SOSolution:
    """Solve ``min sum_i w_i a_i^2 + w_r sum_c r_c^2`` s.t. moments matched, ``lb <= a <= ub``.

    weights: (S, M) per-muscle weights; bounds: optional (lb, ub) of shape (F, M), or (S, F, M)
    per weight vector (e.g. EMG tolerance bands); linear: optional (F, M) or (S, F, M) linear cost
    on activations (EMG tracking); strength: optional (S, M) factors on the maximum isometric
    force per weight vector (exact for Millard muscles, see ``effects``); exponent: the muscles'
    cost ``w a^p`` (scalar or (S,), default 2; fast path only for p != 2);
    reserve_weights: optional (C,) per-reserve weights (default: ``reserve_weight`` for all);
    variants: optional ``variants.LengthVariants`` (one per weight vector): muscles whose optimal
    fibre / tendon slack lengths differ per weight vector;
    backend: ``"newton"`` (batched, fast) or ``"qp"`` (qpsolvers, per problem);
    ties: optional ``extended.Ties`` (pair constraints ``a_i = rho a_j``); contact: optional
    ``extended.ContactTerm`` (``alpha |F_joint| / BW`` or its square in the objective); both keep
    the fast path (``solve/extended.py``).
    """
    weights, lb_all, ub_all, strength = check_problem_arrays(trial, weights, bounds, strength)
    if contact is not None and contact.alpha == 0:
        contact = None  # alpha = 0 is plain SO
    extended = ties is not None or contact is not None
    if variants is not None and variants.n_samples != weights.shape[0]:
        raise SolveError(f"{variants.n_samples} length variants for {weights.shape[0]} weight vectors")
    if backend not in ("newton", "qp"):
        raise SolveError(f"unknown backend {backend!r} (newton or qp)")
    p_all = None if exponent is None else np.broadcast_to(np.asarray(exponent, dtype=float), (weights.shape[0],))
    if p_all is not None and np.all(p_all == 2.0):
        p_all = None
    if p_all is not None:
        if np.any(p_all <= 1.0):
            raise SolveError("cost exponent must be > 1")
        if backend == "qp" or linear is not None:
            raise SolveError("a cost exponent other than 2 is solved by the Newton path without linear terms only")
    S, F, M, C = weights.shape[0], trial.n_frames, trial.n_muscles, len(trial.coordinates)
    blocks = coordinate_blocks(trial.moment_arms)
    idle = idle_muscles(trial.moment_arms)
    if extended:
        from . import extended as ext

        if p_all is not None:
            raise SolveError("pair constraints and contact terms need the cost exponent 2")
        if ties is not None:
            ties.check(trial)
            if np.isin(np.concatenate([ties.first, ties.second]), idle).any():
                raise SolveError("a pair constraint names a muscle that crosses no matched coordinate")
        if contact is not None:
            contact.check(trial)
            geff, c0 = contact.maps(trial)
        conflicts = 0
    s = trial.reserve_strength
    ha = 2.0 * weights
    wr = np.full(C, float(reserve_weight)) if reserve_weights is None else np.asarray(reserve_weights, float)
    hr = 2.0 * wr
    lin = np.zeros((1, F, M)) if linear is None else np.asarray(linear, float)
    lin = lin[None] if lin.ndim == 2 else lin
    out = {k: np.zeros((S, F, M)) for k in ("activations", "forces")}
    reserves = np.zeros((S, F, C))
    mres, dres = np.zeros((S, F)), np.zeros((S, F))
    iters, conv = np.zeros((S, F), dtype=np.int32), np.ones((S, F), dtype=bool)
    rep_a = np.zeros((S, F, M)) if report == "reference" else None
    rep_f = np.zeros((S, F, M)) if report == "reference" else None
    a_prev = np.full((S, M), trial.initial_activation)
    lam_prev: dict[int, np.ndarray] = {}
    fallback = 0
    for f in range(F):
        cap, passive = frame_capacity(trial, f, a_prev, variants)
        if strength is not None:
            cap, passive = cap * strength, passive * strength
        lb, ub = np.broadcast_to(lb_all[:, f], (S, M)), np.broadcast_to(ub_all[:, f], (S, M))
        q = np.broadcast_to(lin[:, f], (S, M))
        a = np.zeros((S, M)) if f == 0 or p_all is None else out["activations"][:, f - 1].copy()
        r = np.empty((S, C))
        a[:, idle] = np.clip(-q[:, idle] / ha[:, idle], lb[:, idle], ub[:, idle])
        stationarity = np.zeros(S)
        if extended:
            pairs = ties.at(f) if ties is not None else []
            fc = None if contact is None else ext.FrameContact(geff[f], c0[f], contact.form, contact.alpha,
                                                               trial.body_weight_n)
            if backend == "newton":
                st, it, cv, nc = ext.newton_frame(trial, f, blocks, cap, passive, a, r, q, ha, hr, s, lb, ub,
                                                  lam_prev, tol, pairs, fc)
                stationarity, iters[:, f], conv[:, f] = st, it, cv
                conflicts += nc
                stuck = np.nonzero(~cv)[0]
            else:
                stuck = np.arange(S)
            if stuck.size:
                a[stuck], r[stuck], stationarity[stuck] = ext.qp_frame(
                    trial, f, blocks, cap[stuck], passive[stuck], q[stuck], ha[stuck], hr, s, lb[stuck], ub[stuck],
                    pairs, fc, qp_solver)
                conv[stuck, f] = True
                if backend == "newton":
                    fallback += stuck.size
            stuck = np.arange(0)
        elif backend == "newton":
            h_eff = ha if p_all is None else _irls_weights(weights, a_prev, p_all)
            for sweep in range(1 if p_all is None else IRLS_MAX):
                a_old = a.copy()
                stationarity = np.zeros(S)
                for k, blk in enumerate(blocks):
                    cs, ms = blk.coordinates, blk.muscles
                    if ms.size == 0:  # reserve only: r = M_ID / strength
                        r[:, cs] = trial.id_moments[f, cs] / s[cs]
                        continue
                    MA = trial.moment_arms[f][np.ix_(ms, cs)]
                    b = trial.id_moments[f, cs][None, :] - passive[:, ms] @ MA
                    sol = newton.solve_block(MA, cap[:, ms], b, h_eff[:, ms], hr[cs], s[cs], lb[:, ms], ub[:, ms],
                                             lam0=lam_prev.get(k), tol=tol, qa=q[:, ms])
                    lam_prev[k] = sol.lam
                    a[:, ms], r[:, cs] = sol.a, sol.r
                    iters[:, f] = np.maximum(iters[:, f], sol.iterations)
                    conv[:, f] &= sol.converged
                    t_lam = cap[:, ms] * (sol.lam @ MA.T) - q[:, ms]
                    stationarity = np.maximum(stationarity, stationarity_residual(
                        sol.a, h_eff[:, ms] if p_all is None else ha[:, ms], t_lam, lb[:, ms], ub[:, ms], p_all))
                if p_all is None:
                    break
                change = np.abs(a - a_old).max() if sweep else np.inf
                if change < IRLS_TOL:
                    break
                # damp the weights geometrically for p > 2 (they grow with the activation, and an
                # undamped update can flip a muscle between 0 and 1 forever)
                h_new = _irls_weights(weights, a, p_all)
                h_eff = np.where(p_all[:, None] > 2.0, np.sqrt(h_eff * h_new), h_new)
            else:
                conv[:, f] = False
            stuck = np.nonzero(~conv[:, f])[0]
            if stuck.size and p_all is not None:
                raise SolveError(f"frame {f}: {stuck.size} cost-exponent problems did not converge")
        else:
            stuck = np.arange(S)
        if stuck.size and not extended:  # the general path: every problem (backend "qp"), or the rare Newton failure
            res = qp.solve_frame(trial.moment_arms[f], cap[stuck], passive[stuck], trial.id_moments[f], ha[stuck],
                                 hr, s, lb[stuck], ub[stuck], solver=qp_solver, qa=q[stuck])
            a[stuck], r[stuck] = res.a, res.r
            stationarity[stuck] = np.maximum(
                stationarity_residual(res.a, ha[stuck], cap[stuck] * (res.lam @ trial.moment_arms[f].T) - q[stuck],
                              lb[stuck], ub[stuck]),
                np.abs(hr * res.r - s * res.lam).max(axis=1))
            conv[stuck, f] = True
            if backend == "newton":
                fallback += stuck.size
        force = cap * a + passive
        out["activations"][:, f], out["forces"][:, f], reserves[:, f] = a, force, r
        dres[:, f] = stationarity
        if report == "reference":
            rep_a[:, f] = np.clip(a, trial.min_activation, 1.0)
            rep_f[:, f] = reported_tendon_force(trial, f, a, variants) * (1.0 if strength is None else strength)
        a_prev = a
    actuation = reserves * s
    mres[:] = moment_residual(trial, out["forces"], actuation)
    info = {"blocks": [b.coordinates.tolist() for b in blocks], "qp_fallbacks": fallback}
    if extended:
        info["pair_bound_conflicts"] = int(conflicts)
    return SOSolution(out["activations"], reserves, out["forces"], actuation, mres, dres, iters, conv,
                      rep_a, rep_f, info)


#: cost exponents other than 2 are solved by iteratively reweighted QPs (w a^p ~ c a^2 with
#: c = p/2 w a^(p-2) at the current activation; a fixed point satisfies the KKT conditions of the
#: original problem), each QP by the Newton path, until activations change by less than IRLS_TOL
IRLS_TOL = 1e-9
IRLS_MAX = 400
#: activation below which the weight is held (1e-4 for p < 2 keeps it finite; 0.01 for p > 2
#: keeps near-zero muscles from becoming free, which stalls the Newton solves). Muscles below it
#: carry negligible force; the KKT check uses the same floored weights.
IRLS_FLOOR = {False: 1e-4, True: 1e-2}


def _floor(p: np.ndarray) -> np.ndarray:
    return np.where(p > 2.0, IRLS_FLOOR[True], IRLS_FLOOR[False])[:, None]


def _irls_weights(weights: np.ndarray, a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Hessian 2 c of the quadratic model of w a^p at ``a`` (floored, so zero activations stay finite)."""
    return p[:, None] * weights * np.maximum(a, _floor(p)) ** (p[:, None] - 2.0)


def stationarity_residual(a, ha, t, lb, ub, p=None) -> np.ndarray:
    """KKT check of the muscle variables: gradient ``ha a - A^T lam`` (``p w a^(p-1) - A^T lam``
    for a cost exponent p) must vanish where a bound is inactive, be >= 0 at the lower and <= 0 at
    the upper bound. Scaled by the gradient size."""
    if p is None:
        g = ha * a - t
    else:  # gradient of w a^p, with the IRLS floor as in the weights
        g = p[:, None] * 0.5 * ha * np.maximum(a, _floor(p)) ** (p[:, None] - 2.0) * a - t
    at_lb = a <= lb + 1e-12
    at_ub = a >= ub - 1e-12
    viol = np.where(at_lb & at_ub, 0.0, np.where(at_lb, np.maximum(-g, 0.0),
                    np.where(at_ub, np.maximum(g, 0.0), np.abs(g))))
    scale = 1.0 + np.abs(t).max(axis=1)
    return viol.max(axis=1) / scale
