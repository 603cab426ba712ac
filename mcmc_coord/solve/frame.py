"""One frame of the window for S weight vectors: the one Newton loop over coordinate blocks (plain
problems, pair constraints, the contact term, and each sweep of a cost exponent p != 2), and the
qpsolvers path for the problems it leaves (backend ``"qp"``, or the rare Newton failure).

Pure numpy: arrays in, arrays out.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import newton, qp
from .kkt import exponent_floor, stationarity_residual
from .structure import Block
from .terms import LINEAR_MAX, LINEAR_TOL, FrameContact, merge_block

#: cost exponents other than 2 are solved by iteratively reweighted QPs (w a^p ~ c a^2 with
#: c = p/2 w a^(p-2) at the current activation; a fixed point satisfies the KKT conditions of the
#: original problem), each QP by the Newton path, until activations change by less than IRLS_TOL
IRLS_TOL = 1e-9
IRLS_MAX = 400


@dataclass(frozen=True)
class Frame:
    """The QP of one frame for S problems (weight vectors).

    index: the frame; moment_arms (M, C), id_moments (C,), s (C,) reserve strengths, blocks: the
    trial at this frame. cap, passive (S, M): muscle capacity and passive force (equilibrated at
    the previous activation); ha (S, M) = 2 w and hr (C,) = 2 w_r: the Hessian; q (S, M): linear
    cost; lb, ub (S, M): activation bounds. pairs: the pair constraints active at this frame
    (``None``: the problem has no ``Ties``); contact: the contact term at this frame, or ``None``;
    block_arms: each block's moment arms ``moment_arms[np.ix_(muscles, coordinates)]``, when the
    caller has them (``None``: gathered here).
    """

    index: int
    moment_arms: np.ndarray
    id_moments: np.ndarray
    s: np.ndarray
    blocks: tuple[Block, ...]
    cap: np.ndarray
    passive: np.ndarray
    ha: np.ndarray
    hr: np.ndarray
    q: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    pairs: list[tuple[int, int, float]] | None = None
    contact: FrameContact | None = None
    block_arms: tuple[np.ndarray, ...] | None = None  # per block: moment_arms[ms][:, cs], formed once per solve

    @property
    def extended(self) -> bool:
        """Pair constraints or a contact term (their qpsolvers path differs from the plain one)."""
        return self.pairs is not None or self.contact is not None

    def rows(self, idx: np.ndarray) -> Frame:
        """The same frame for the problems ``idx`` only."""
        return replace(self, cap=self.cap[idx], passive=self.passive[idx], ha=self.ha[idx], q=self.q[idx],
                       lb=self.lb[idx], ub=self.ub[idx])


@dataclass
class FrameResult:
    """Per problem (S,): the stationarity residual, Newton iterations, convergence; and the number
    of (problem, pair) bound conflicts the pair merging resolved."""

    stationarity: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    conflicts: int = 0


def newton_frame(frame: Frame, a: np.ndarray, r: np.ndarray, warm: dict, tol: float,
                 h: np.ndarray | None = None, p: np.ndarray | None = None) -> FrameResult:
    """Solve every coordinate block of ``frame`` by the batched Newton path.

    ``a`` (S, M; idle muscles already set) and ``r`` (S, C) are filled in place. ``warm`` holds
    each block's multipliers across frames (warm starts). ``h``: the Hessian to solve with
    (default ``frame.ha``; the reweighted one for a cost exponent ``p`` (S,), whose KKT check then
    uses the true gradient of ``w a^p``)."""
    h = frame.ha if h is None else h
    S, M = frame.cap.shape
    out = FrameResult(np.zeros(S), np.zeros(S, dtype=np.int32), np.ones(S, dtype=bool))
    for k, blk in enumerate(frame.blocks):
        cs, ms = blk.coordinates, blk.muscles
        if ms.size == 0:  # reserve only: r = M_ID / strength
            r[:, cs] = frame.id_moments[cs] / frame.s[cs]
            continue
        _newton_block(frame, k, blk, a, r, warm, tol, h, p, out)
    return out


def _newton_block(frame: Frame, k: int, blk: Block, a, r, warm: dict, tol: float, h, p, out: FrameResult):
    """One block of ``newton_frame``: merge its pairs, add the squared contact rows or iterate the
    linear contact term's linearisation, solve, write ``a``, ``r`` and the block's checks."""
    cs, ms = blk.coordinates, blk.muscles
    cap, contact = frame.cap, frame.contact
    MA = frame.moment_arms[np.ix_(ms, cs)] if frame.block_arms is None else frame.block_arms[k]
    b = frame.id_moments[cs][None, :] - frame.passive[:, ms] @ MA
    hr_b, s_b, MA_ext = frame.hr[cs], frame.s[cs], MA
    use = contact is not None and contact.alpha > 0 and np.abs(contact.geff[:, ms]).max() > 0
    if use:
        c_fixed = _contact_fixed(frame, ms, a)
        if contact.form == "squared":  # three more rows, with a "reserve" of weight alpha / BW^2
            MA_ext = np.hstack([MA, contact.geff[:, ms].T])
            b = np.hstack([b, -c_fixed])
            hr_b = np.concatenate([hr_b, np.full(3, 2.0 * contact.alpha / contact.bw ** 2)])
            s_b = np.concatenate([s_b, np.ones(3)])
    merged = merge_block(MA_ext, cap[:, ms], h[:, ms], frame.lb[:, ms], frame.ub[:, ms], frame.pairs or [], ms)
    out.conflicts += merged.conflicts
    key = (k, MA_ext.shape[1])

    def solve(q_blk):
        q_red = merged.merge_vector(q_blk)
        arms = MA_ext if not merged.pairs else MA_ext[merged.keep]  # no pairs: keep is every row
        sol = newton.solve_block(arms, merged.cap, b, merged.h, hr_b, s_b, merged.lb, merged.ub,
                                 lam0=warm.get(key), tol=tol, qa=q_red, A=merged.A)
        warm[key] = sol.lam
        return sol, q_red

    q_blk = np.array(frame.q[:, ms])
    if use and contact.form == "linear":
        sol, q_red, done = _linearised_contact(solve, merged, contact, cap[:, ms], ms, c_fixed, q_blk)
        out.converged &= done
    else:
        sol, q_red = solve(q_blk)
    a[:, ms] = sol.a if not merged.pairs else merged.expand(sol.a, ms.size)
    r[:, cs] = sol.r[:, :cs.size]
    out.iterations = np.maximum(out.iterations, sol.iterations)
    out.converged &= sol.converged
    if p is None and sol.stationarity is not None:  # the compiled kernel checked it
        kkt = sol.stationarity
    else:
        t = merged.products(sol.lam) - q_red if sol.t is None else sol.t
        if p is None:
            kkt = stationarity_residual(sol.a, merged.h, t, merged.lb, merged.ub)
        else:  # no pairs with p != 2, so the merged variables are the block's muscles
            kkt = stationarity_residual(sol.a, frame.ha[:, ms], t, merged.lb, merged.ub, p)
    out.stationarity = np.maximum(out.stationarity, kkt)


def _contact_fixed(frame: Frame, ms: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(S, 3): the joint force that does not move with the block's activations: ``c0``, the other
    muscles' forces at their current activations ``a``, the block's passive forces."""
    contact, cap, passive = frame.contact, frame.cap, frame.passive
    others = np.setdiff1d(np.arange(cap.shape[1]), ms)
    return contact.c0[None] + (cap[:, others] * a[:, others] + passive[:, others]) @ contact.geff[:, others].T \
        + passive[:, ms] @ contact.geff[:, ms].T


def _linearised_contact(solve, merged, contact: FrameContact, cap_b: np.ndarray, ms: np.ndarray,
                        c_fixed: np.ndarray, q_blk: np.ndarray):
    """The linear contact term by iterative linearisation: solve with the term's gradient
    ``alpha / BW u . F`` as a linear cost, ``u = F / |F|`` at the last solution, until ``u``
    changes by less than ``LINEAR_TOL``. Returns the last solution, its merged linear cost and
    which problems converged (S,)."""
    g = contact.geff[:, ms]
    coef = contact.alpha / contact.bw
    u = None
    q_used = q_blk
    done = np.zeros(q_blk.shape[0], dtype=bool)
    for _ in range(LINEAR_MAX):
        sol, q_red = solve(q_used)
        force = c_fixed + (merged.expand(sol.a, ms.size) * cap_b) @ g.T
        u_new = force / np.maximum(np.linalg.norm(force, axis=1, keepdims=True), 1e-12)
        if u is not None:
            done = np.abs(u_new - u).max(axis=1) < LINEAR_TOL
            if done.all():
                break
        u = u_new
        q_used = q_blk + coef * cap_b * (u @ g)
    return sol, q_red, done


def irls_weights(weights: np.ndarray, a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Hessian 2 c of the quadratic model of w a^p at ``a`` (floored, so zero activations stay finite)."""
    return p[:, None] * weights * np.maximum(a, exponent_floor(p)) ** (p[:, None] - 2.0)


def newton_frame_exponent(frame: Frame, weights: np.ndarray, p: np.ndarray, a_prev: np.ndarray, a: np.ndarray,
                          r: np.ndarray, warm: dict, tol: float) -> FrameResult:
    """A cost exponent ``p`` (S,) by reweighted sweeps of ``newton_frame``, starting from the
    weights at the previous frame's activations ``a_prev``; ``a`` starts at them too."""
    S = a.shape[0]
    h = irls_weights(weights, a_prev, p)
    iterations, converged = np.zeros(S, dtype=np.int32), np.ones(S, dtype=bool)
    for sweep in range(IRLS_MAX):
        a_old = a.copy()
        res = newton_frame(frame, a, r, warm, tol, h=h, p=p)
        iterations = np.maximum(iterations, res.iterations)
        converged &= res.converged
        change = np.abs(a - a_old).max() if sweep else np.inf
        if change < IRLS_TOL:
            break
        # damp the weights geometrically for p > 2 (they grow with the activation, and an
        # undamped update can flip a muscle between 0 and 1 forever)
        h_new = irls_weights(weights, a, p)
        h = np.where(p[:, None] > 2.0, np.sqrt(h * h_new), h_new)
    else:
        converged[:] = False
    return FrameResult(res.stationarity, iterations, converged)


def qp_frame(frame: Frame, solver: str = "osqp") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``frame`` through qpsolvers, one QP per problem: activations (S, M), reserve controls
    (S, C) and the stationarity residual (S,)."""
    if frame.extended:
        return _qp_frame_extended(frame, solver)
    res = qp.solve_frame(frame.moment_arms, frame.cap, frame.passive, frame.id_moments, frame.ha, frame.hr,
                         frame.s, frame.lb, frame.ub, solver=solver, qa=frame.q)
    t = frame.cap * (res.lam @ frame.moment_arms.T) - frame.q
    stationarity = np.maximum(stationarity_residual(res.a, frame.ha, t, frame.lb, frame.ub),
                              np.abs(frame.hr * res.r - frame.s * res.lam).max(axis=1))
    return res.a, res.r, stationarity


def _qp_frame_extended(frame: Frame, solver: str):
    """Pairs as explicit equality rows ``a_i - rho a_j = 0``, the squared contact term as a dense
    per-problem Hessian term, the linear one by the same linearisation. The stationarity is
    checked in the merged variables, with the contact multipliers recovered from the force, so it
    checks the same KKT conditions as the Newton path."""
    cap, passive, q, h, lb, ub = frame.cap, frame.passive, frame.q, frame.ha, frame.lb, frame.ub
    hr, s, contact, pairs = frame.hr, frame.s, frame.contact, frame.pairs or []
    S, M = cap.shape
    MA = frame.moment_arms
    C = MA.shape[1]
    equality = None
    if pairs:
        E = np.zeros((len(pairs), M + C))
        for k, (i, j, rho) in enumerate(pairs):
            E[k, i], E[k, j] = 1.0, -rho
        equality = (E, np.zeros(len(pairs)))
    use = contact is not None and contact.alpha > 0
    extra = None
    qa = np.array(q)
    if use and contact.form == "squared":
        scale = 2.0 * contact.alpha / contact.bw ** 2
        Gx = np.zeros((S, 3, M + C))
        Gx[:, :, :M] = contact.geff[None] * cap[:, None, :]
        fixed = contact.c0[None] + passive @ contact.geff.T  # (S, 3)
        extra = (scale * np.einsum("bkx,bky->bxy", Gx, Gx), scale * np.einsum("bkx,bk->bx", Gx, fixed))
        res = qp.solve_frame(MA, cap, passive, frame.id_moments, h, hr, s, lb, ub, solver=solver, qa=qa,
                             extra=extra, equality=equality)
    elif use:
        coef = contact.alpha / contact.bw
        u = None
        for _ in range(LINEAR_MAX):
            res = qp.solve_frame(MA, cap, passive, frame.id_moments, h, hr, s, lb, ub, solver=solver, qa=qa,
                                 equality=equality)
            force = contact.force(cap, passive, res.a)
            u_new = force / np.linalg.norm(force, axis=1, keepdims=True)
            if u is not None and np.abs(u_new - u).max() < 1e-9:
                break
            u = u_new
            qa = q + coef * cap * (u @ contact.geff)
    else:
        res = qp.solve_frame(MA, cap, passive, frame.id_moments, h, hr, s, lb, ub, solver=solver, qa=qa,
                             equality=equality)
    a = np.array(res.a)
    for i, j, rho in pairs:  # the solver meets the equality to its tolerance; make it exact
        a[:, i] = rho * a[:, j]
    stationarity = np.zeros(S)
    for blk in frame.blocks:
        cs, ms = blk.coordinates, blk.muscles
        if ms.size == 0:
            continue
        lam = res.lam[:, cs]
        MA_ext = MA[np.ix_(ms, cs)]
        if use and contact.form == "squared" and np.abs(contact.geff[:, ms]).max() > 0:
            MA_ext = np.hstack([MA_ext, contact.geff[:, ms].T])
            lam = np.hstack([lam, -(2.0 * contact.alpha / contact.bw ** 2) * contact.force(cap, passive, a)])
        merged = merge_block(MA_ext, cap[:, ms], h[:, ms], lb[:, ms], ub[:, ms], pairs, ms)
        t = merged.products(lam) - merged.merge_vector(qa[:, ms])
        stationarity = np.maximum(stationarity, stationarity_residual(a[:, ms][:, merged.keep], merged.h, t,
                                                                      merged.lb, merged.ub))
    return a, res.r, stationarity
