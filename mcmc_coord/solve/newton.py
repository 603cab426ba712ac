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
coordinate has a reserve, so every problem is feasible and every step well defined. An exact
line search on the dual function makes it globally convergent: along a Newton direction the dual
is convex and piecewise quadratic, so its derivative is monotone and piecewise linear with one
kink where each muscle meets a bound, and its root is found exactly by sorting those kinks.
(Halving steps instead left a tail of problems needing tens of iterations when narrow EMG bands
made the active set flip at every full step.) Once the active set is found the step is exact, so the final residual is at
round-off level.

Pure numpy: arrays in, arrays out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels
from .kernels import default_kernel


@dataclass
class BlockSolution:
    a: np.ndarray  # (B, n) activations
    r: np.ndarray  # (B, m) reserve controls
    lam: np.ndarray  # (B, m) multipliers of the moment constraints (N.m per unit cost)
    residual: np.ndarray  # (B,) max |moment error| (N.m)
    iterations: np.ndarray  # (B,) Newton iterations used
    converged: np.ndarray  # (B,) bool
    t: np.ndarray | None = None  # (B, n) cap * (MA @ lam) - qa at the solution, when the kernel keeps it
    stationarity: np.ndarray | None = None  # (B,) kkt.stationarity_residual of the solution, likewise


def _line_search(t, g, h, l, u, lam, step, q_r, b, slope0) -> np.ndarray:
    """``_line_search_reference`` with fewer numpy calls (the same operations)."""
    alpha = np.ones(t.shape[0])
    a = np.minimum(np.maximum((t + g) / h, l), u)
    slope1 = (g * a).sum(axis=1) + ((q_r * (lam + step) - b) * step).sum(axis=1)
    p = np.nonzero(slope1 > 1e-12 * np.abs(slope0))[0]
    if p.size:
        whole = p.size == t.shape[0]
        pick = (lambda x: x) if whole else (lambda x: x[p])  # noqa: E731
        alpha[p] = _derivative_root(pick(t), pick(g), pick(h), pick(l), pick(u),
                                    (pick(q_r) * pick(step) ** 2).sum(axis=1), pick(slope0))
    return alpha


def _derivative_root(t, g, h, l, u, k_reserve, slope0) -> np.ndarray:
    """``_derivative_root_reference`` with direct indexing for ``take_along_axis``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        at_l, at_u = (h * l - t) / g, (h * u - t) / g
    moving = g != 0
    enter = np.where(moving, np.maximum(np.minimum(at_l, at_u), 0.0), np.inf)
    leave = np.where(moving, np.maximum(at_l, at_u), np.inf)
    k = np.where(moving & (leave > 0.0), g * g / h, 0.0)
    events = np.concatenate([enter, leave], axis=1)
    change = np.concatenate([k, -k], axis=1)
    events = np.where(change != 0.0, np.minimum(events, 2.0), 2.0)  # only [0, 1] matters
    order = np.argsort(events, axis=1)
    rows = np.arange(at_l.shape[0])
    at = events[rows[:, None], order]
    after = k_reserve[:, None] + np.cumsum(change[rows[:, None], order], axis=1)
    before = np.empty_like(after)
    before[:, 0], before[:, 1:] = k_reserve, after[:, :-1]
    start = np.empty_like(at)
    start[:, 0], start[:, 1:] = 0.0, at[:, :-1]
    slope_at = slope0[:, None] + np.cumsum(before * (at - start), axis=1)  # derivative at each event
    first = np.argmax(slope_at >= 0.0, axis=1)
    x0, kk = start[rows, first], before[rows, first]
    d0 = np.where(first > 0, slope_at[rows, first - 1], slope0)
    root = x0 - d0 / np.where(kk > 0.0, kk, np.inf)
    return np.minimum(np.maximum(root, 0.0), 1.0)


def _line_search_reference(t, g, h, l, u, lam, step, q_r, b, slope0) -> np.ndarray:
    """Step length minimising the dual along ``step`` (per row): 1 when the minimum lies at or
    beyond the full Newton step, else the exact root of the dual's directional derivative.

    t, g: ``cap * (MA @ lam) - qa`` at the current multipliers and its change per unit step; the
    derivative is ``slope0`` at 0 and grows with curvature ``q_r . step^2`` (reserves) plus
    ``g_i^2 / h_i`` while muscle i is strictly inside its bounds, which for each muscle is one
    interval of the step length. Sorting the interval ends gives the piecewise-linear derivative
    exactly; iterative root finders stall on it when a narrow EMG band makes one piece very steep.
    """
    alpha = np.ones(t.shape[0])
    ta = t + g
    a = np.clip(ta / h, l, u)
    slope1 = (g * a).sum(axis=1) + ((q_r * (lam + step) - b) * step).sum(axis=1)
    p = np.nonzero(slope1 > 1e-12 * np.abs(slope0))[0]
    if p.size:
        alpha[p] = _derivative_root_reference(t[p], g[p], h[p], l[p], u[p], (q_r[p] * step[p] ** 2).sum(axis=1), slope0[p])
    return alpha


def _derivative_root_reference(t, g, h, l, u, k_reserve, slope0) -> np.ndarray:
    """Root in [0, 1] of the piecewise-linear derivative (rows where it is negative at 0 and
    positive at 1)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        at_l, at_u = (h * l - t) / g, (h * u - t) / g
    moving = g != 0
    enter = np.where(moving, np.maximum(np.minimum(at_l, at_u), 0.0), np.inf)
    leave = np.where(moving, np.maximum(at_l, at_u), np.inf)
    k = np.where(moving & (leave > 0.0), g * g / h, 0.0)
    events = np.concatenate([enter, leave], axis=1)
    change = np.concatenate([k, -k], axis=1)
    events = np.where(change != 0.0, np.minimum(events, 2.0), 2.0)  # only [0, 1] matters
    order = np.argsort(events, axis=1)
    at = np.take_along_axis(events, order, axis=1)
    after = k_reserve[:, None] + np.cumsum(np.take_along_axis(change, order, axis=1), axis=1)
    before = np.concatenate([k_reserve[:, None], after[:, :-1]], axis=1)
    start = np.concatenate([np.zeros((at.shape[0], 1)), at[:, :-1]], axis=1)
    slope_at = slope0[:, None] + np.cumsum(before * (at - start), axis=1)  # derivative at each event
    # the root lies in the piece ending at the first event where the derivative is >= 0; the
    # sentinel events at 2 make sure there is one
    first = np.argmax(slope_at >= 0.0, axis=1)
    rows = np.arange(at.shape[0])
    x0, kk = start[rows, first], before[rows, first]
    d0 = np.where(first > 0, slope_at[rows, first - 1], slope0)
    root = x0 - d0 / np.where(kk > 0.0, kk, np.inf)
    return np.clip(root, 0.0, 1.0)


class SharedMatrix:
    """The constraint matrix ``cap * MA`` of B problems that share the moment arms MA (n, m)."""

    def __init__(self, MA: np.ndarray, cap: np.ndarray, outer: np.ndarray | None = None):
        self.MA, self.MAT, self.cap = MA, MA.T, cap
        n, m = MA.shape
        self.shape = (cap.shape[0], n, m)
        self.outer = (MA[:, :, None] * MA[:, None, :]).reshape(n, m * m) if outer is None else outer

    def take(self, rows: np.ndarray) -> SharedMatrix:
        return SharedMatrix(self.MA, self.cap[rows], self.outer)

    def times(self, lam: np.ndarray) -> np.ndarray:
        """(B, n): the matrix times multipliers (B, m)."""
        return self.cap * (lam @ self.MAT)

    def transpose_times(self, a: np.ndarray) -> np.ndarray:
        """(B, m): its transpose times activations (B, n), i.e. the muscles' moments."""
        return (self.cap * a) @ self.MA

    def curvature(self, free: np.ndarray, h: np.ndarray) -> np.ndarray:
        """(B, m, m): the muscles' part of the dual Hessian, ``A^T diag(free / h) A``."""
        weights = np.where(free, self.cap * self.cap / h, 0.0)
        m = self.MA.shape[1]
        return (weights @ self.outer).reshape(-1, m, m)


class PerProblemMatrix:
    """A constraint matrix per problem, A (B, n, m): merged pair columns ``cap_j MA_j + rho cap_i
    MA_i`` are not a shared row scaled per problem."""

    def __init__(self, A: np.ndarray):
        self.A = A
        self.shape = A.shape

    def take(self, rows: np.ndarray) -> PerProblemMatrix:
        return PerProblemMatrix(self.A[rows])

    def times(self, lam: np.ndarray) -> np.ndarray:
        return np.einsum("bnm,bm->bn", self.A, lam)

    def transpose_times(self, a: np.ndarray) -> np.ndarray:
        return np.einsum("bn,bnm->bm", a, self.A)

    def curvature(self, free: np.ndarray, h: np.ndarray) -> np.ndarray:
        return np.einsum("bn,bnm,bnk->bmk", np.where(free, 1.0 / h, 0.0), self.A, self.A)


#: Newton iterations before a problem counts as not converged (it then goes to qpsolvers)
MAX_ITER = 200


def solve_block(MA: np.ndarray, cap: np.ndarray, b: np.ndarray, ha: np.ndarray, hr: np.ndarray,
                s: np.ndarray, lb, ub, lam0: np.ndarray | None = None, tol: float = 1e-9,
                max_iter: int = MAX_ITER, qa=None, A: np.ndarray | None = None, kernel: str | None = None) -> BlockSolution:
    """Solve B problems that share the moment-arm matrix ``MA`` (n muscles x m coordinates).

    cap, ha: (B, n); b: (B, m); hr, s: (m,) or (B, m); lb, ub: broadcastable to (B, n).
    ``qa`` (broadcastable to (B, n)) adds a linear term ``qa . a`` to the cost (EMG tracking).
    ``lam0`` warm-starts the multipliers (the previous frame's are a good guess).
    ``A`` (B, n, m), optional: a per-problem constraint matrix used instead of ``cap * MA`` (then
    ``cap`` and ``MA`` are ignored); merged pair columns (``a_i = rho a_j``) need it, because a
    merged column ``cap_j MA_j + rho cap_i MA_i`` is not a shared row scaled per problem.

    The same floating-point operations as ``solve_block_reference``, in the same order, with less
    numpy call overhead (it dominates at the small batches of a tempered run: 10-20 samples):
    rows are only gathered once some have converged, the reserve terms ``s^2 / hr`` are formed
    once, clipping is ``minimum(maximum())``, and the line search indexes directly.

    ``kernel`` ("numba" or "numpy"; default ``default_kernel()``): the shared-matrix problems go through the
    compiled kernel (``compiled.dual_newton_shared``) unless it is "numpy"; per-problem matrices
    always take the numpy path.
    """
    if A is None and (kernel or default_kernel()) == "numba":
        return _compiled_block(MA, cap, b, ha, hr, s, lb, ub, lam0, tol, max_iter, qa)
    matrix = SharedMatrix(MA, cap) if A is None else PerProblemMatrix(A)
    return dual_newton(matrix, b, ha, hr, s, lb, ub, lam0, tol, max_iter, qa)


def _compiled_block(MA, cap, b, ha, hr, s, lb, ub, lam0, tol, max_iter, qa) -> BlockSolution:
    """``solve_block`` by the compiled kernel (it takes contiguous (B, n) and (B, m) arrays)."""
    compiled = kernels.compiled()
    B, n = cap.shape
    m = MA.shape[1]

    def rows(x, width):  # the values of np.broadcast_to(x, (B, width)), contiguous, without its call cost
        if isinstance(x, np.ndarray) and x.shape == (B, width) and x.dtype == np.float64 and x.flags.c_contiguous:
            return x
        out = np.empty((B, width))
        out[...] = x
        return out

    lam = np.zeros((B, m)) if lam0 is None else np.array(lam0, dtype=np.float64, order="C", copy=True)
    a, r, residual, iterations, t, stationarity = compiled.dual_newton_shared(
        MA, rows(cap, n), rows(b, m), rows(ha, n), rows(hr, m), rows(s, m), rows(lb, n), rows(ub, n),
        rows(0.0 if qa is None else qa, n), lam, tol, max_iter)
    return BlockSolution(a, r, lam, residual, iterations, residual <= tol, t, stationarity)


def dual_newton(matrix: SharedMatrix | PerProblemMatrix, b, ha, hr, s, lb, ub, lam0=None, tol: float = 1e-9,
                max_iter: int = 200, qa=None) -> BlockSolution:
    """The dual Newton iteration with the exact line search, for either constraint matrix (the
    one Newton loop of the solver)."""
    B, n, m = matrix.shape
    lb = np.broadcast_to(lb, (B, n))
    ub = np.broadcast_to(ub, (B, n))
    qa = np.broadcast_to(0.0 if qa is None else qa, (B, n))
    hr = np.broadcast_to(hr, (B, m))
    s = np.broadcast_to(s, (B, m))
    s2 = s * s
    q_r_all = s2 / hr  # (s s) / hr, as the reference forms it every iteration
    lam = np.zeros((B, m)) if lam0 is None else np.array(lam0, dtype=float, copy=True)
    diag = np.arange(m)
    iterations = np.zeros(B, dtype=np.int32)
    residual = np.full(B, np.inf)
    idx = None  # None: every row still iterating (no gather needed)
    A, l, u, h, q, s2i, hh, bb, q_r = matrix, lb, ub, ha, qa, s2, hr, b, q_r_all
    lm = lam
    for it in range(max_iter + 1):
        t = A.times(lm) - q
        a = np.minimum(np.maximum(t / h, l), u)
        F = A.transpose_times(a) + s2i * lm / hh - bb
        res = np.abs(F).max(axis=1)
        if idx is None:
            residual[:] = res
        else:
            residual[idx] = res
        todo = res > tol
        if it == max_iter or not todo.any():
            break
        if not todo.all():
            keep = np.nonzero(todo)[0]
            idx = keep if idx is None else idx[keep]
            A = A.take(keep)
            l, u, h, q, s2i, hh, bb, q_r, t, F = (x[keep] for x in (l, u, h, q, s2i, hh, bb, q_r, t, F))
            lm = lam[idx]
        iterations[slice(None) if idx is None else idx] += 1
        x = t / h
        free = (x > l) & (x < u)
        J = A.curvature(free, h)
        J[:, diag, diag] += q_r
        step = -np.linalg.solve(J, F[:, :, None])[:, :, 0]
        alpha = _line_search(t, A.times(step), h, l, u, lm, step, q_r, bb, (F * step).sum(axis=1))
        lm = lm + alpha[:, None] * step
        if idx is None:
            lam = lm
        else:
            lam[idx] = lm
            lm = lam[idx]
    a = np.clip((matrix.times(lam) - qa) / ha, lb, ub)
    r = s * lam / hr
    return BlockSolution(a, r, lam, residual, iterations, residual <= tol)


def solve_block_reference(MA: np.ndarray, cap: np.ndarray, b: np.ndarray, ha: np.ndarray, hr: np.ndarray,
                s: np.ndarray, lb, ub, lam0: np.ndarray | None = None, tol: float = 1e-9,
                max_iter: int = 200, qa=None, A: np.ndarray | None = None) -> BlockSolution:
    """The reference implementation of ``solve_block`` (the first, plainest numpy version; the
    fast path must agree with it to round-off: ``tests/test_newton.py``).

    cap, ha: (B, n); b: (B, m); hr, s: (m,) or (B, m); lb, ub: broadcastable to (B, n).
    ``qa`` (broadcastable to (B, n)) adds a linear term ``qa . a`` to the cost (EMG tracking).
    ``lam0`` warm-starts the multipliers (the previous frame's are a good guess).
    ``A`` (B, n, m), optional: a per-problem constraint matrix used instead of ``cap * MA`` (then
    ``cap`` and ``MA`` are ignored); merged pair columns (``a_i = rho a_j``) need it, because a
    merged column ``cap_j MA_j + rho cap_i MA_i`` is not a shared row scaled per problem.
    """
    if A is not None:
        return dual_newton(PerProblemMatrix(A), b, ha, hr, s, lb, ub, lam0, tol, max_iter, qa)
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
        q_r = ss * ss / hh
        alpha = _line_search_reference(t, c * (step @ MA.T), h, l, u, lm, step, q_r, bb, (F * step).sum(axis=1))
        lam[idx] = lm + alpha[:, None] * step
    a = np.clip((cap * (lam @ MA.T) - qa) / ha, lb, ub)
    r = s * lam / hr
    return BlockSolution(a, r, lam, residual, iterations, residual <= tol)
