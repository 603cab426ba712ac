"""The dual Newton iteration of ``newton.dual_newton`` compiled with numba, one problem at a time
(and the capacity tables' interpolation of ``structure.frame_capacity``, with numpy's bits).

The same method, step for step: the explicit minimiser for the multipliers, the moment residual
as the stopping test, the generalised Jacobian ``MA^T diag(cap^2 free / ha) MA + diag(s^2 / hr)``,
the Newton step, the exact line search on the piecewise-linear directional derivative. What
differs is how the work is done, and so the last bits of the results:

- one problem at a time in compiled loops, with no temporaries and no per-call overhead (the
  numpy path spends most of its time in small-array calls: ``np.linalg.solve`` on a stack of
  18 x 18 systems, the line search's sort of all 2n kinks, masks and gathers);
- only the structural nonzeros of the moment arms (a muscle crosses about 7 of a leg block's 18
  coordinates: the Jacobian then costs ~n k^2 rather than 2 n m^2 flops);
- the Jacobian updated from one iteration to the next by the muscles that entered or left the
  free set only;
- a Cholesky factorisation of the (symmetric positive definite) Jacobian instead of LU;
- the line search sorts only the kinks inside (0, 1) (those at 0 add to the starting curvature,
  those at or beyond 1 cannot hold the root, which lies in [0, 1]).

Agreement with the numpy path (the reference) to 1e-12 on activations and moments is tested in
``tests/test_kernel.py``. Pure numerical code: arrays in, arrays out; importing this module
needs numba (``newton`` falls back to numpy without it).
"""
from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numpy as np
from numba import njit

#: numba options: compiled once per machine (cached beside the module, or in the user's cache when
#: that is read-only); division by zero gives inf/nan as in numpy, not an exception; no fastmath,
#: so the operations are IEEE ones (no reassociation)
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@dataclass(frozen=True)
class Pattern:
    """What the kernel derives from the sparsity pattern of the shared matrix ``MA`` (n, m): the
    same for every frame of a block (its moment arms change, their zeros do not), so it is
    computed once per pattern (``Pattern.of``, cached) and only the values per frame
    (``Structure.of``).

    ``order``: the coordinates in elimination order (greedy minimum degree on the graph of
    coordinates that share a muscle: a leg's coordinates before the pelvis' that couple both legs,
    so the Cholesky factor of the Jacobian has little fill). The kernel works in that order.
    Row by row (padded to the longest row), in the order's columns: ``cols`` the nonzero columns
    (``valid`` marks the real ones); for the Jacobian the pairs ``c1 <= c2`` of each row as
    positions in the row-major ``m x m`` matrix (``pairs``, ``pair_count``) and as positions
    ``first``, ``second`` in the row's nonzeros. ``factor_cols`` (m, w), ``factor_count`` (m,):
    the nonzero columns right of the diagonal in each row of the Cholesky factor. Indices are
    unsigned, so the compiled loops need no negative-index checks."""

    order: np.ndarray
    cols: np.ndarray
    valid: np.ndarray
    count: np.ndarray
    pairs: np.ndarray
    first: np.ndarray
    second: np.ndarray
    pair_count: np.ndarray
    factor_cols: np.ndarray
    factor_count: np.ndarray

    @classmethod
    def of(cls, nonzero: np.ndarray) -> Pattern:
        key = (nonzero.shape, np.packbits(nonzero).tobytes())
        if key not in _PATTERNS:
            if len(_PATTERNS) > 256:
                _PATTERNS.clear()
            _PATTERNS[key] = cls._derive(nonzero)
        return _PATTERNS[key]

    @classmethod
    def _derive(cls, nonzero: np.ndarray) -> Pattern:
        order = elimination_order(nonzero)
        nonzero = nonzero[:, order]
        factor = symbolic_factor(nonzero)
        count = nonzero.sum(axis=1)
        width = max(int(count.max(initial=0)), 1)
        cols = np.argsort(~nonzero, axis=1, kind="stable")[:, :width]
        valid = np.arange(width)[None, :] < count[:, None]
        k1, k2 = np.triu_indices(width)
        m = nonzero.shape[1]
        inside = k2[None, :] < count[:, None]  # both columns inside the row's nonzeros (k1 <= k2)
        kept = np.argsort(~inside, axis=1, kind="stable")  # the row's real pairs first
        first, second = k1[kept], k2[kept]
        pairs = np.take_along_axis(cols, first, axis=1) * m + np.take_along_axis(cols, second, axis=1)
        f_count = factor.sum(axis=1)
        f_cols = np.argsort(~factor, axis=1, kind="stable")[:, :max(int(f_count.max(initial=0)), 1)]
        u32 = lambda x: np.ascontiguousarray(x, dtype=np.uint32)  # noqa: E731
        return cls(order, u32(cols), valid, u32(count), u32(pairs), first, second, u32(inside.sum(axis=1)),
                   u32(f_cols), u32(f_count))


#: patterns seen in this process (a trial's blocks keep theirs from frame to frame; deriving one
#: costs milliseconds of Python, as much as a small batch's solve)
_PATTERNS: dict[tuple, Pattern] = {}


@dataclass(frozen=True)
class Structure:
    """A ``Pattern`` with this frame's values: ``vals`` (n, w) the nonzeros of ``MA`` in the
    pattern's order, ``products`` (n, P) the Jacobian's ``MA[i,c1] MA[i,c2]`` of its pairs."""

    pattern: Pattern
    vals: np.ndarray
    products: np.ndarray
    kernel_args: tuple = ()  # the first arguments of ``_rows``, gathered once (not per call)

    @classmethod
    def of(cls, MA: np.ndarray) -> Structure:
        """The structure of ``MA``, from ``_STRUCTURES`` when this process has seen these exact
        values (keyed by their bytes, so a changed moment arm is a new entry): a window solves the
        same (frame, block) matrices on every call, and deriving one costs about as much as a
        10-sample frame's Newton iterations."""
        MA = np.ascontiguousarray(MA, dtype=np.float64)
        key = (MA.shape, MA.tobytes())
        found = _STRUCTURES.get(key)
        if found is None:
            if len(_STRUCTURES) >= _STRUCTURES_MAX:
                _STRUCTURES.clear()
            found = _STRUCTURES[key] = cls._derive(MA)
        return found

    @classmethod
    def _derive(cls, MA: np.ndarray) -> Structure:
        pat = Pattern.of(MA != 0.0)
        vals = np.where(pat.valid, np.take_along_axis(MA[:, pat.order], pat.cols.astype(np.intp), axis=1), 0.0)
        products = np.take_along_axis(vals, pat.first, axis=1) * np.take_along_axis(vals, pat.second, axis=1)
        return cls(pat, vals, products, (pat.cols, vals, pat.count, pat.pairs, products, pat.pair_count,
                                         pat.factor_cols, pat.factor_count))

    def __getattr__(self, name):  # the pattern's fields
        return getattr(self.pattern, name)


#: structures seen in this process, by their matrix's shape and bytes (a trial window's frames x
#: blocks: 41 x 2 for the Uhlrich window; about 20 kB each); cleared when full
_STRUCTURES: dict[tuple, Structure] = {}
_STRUCTURES_MAX = 2048


def coupling(nonzero: np.ndarray) -> np.ndarray:
    """(m, m) bool: coordinates that share a muscle (the Jacobian's structural nonzeros)."""
    nz = nonzero.astype(np.int64)
    return (nz.T @ nz) > 0


def elimination_order(nonzero: np.ndarray) -> np.ndarray:
    """Greedy minimum-degree order of the coordinates (ties: the lower index), with fill."""
    graph = coupling(nonzero)
    np.fill_diagonal(graph, False)
    left = list(range(graph.shape[0]))
    order = []
    while left:
        c = min(left, key=lambda k: (int(graph[k, left].sum()), k))
        nbrs = [k for k in left if graph[c, k]]
        for i in nbrs:  # eliminating c joins its neighbours
            graph[i, nbrs] = True
            graph[i, i] = False
        left.remove(c)
        order.append(c)
    return np.array(order, dtype=np.int64)


def symbolic_factor(nonzero: np.ndarray) -> np.ndarray:
    """(m, m) bool: the strictly upper nonzeros of the Cholesky factor U (J = U^T U) of a
    Jacobian with coupling ``coupling(nonzero)``, in the given column order (fill included)."""
    pattern = np.triu(coupling(nonzero), 1)
    for j in range(pattern.shape[0]):
        rows = np.nonzero(pattern[j])[0]
        pattern[np.ix_(rows, rows)] |= np.triu(np.ones((rows.size, rows.size), dtype=bool), 1)
    return pattern


def dual_newton_shared(MA, cap, b, ha, hr, s, lb, ub, qa, lam, tol: float, max_iter: int):
    """The kernel for B problems sharing ``MA`` (n, m); every other array is (B, n) or (B, m)
    (``lam``: the starting multipliers, overwritten with the solution). Returns activations (B, n),
    reserve controls (B, m), residuals (B,), iterations (B,), ``cap * (MA @ lam) - qa`` (B, n)
    at the solution and its stationarity residual (B,) (``kkt.stationarity_residual``)."""
    B, n = cap.shape
    m = MA.shape[1]
    st = Structure.of(np.asarray(MA, dtype=np.float64))
    o = st.order
    lam_o = np.ascontiguousarray(lam[:, o])
    a, r_o, t = np.empty((B, n)), np.empty((B, m)), np.empty((B, n))
    residual, iterations = np.full(B, np.inf), np.zeros(B, dtype=np.int32)
    _rows(*st.kernel_args, cap, np.ascontiguousarray(b[:, o]), ha, np.ascontiguousarray(hr[:, o]),
          np.ascontiguousarray(s[:, o]), lb, ub, qa, lam_o, float(tol), int(max_iter), a, r_o, t, residual, iterations)
    lam[:, o] = lam_o
    r = np.empty((B, m))
    r[:, o] = r_o
    stationarity = np.empty(B)
    _stationarity(ha, t, a, lb, ub, stationarity)
    return a, r, residual, iterations, t, stationarity


@njit(**_JIT)
def _rows(cols, vals, count, pairs, products, pair_count, factor_cols, factor_count, cap, b, ha, hr, s, lb, ub, qa,
          lam, tol, max_iter, a, r, t, residual, iterations):
    B, n = cap.shape
    m = b.shape[1]
    g = np.empty(n)
    F, step, q_r, s2 = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    J, base = np.empty((m, m)), np.empty((m, m))
    free = np.zeros(n, dtype=np.bool_)
    at, change = np.empty(2 * n), np.empty(2 * n)
    for row in range(B):
        lm = lam[row]
        for c in range(m):
            s2[c] = s[row, c] * s[row, c]
            q_r[c] = s2[c] / hr[row, c]
        for it in range(max_iter + 1):
            res = _evaluate(cols, vals, count, cap[row], b[row], ha[row], hr[row], s2, lb[row], ub[row], qa[row], lm,
                            t[row], a[row], F)
            residual[row] = res
            if not res > tol or it == max_iter:
                break
            iterations[row] += 1
            _jacobian(pairs, products, pair_count, cap[row], ha[row], lb[row], ub[row], q_r, t[row], free, base, it == 0,
                      J)
            if not _cholesky_solve(J, factor_cols, factor_count, F, step):  # cannot fail with reserves
                residual[row] = np.inf
                break
            alpha = _line_search(cols, vals, count, cap[row], ha[row], lb[row], ub[row], b[row], q_r, t[row], lm, F,
                                 step, g, at, change)
            for c in range(m):
                lm[c] += alpha * step[c]
        for c in range(m):
            r[row, c] = s[row, c] * lm[c] / hr[row, c]


@njit(**_JIT)
def _stationarity(h, t, a, l, u, out):
    """``kkt.stationarity_residual(a, h, t, l, u)`` row by row (the same operations)."""
    B, n = a.shape
    for row in range(B):
        worst, scale = 0.0, 0.0
        for i in range(n):
            v = _violation(h[row, i] * a[row, i] - t[row, i], a[row, i], l[row, i], u[row, i])
            if not v <= worst:
                worst = v
            if not abs(t[row, i]) <= scale:
                scale = abs(t[row, i])
        out[row] = worst / (1.0 + scale)


@njit(**_JIT)
def _stationarity_exponent(h, t, a, l, u, p, floor, fast, out):
    """``kkt.stationarity_residual(a, h, t, l, u, p)`` row by row: the gradient of ``w a^p`` (``h``
    = 2 w) as numpy forms it, ``p * 0.5 * h * maximum(a, floor) ** (p - 2) * a - t`` left to right,
    its power as ``_npy_power`` (``fast``: numpy's fast path for this shape)."""
    B, n = a.shape
    for row in range(B):
        worst, scale = 0.0, 0.0
        half, e = p[row] * 0.5, p[row] - 2.0
        for i in range(n):
            g = half * h[row, i] * _npy_power(_npy_maximum(a[row, i], floor[row]), e, fast) * a[row, i] - t[row, i]
            v = _violation(g, a[row, i], l[row, i], u[row, i])
            if not v <= worst:
                worst = v
            if not abs(t[row, i]) <= scale:
                scale = abs(t[row, i])
        out[row] = worst / (1.0 + scale)


@njit(**_JIT)
def _violation(g, a, l, u):
    """One muscle's term of the KKT check: ``g`` must vanish off the bounds, be >= 0 at the
    lower and <= 0 at the upper one (``kkt.stationarity_residual``'s nested ``where``)."""
    at_lb = a <= l + 1e-12
    at_ub = a >= u - 1e-12
    if at_lb and at_ub:
        return 0.0
    if at_lb:
        return max(-g, 0.0)
    if at_ub:
        return max(g, 0.0)
    return abs(g)


@njit(**_JIT)
def _npy_maximum(x, y):
    """numpy's ``maximum`` of two floats (a NaN propagates)."""
    return x if x >= y or x != x else y


@njit(**_JIT)
def _npy_power(x, y, fast):
    """numpy's ``power`` of one float: libm's ``pow`` (numba's ``**``), except where numpy takes its
    fast path for an exponent broadcast along the inner loop (``fast``, which depends on the
    shapes: ``exponent_fast_path``), which gives these exponents' exact forms instead."""
    if fast:
        if y == -1.0:
            return 1.0 / x
        if y == 0.0:
            return 1.0
        if y == 0.5:
            return np.sqrt(x)
        if y == 1.0:
            return x
        if y == 2.0:
            return x * x
    return x ** y


@njit(**_JIT)
def _evaluate(cols, vals, count, cap, b, h, hr, s2, l, u, q, lm, t, a, F):
    """t = cap (MA lam) - q, a = clip(t / h), F = MA^T (cap a) + s^2 lam / hr - b; returns max |F|."""
    n = cap.size
    m = F.size
    for c in range(m):
        F[c] = 0.0
    for i in range(n):
        acc = 0.0
        for k in range(count[i]):
            acc += vals[i, k] * lm[cols[i, k]]
        ti = cap[i] * acc - q[i]
        t[i] = ti
        ai = min(max(ti / h[i], l[i]), u[i])
        a[i] = ai
        force = cap[i] * ai
        for k in range(count[i]):
            F[cols[i, k]] += vals[i, k] * force
    res = 0.0
    for c in range(m):
        F[c] = F[c] + s2[c] * lm[c] / hr[c] - b[c]
        if not abs(F[c]) <= res:  # a NaN residual stays NaN (not converged), as in numpy's max
            res = abs(F[c])
    return res


@njit(**_JIT)
def _jacobian(pairs, products, pair_count, cap, h, l, u, q_r, t, free, base, fresh, J):
    """The upper triangle of ``MA^T diag(cap^2 free / h) MA + diag(q_r)`` (m x m) into ``J``.

    ``base`` keeps the sum between the iterations of one problem, and ``free`` the muscles in it:
    from the second iteration on only the muscles that entered or left the free set are added or
    taken away (within a frame the weights ``cap^2 / h`` do not change, and a Newton step moves few
    muscles across a bound)."""
    n = cap.size
    m = q_r.size
    Bf = base.reshape(m * m)
    if fresh:
        Bf[:] = 0.0
        for c in range(m):
            base[c, c] = q_r[c]
    for i in range(n):
        x = t[i] / h[i]
        now = x > l[i] and x < u[i]
        if fresh:
            free[i] = now
            if not now:
                continue
            w = cap[i] * cap[i] / h[i]
        elif now == free[i]:
            continue
        else:
            free[i] = now
            w = cap[i] * cap[i] / h[i] if now else -(cap[i] * cap[i] / h[i])
        for p in range(pair_count[i]):
            Bf[pairs[i, p]] += w * products[i, p]
    J[:, :] = base


@njit(**_JIT)
def _cholesky_solve(J, factor_cols, factor_count, F, step) -> bool:
    """step = -J^-1 F by J = U^T U on the factor's structural nonzeros (U overwrites J's upper
    triangle; right-looking); False if J is not positive definite."""
    m = F.size
    for j in range(m):
        d = J[j, j]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        J[j, j] = d
        cs = factor_cols[j]
        for p in range(factor_count[j]):
            J[j, cs[p]] /= d
        for p in range(factor_count[j]):
            i = cs[p]
            v = J[j, i]
            for q in range(p, factor_count[j]):
                J[i, cs[q]] -= v * J[j, cs[q]]
    for i in range(m):  # U^T y = -F, by rows of U
        step[i] = -F[i]
    for j in range(m):
        y = step[j] / J[j, j]
        step[j] = y
        cs = factor_cols[j]
        for p in range(factor_count[j]):
            step[cs[p]] -= J[j, cs[p]] * y
    for i in range(m - 1, -1, -1):  # U step = y
        v = step[i]
        cs = factor_cols[i]
        for p in range(factor_count[i]):
            v -= J[i, cs[p]] * step[cs[p]]
        step[i] = v / J[i, i]
    return True


@njit(**_JIT)
def _line_search(cols, vals, count, cap, h, l, u, b, q_r, t, lm, F, step, g, at, change):
    """``newton._line_search`` for one problem: 1 when the dual still descends at the full step,
    else the root in [0, 1] of its piecewise-linear directional derivative."""
    n = cap.size
    m = F.size
    slope0 = 0.0
    slope1 = 0.0
    k0 = 0.0
    for c in range(m):
        slope0 += F[c] * step[c]
        slope1 += (q_r[c] * (lm[c] + step[c]) - b[c]) * step[c]
        k0 += q_r[c] * step[c] * step[c]
    for i in range(n):
        acc = 0.0
        for k in range(count[i]):
            acc += vals[i, k] * step[cols[i, k]]
        g[i] = cap[i] * acc
        slope1 += g[i] * min(max((t[i] + g[i]) / h[i], l[i]), u[i])
    if not slope1 > 1e-12 * abs(slope0):
        return 1.0
    # the kinks: muscle i is strictly inside its bounds on one interval [enter, leave] of the step
    # length, adding g_i^2 / h_i to the derivative's slope there
    events = 0
    for i in range(n):
        gi = g[i]
        if gi == 0.0:
            continue
        at_l = (h[i] * l[i] - t[i]) / gi
        at_u = (h[i] * u[i] - t[i]) / gi
        leave = max(at_l, at_u)
        if not leave > 0.0:
            continue
        k = gi * gi / h[i]
        if k == 0.0:
            continue
        enter = max(min(at_l, at_u), 0.0)
        if enter == 0.0:
            k0 += k
        elif enter < 1.0:
            at[events] = enter
            change[events] = k
            events += 1
        if leave < 1.0:
            at[events] = leave
            change[events] = -k
            events += 1
    for j in range(1, events):  # insertion sort: few kinks lie inside (0, 1)
        x, dk = at[j], change[j]
        i = j - 1
        while i >= 0 and at[i] > x:
            at[i + 1], change[i + 1] = at[i], change[i]
            i -= 1
        at[i + 1], change[i + 1] = x, dk
    start, slope, curvature = 0.0, slope0, k0
    for j in range(events):
        slope_at = slope + curvature * (at[j] - start)
        if slope_at >= 0.0:
            break
        start, slope = at[j], slope_at
        curvature += change[j]
    root = start - slope / (curvature if curvature > 0.0 else np.inf)
    return min(max(root, 0.0), 1.0)


@njit(**_JIT)
def interpolate_tables(grid, first, second, activation, out_first, out_second):
    """``structure.interpolate_table`` of two (G, M) tables at ``interpolation_weights(grid,
    activation)`` (S, M), with the same floating-point operations (so the same bits): the
    activation clamped to the grid, its cell by bisection (``searchsorted(side="right")``), the
    linear weights ``t[lo] (1 - frac) + t[lo + 1] frac``."""
    S, M = activation.shape
    G = grid.size
    g0, g1 = grid[0], grid[G - 1]
    for s in range(S):
        for j in range(M):
            x = min(max(activation[s, j], g0), g1)
            lo, hi = 0, G  # first index with grid[index] > x
            while lo < hi:
                mid = (lo + hi) >> 1
                if grid[mid] <= x:
                    lo = mid + 1
                else:
                    hi = mid
            hi = min(max(lo, 1), G - 1)
            lo = hi - 1
            frac = (x - grid[lo]) / (grid[hi] - grid[lo])
            out_first[s, j] = first[lo, j] * (1.0 - frac) + first[hi, j] * frac
            out_second[s, j] = second[lo, j] * (1.0 - frac) + second[hi, j] * frac


@dataclass(frozen=True)
class WindowPlan:
    """The structures of a window's muscle blocks at every frame, stacked for ``window``: per block
    k and frame f the ``Structure`` of the block's moment arms (padded to the largest block, row
    and width: the kernel's loops stop at each row's counts, so the padding is never read), its
    moment arms (F, n, c) and its muscles and coordinates. Derived once per trial window
    (``WindowPlan.of``, cached by the arms' bytes)."""

    muscles: np.ndarray  # (K, n) int64, the first n_k real
    n_muscles: np.ndarray  # (K,) int64
    coordinates: np.ndarray  # (K, c) int64
    n_coordinates: np.ndarray  # (K,) int64
    arms: np.ndarray  # (K, F, n, c)
    order: np.ndarray  # (K, F, c) int64
    cols: np.ndarray  # (K, F, n, W) uint32, and so on: the ``Structure.kernel_args``, stacked
    vals: np.ndarray
    count: np.ndarray
    pairs: np.ndarray
    products: np.ndarray
    pair_count: np.ndarray
    factor_cols: np.ndarray
    factor_count: np.ndarray

    @classmethod
    def of(cls, blocks: tuple, block_arms, muscles=None, coordinates=None) -> WindowPlan:
        """The plan of the muscle blocks ``blocks`` (an object ``structure.trial_blocks`` keeps
        for one array of moment arms, the same object for the same values): cached by its
        identity, so a solve pays no hashing of the arms beyond ``trial_blocks``' own.
        ``block_arms`` (F, n, c), ``muscles`` and ``coordinates`` per muscle block, or a callable
        giving them (called on a miss only)."""
        found = _PLANS.get(id(blocks))
        if found is not None and found[0] is blocks:
            return found[1]
        with _PLANS_LOCK:  # derived once (0.2 s of Python for the Uhlrich window) when two threads' first solves ask at once
            found = _PLANS.get(id(blocks))
            if found is None or found[0] is not blocks:
                if len(_PLANS) >= 16:
                    _PLANS.clear()
                parts = (block_arms, muscles, coordinates) if not callable(block_arms) else block_arms()
                found = _PLANS[id(blocks)] = (blocks, cls._derive(*parts))  # the blocks held: their id stays theirs
        return found[1]

    @classmethod
    def _derive(cls, block_arms, muscles, coordinates) -> WindowPlan:
        K, F = len(block_arms), block_arms[0].shape[0]
        structures = [[Structure.of(arms[f]) for f in range(F)] for arms in block_arms]
        n = max(a.shape[1] for a in block_arms)
        c = max(a.shape[2] for a in block_arms)
        widths = [max(st.kernel_args[i].shape[1] for row in structures for st in row) for i in (0, 3, 6)]

        def stacked(i, shape, dtype):  # kernel_args[i] of every (block, frame), zero-padded
            out = np.zeros((K, F, *shape), dtype=dtype)
            for k, row in enumerate(structures):
                for f, st in enumerate(row):
                    x = st.kernel_args[i]
                    out[(k, f, *(slice(0, s) for s in x.shape))] = x
            return out

        arms = np.zeros((K, F, n, c))
        order = np.zeros((K, F, c), dtype=np.int64)
        for k, a in enumerate(block_arms):
            arms[k, :, :a.shape[1], :a.shape[2]] = a
            for f in range(F):
                order[k, f, :a.shape[2]] = structures[k][f].order
        pad = lambda xs, w: np.array([np.pad(x, (0, w - x.size)) for x in xs], dtype=np.int64)  # noqa: E731
        return cls(pad(muscles, n), np.array([m.size for m in muscles], dtype=np.int64), pad(coordinates, c),
                   np.array([x.size for x in coordinates], dtype=np.int64), arms, order,
                   stacked(0, (n, widths[0]), np.uint32), stacked(1, (n, widths[0]), np.float64),
                   stacked(2, (n,), np.uint32), stacked(3, (n, widths[1]), np.uint32),
                   stacked(4, (n, widths[1]), np.float64), stacked(5, (n,), np.uint32),
                   stacked(6, (c, widths[2]), np.uint32), stacked(7, (c,), np.uint32))

    def kernel_args(self) -> tuple:
        return (self.muscles, self.n_muscles, self.coordinates, self.n_coordinates, self.arms, self.order,
                self.cols, self.vals, self.count, self.pairs, self.products, self.pair_count, self.factor_cols,
                self.factor_count)


def kernel_array(x, dtype=np.float64) -> np.ndarray:
    """``x`` as the window kernel takes it: C-contiguous and writable (numba compiles, or loads
    from its cache, one version per argument type, and a read-only view, such as a broadcast, is
    another type than the writable arrays ``warm_window`` compiles for)."""
    return np.require(x, dtype, ("C", "W"))


def warm_window() -> None:
    """Compile ``window`` (or load it from numba's cache) for the argument types a solve passes."""
    MA = np.array([[[0.05, 0.0], [0.02, 0.03]]])  # one frame, two muscles, two coordinates
    plan = WindowPlan._derive((MA,), (np.arange(2),), (np.arange(2),))  # not cached
    S, F, M, C = 1, 1, 2, 3
    f64 = lambda *shape: np.ones(shape)  # noqa: E731
    window(0, f64(S, M), np.zeros((1, S, 2)), *plan.kernel_args(), True, np.array([0.0, 1.0]), 1000.0 * f64(F, 2, M),
           f64(F, 2, M), np.zeros(M), np.zeros((0, M)), f64(F, C), f64(C), np.array([2], dtype=np.int64),
           np.zeros(0, dtype=np.int64), np.zeros((S, F, 0)), 2.0 * f64(S, M), 2.0 * f64(C), np.zeros((1, F, M)),
           np.zeros((1, F, M)), f64(1, F, M), f64(S, M), np.zeros(0), np.zeros(0), False, np.zeros(1, dtype=bool),
           1e-9, 400, 1e-9, 200, np.zeros((S, F, M)), np.zeros((S, F, M)), np.zeros((S, F, C)), np.zeros((S, F)),
           np.zeros((S, F), dtype=np.int32), np.ones((S, F), dtype=bool))


#: a float whose libm square ``pow(x, 2.0)`` is not ``x * x`` (one ulp apart), so a power of it
#: tells numpy's fast path from its ``pow`` loop
_PROBE = 0.2773776819219355


@functools.cache
def exponent_fast_path(S: int, n: int) -> bool | None:
    """Whether numpy's ``maximum(a, floor) ** (p[:, None] - 2.0)`` for (S, n) activations takes
    ``power``'s fast path (exact forms for the exponents -1, 0, 0.5, 1, 2: ``1 / x``, ``x * x``,
    ...) or libm's ``pow``: numpy takes it when the exponent reaches its inner loop with stride 0,
    which depends on how its iterator lays out (and buffers) the loop for these shapes (numpy 2.4:
    for S = 1, not for S > 1). Asked of numpy itself, with the same shapes; None when the answer
    is not one for the whole array (the compiled window is then not used)."""
    base = np.full((S, n), _PROBE)
    y = base ** (np.full(S, 4.0)[:, None] - 2.0)
    if math.pow(_PROBE, 2.0) == _PROBE * _PROBE:  # pragma: no cover (another libm): no probe
        return None
    if (y == _PROBE * _PROBE).all():
        return True
    if (y == math.pow(_PROBE, 2.0)).all():
        return False
    return None


#: window plans seen in this process, by the identity of their blocks (a worker solves one or a few trials)
_PLANS: dict[int, tuple] = {}
_PLANS_LOCK = threading.Lock()


@njit(**_JIT)
def _clip(x, lo, hi):
    """numpy's ``clip`` of one float (``_NPY_CLIP``: max then min, the bound on a tie)."""
    y = x if x > lo else lo
    return y if y < hi else hi


@njit(**_JIT)
def window(first, a_prev, lam, muscles, n_muscles, coordinates, n_coordinates, arms, order, cols, vals, count, pairs,
           products, pair_count, factor_cols, factor_count, compliant, grid, active_capacity, passive_force,
           min_activation, strength, id_moments, reserve_strength, reserve_only, idle, idle_a, ha, hr, q, lb, ub,
           weights, exponent, floor, fast_full, fast_block, irls_tol, irls_max, tol, max_iter, activations, forces,
           reserves, dual, iterations, converged):
    """Frames ``first`` .. F-1 of a window without pair constraints, contact term or length
    variants (``window._solve_window``), frame after frame as the per-frame path does them, with
    the same operations (so the same bits): the capacities at the previous activations ``a_prev``
    (S, M; overwritten with the last frame's), each muscle block's right-hand side by BLAS
    (``np.dot``, numpy's ``@``), its Newton solve by ``_rows`` warm-started from ``lam`` (K, S, c;
    the multipliers of the frame before, updated), the reserve-only blocks, the idle muscles'
    activations ``idle_a`` (S, F, n_idle, from numpy's clip), and the outputs (S, F, ...) filled
    in. Returns the frame it stopped at: F, or the first frame where a problem did not converge
    (not stored, ``a_prev`` and ``lam`` left at the frame before it) for the caller's fallback.
    ``strength`` (S, M), or (0, M) for none; ``q``, ``lb``, ``ub`` (1 or S, F, M).

    A cost exponent ``exponent`` (S,; (0,) for none) as ``frame.newton_frame_exponent``: sweeps of
    the block solves with the Hessian ``irls_weights(weights, a_prev, p)``, until the batch's
    largest activation change is below ``irls_tol`` (at most ``irls_max`` sweeps, else the frame
    is handed over), the weights damped geometrically for p > 2, each sweep warm-started from the
    one before, the stationarity the last sweep's with the gradient of ``w a^p``. ``floor`` (S,):
    ``kkt.exponent_floor``; ``fast_full`` and ``fast_block`` (K,): ``exponent_fast_path`` of the
    (S, M) reweighting and of each block's (S, n) check."""
    S, M = a_prev.shape
    F = id_moments.shape[0]
    K = n_muscles.size
    cap, passive, clipped, a = np.empty((S, M)), np.empty((S, M)), np.empty((S, M)), np.empty((S, M))
    C = id_moments.shape[1]
    r = np.empty((S, C))
    lam_new = lam.copy()
    irls = exponent.size > 0
    h, a_old, t = ha.copy(), np.empty((S, M)), np.empty((S, M))
    stationarity = np.zeros(S)
    iters = np.zeros(S, dtype=np.int32)
    for f in range(first, F):
        if compliant:
            for s in range(S):
                for j in range(M):
                    clipped[s, j] = _clip(a_prev[s, j], min_activation[j], 1.0)
            interpolate_tables(grid, active_capacity[f], passive_force[f], clipped, cap, passive)
        else:
            for s in range(S):
                for j in range(M):
                    cap[s, j] = active_capacity[f, 0, j]
                    passive[s, j] = passive_force[f, 0, j]
        if strength.shape[0]:
            for s in range(S):
                for j in range(M):
                    cap[s, j] = cap[s, j] * strength[s, j]
                    passive[s, j] = passive[s, j] * strength[s, j]
        if irls and f > 0:  # the per-frame path starts a sweep from the frame before's (it is overwritten)
            a[:, :] = a_prev
        else:
            a[:, :] = 0.0
        for s in range(S):
            for i in range(idle.size):
                a[s, idle[i]] = idle_a[s, f, i]
            for c in reserve_only:
                r[s, c] = id_moments[f, c] / reserve_strength[c]
        if irls:
            _irls_weights(weights, a_prev, exponent, floor, fast_full, h)
        iters[:] = 0
        settled = not irls
        for sweep in range(irls_max if irls else 1):
            a_old[:, :] = a
            stationarity[:] = 0.0
            for k in range(K):
                if not _window_block(k, f, muscles, n_muscles, coordinates, n_coordinates, arms, order, cols, vals,
                                     count, pairs, products, pair_count, factor_cols, factor_count, cap, passive, h,
                                     id_moments, reserve_strength, hr, q, lb, ub, tol, max_iter, lam_new, a, r, t,
                                     stationarity, iters, not irls):
                    return f
            if not irls:
                break
            change = np.inf
            if sweep:
                change = 0.0
                for s in range(S):
                    for j in range(M):
                        d = abs(a[s, j] - a_old[s, j])
                        if not d <= change:  # numpy's max: a NaN propagates (and never settles)
                            change = d
            if change < irls_tol:
                settled = True
                for k in range(K):  # the last sweep's check (the per-frame path checks every sweep, keeps the last)
                    _exponent_check(k, f, muscles, n_muscles, ha, lb, ub, exponent, floor, fast_block[k], a, t,
                                    stationarity)
                break
            _damped_weights(weights, a, exponent, floor, fast_full, h)
        if not settled:
            return f
        lam[:, :, :] = lam_new
        for s in range(S):
            for j in range(M):
                activations[s, f, j] = a[s, j]
                forces[s, f, j] = cap[s, j] * a[s, j] + passive[s, j]
                a_prev[s, j] = a[s, j]
            for c in range(C):
                reserves[s, f, c] = r[s, c]
            dual[s, f] = stationarity[s]
            iterations[s, f] = iters[s]
            converged[s, f] = True
    return F


@njit(**_JIT)
def _irls_weights(weights, a, p, floor, fast, out):
    """``frame.irls_weights``: ``p * w * maximum(a, floor) ** (p - 2)``, left to right."""
    S, M = a.shape
    for s in range(S):
        e = p[s] - 2.0
        for j in range(M):
            out[s, j] = p[s] * weights[s, j] * _npy_power(_npy_maximum(a[s, j], floor[s]), e, fast)


@njit(**_JIT)
def _damped_weights(weights, a, p, floor, fast, h):
    """``newton_frame_exponent``'s update of the Hessian ``h`` at the activations ``a``: the new
    weights, or for p > 2 their geometric mean with the old ones, ``sqrt(h * h_new)``."""
    S, M = a.shape
    for s in range(S):
        e = p[s] - 2.0
        for j in range(M):
            new = p[s] * weights[s, j] * _npy_power(_npy_maximum(a[s, j], floor[s]), e, fast)
            h[s, j] = np.sqrt(h[s, j] * new) if p[s] > 2.0 else new


@njit(**_JIT)
def _window_block(k, f, muscles, n_muscles, coordinates, n_coordinates, arms, order, cols, vals, count, pairs,
                  products, pair_count, factor_cols, factor_count, cap, passive, h, id_moments, reserve_strength,
                  hr, q, lb, ub, tol, max_iter, lam, a, r, t, stationarity, iters, check):
    """Muscle block ``k`` of frame ``f`` (``frame._newton_block`` without pairs or contact):
    gather, the right-hand side, ``_rows`` with the Hessian ``h`` from the multipliers ``lam``
    (updated); writes ``a``, ``r``, ``t`` (``cap * (MA @ lam) - q``, (S, M)) and takes the maximum
    into ``iters`` and (``check``: the KKT check with ``h``, p = 2) ``stationarity``. False when a
    problem did not converge."""
    S = cap.shape[0]
    n, m = n_muscles[k], n_coordinates[k]
    ms, cs, o = muscles[k, :n], coordinates[k, :m], order[k, f, :m]
    ls, us, qs = lb.shape[0] > 1, ub.shape[0] > 1, q.shape[0] > 1
    MA = np.ascontiguousarray(arms[k, f, :n, :m])
    P = np.empty((S, n))
    cap_b, h_b, l_b, u_b, q_b = np.empty((S, n)), np.empty((S, n)), np.empty((S, n)), np.empty((S, n)), np.empty((S, n))
    for s in range(S):
        for i in range(n):
            j = ms[i]
            P[s, i] = passive[s, j]
            cap_b[s, i] = cap[s, j]
            h_b[s, i] = h[s, j]
            l_b[s, i] = lb[s if ls else 0, f, j]
            u_b[s, i] = ub[s if us else 0, f, j]
            q_b[s, i] = q[s if qs else 0, f, j]
    PM = np.dot(P, MA)
    b_o, hr_o, s_o, lam_o = np.empty((S, m)), np.empty((S, m)), np.empty((S, m)), np.empty((S, m))
    for s in range(S):
        for c in range(m):
            oc = o[c]
            b_o[s, c] = id_moments[f, cs[oc]] - PM[s, oc]
            hr_o[s, c] = hr[cs[oc]]
            s_o[s, c] = reserve_strength[cs[oc]]
            lam_o[s, c] = lam[k, s, oc]
    a_b, r_o, t_b = np.empty((S, n)), np.empty((S, m)), np.empty((S, n))
    residual, it_b = np.full(S, np.inf), np.zeros(S, dtype=np.int32)
    _rows(cols[k, f], vals[k, f], count[k, f], pairs[k, f], products[k, f], pair_count[k, f], factor_cols[k, f],
          factor_count[k, f], cap_b, b_o, h_b, hr_o, s_o, l_b, u_b, q_b, lam_o, tol, max_iter, a_b, r_o, t_b,
          residual, it_b)
    if check:
        kkt = np.empty(S)
        _stationarity(h_b, t_b, a_b, l_b, u_b, kkt)
        _maximum_into(stationarity, kkt)
    ok = True
    for s in range(S):
        if not residual[s] <= tol:
            ok = False
        for c in range(m):
            lam[k, s, o[c]] = lam_o[s, c]
            r[s, cs[o[c]]] = r_o[s, c]
        for i in range(n):
            a[s, ms[i]] = a_b[s, i]
            t[s, ms[i]] = t_b[s, i]
        if it_b[s] > iters[s]:
            iters[s] = it_b[s]
    return ok


@njit(**_JIT)
def _exponent_check(k, f, muscles, n_muscles, ha, lb, ub, exponent, floor, fast, a, t, stationarity):
    """Block ``k``'s KKT check with the cost exponent (``frame._newton_block``'s, with ``ha`` =
    2 w: the gradient of ``w a^p``) of the solution in ``a`` and ``t``, its maximum into
    ``stationarity``."""
    S = a.shape[0]
    n = n_muscles[k]
    ms = muscles[k, :n]
    ls, us = lb.shape[0] > 1, ub.shape[0] > 1
    ha_b, t_b, a_b, l_b, u_b = np.empty((S, n)), np.empty((S, n)), np.empty((S, n)), np.empty((S, n)), np.empty((S, n))
    for s in range(S):
        for i in range(n):
            j = ms[i]
            ha_b[s, i], t_b[s, i], a_b[s, i] = ha[s, j], t[s, j], a[s, j]
            l_b[s, i] = lb[s if ls else 0, f, j]
            u_b[s, i] = ub[s if us else 0, f, j]
    kkt = np.empty(S)
    _stationarity_exponent(ha_b, t_b, a_b, l_b, u_b, exponent, floor, fast, kkt)
    _maximum_into(stationarity, kkt)


@njit(**_JIT)
def _maximum_into(out, x):
    """``out = np.maximum(out, x)`` (a NaN propagates)."""
    for s in range(out.size):
        if x[s] > out[s] or x[s] != x[s]:
            out[s] = x[s]
