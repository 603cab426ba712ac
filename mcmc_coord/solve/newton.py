"""Batched dual semismooth-Newton solver for the moment-matching QP of static optimisation.

For one block of coordinates (one leg) and a batch of B independent problems::

    minimise   sum_i ha_i/2 a_i^2 + qa_i a_i + sum_c hr_c/2 r_c^2
    subject to sum_i MA[i,c] cap_i a_i + s_c r_c = b_c     for every coordinate c
               lb_i <= a_i <= ub_i

(``ha = 2 w``: the cost ``sum w a^2`` of the papers). The Hessian is diagonal, so for given
multipliers ``lam`` the minimiser is explicit, ``a = clip((cap * (MA @ lam) - qa) / ha, lb, ub)``,
``r = s * lam / hr``, and the dual function is convex, piecewise quadratic and C1 with gradient
``A x(lam) - b`` (the moment residual). Newton's method on it needs an m x m system per problem
(m = coordinates of the block, 6 for a leg); the generalised Jacobian
``MA^T diag(cap^2 * free / ha) MA + diag(s^2 / hr)`` is positive definite because every matched
coordinate has a reserve, so every problem is feasible and every step well defined. A
backtracking line search on the dual function makes it globally convergent; once the active set
is found the step is exact, so the final residual is at round-off level.

Pure numpy: arrays in, arrays out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BlockSolution:
    a: np.ndarray  # (B, n) activations
    r: np.ndarray  # (B, m) reserve controls
    lam: np.ndarray  # (B, m) multipliers of the moment constraints (N.m per unit cost)
    residual: np.ndarray  # (B,) max |moment error| (N.m)
    iterations: np.ndarray  # (B,) Newton iterations used
    converged: np.ndarray  # (B,) bool


def _dual_value(t, ha, lb, ub, lam, s, hr, b):
    a = np.clip(t / ha, lb, ub)
    psi = t * a - 0.5 * ha * a * a
    return psi.sum(axis=1) + 0.5 * ((s * lam) ** 2 / hr).sum(axis=1) - (b * lam).sum(axis=1)


def solve_block(MA: np.ndarray, cap: np.ndarray, b: np.ndarray, ha: np.ndarray, hr: np.ndarray,
                s: np.ndarray, lb, ub, lam0: np.ndarray | None = None, tol: float = 1e-9,
                max_iter: int = 200, qa=None) -> BlockSolution:
    """Solve B problems that share the moment-arm matrix ``MA`` (n muscles x m coordinates).

    cap, ha: (B, n); b: (B, m); hr, s: (m,) or (B, m); lb, ub: broadcastable to (B, n).
    ``qa`` (broadcastable to (B, n)) adds a linear term ``qa . a`` to the cost (EMG tracking).
    ``lam0`` warm-starts the multipliers (the previous frame's are a good guess).
    """
    B, n = cap.shape
    m = MA.shape[1]
    lb = np.broadcast_to(lb, (B, n))
    ub = np.broadcast_to(ub, (B, n))
    qa = np.broadcast_to(0.0 if qa is None else qa, (B, n))
    hr = np.broadcast_to(hr, (B, m))
    s = np.broadcast_to(s, (B, m))
    lam = np.zeros((B, m)) if lam0 is None else np.array(lam0, dtype=float, copy=True)
    outer = (MA[:, :, None] * MA[:, None, :]).reshape(n, m * m)
    diag = np.arange(m)
    iterations = np.zeros(B, dtype=np.int32)
    residual = np.full(B, np.inf)
    idx = np.arange(B)
    for it in range(max_iter + 1):
        c, l, u, h, q = cap[idx], lb[idx], ub[idx], ha[idx], qa[idx]
        ss, hh, bb, lm = s[idx], hr[idx], b[idx], lam[idx]
        t = c * (lm @ MA.T) - q
        a = np.clip(t / h, l, u)
        F = (c * a) @ MA + ss * ss * lm / hh - bb
        res = np.abs(F).max(axis=1)
        residual[idx] = res
        todo = res > tol
        if not todo.any() or it == max_iter:
            break
        idx, c, l, u, h, q, ss, hh, bb, lm, t, F = (
            x[todo] for x in (idx, c, l, u, h, q, ss, hh, bb, lm, t, F))
        iterations[idx] += 1
        x = t / h
        free = (x > l) & (x < u)
        weights = np.where(free, c * c / h, 0.0)
        J = (weights @ outer).reshape(-1, m, m)
        J[:, diag, diag] += ss * ss / hh
        step = -np.linalg.solve(J, F[:, :, None])[:, :, 0]
        phi0 = _dual_value(t, h, l, u, lm, ss, hh, bb)
        slope = (F * step).sum(axis=1)
        alpha = np.ones(idx.size)
        p = np.arange(idx.size)  # rows whose step is not accepted yet
        for _ in range(40):
            trial = lm[p] + alpha[p, None] * step[p]
            phi = _dual_value(c[p] * (trial @ MA.T) - q[p], h[p], l[p], u[p], trial, ss[p], hh[p], bb[p])
            ok = phi <= phi0[p] + 1e-4 * alpha[p] * slope[p] + 1e-12 * np.abs(phi0[p])
            p = p[~ok]
            if p.size == 0:
                break
            alpha[p] *= 0.5
        lam[idx] = lm + alpha[:, None] * step
    a = np.clip((cap * (lam @ MA.T) - qa) / ha, lb, ub)
    r = s * lam / hr
    return BlockSolution(a, r, lam, residual, iterations, residual <= tol)
