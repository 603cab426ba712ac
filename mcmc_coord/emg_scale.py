"""EMG amplitude scales: one bounded factor per channel, fitted once per subject (pure numpy/scipy).

Normalised surface EMG is not activation: its amplitude depends on the normalisation trial,
electrode placement and crosstalk, so a tracking band ``|a - EMG| <= tol`` around the raw
envelope can ask muscles for less (or more) force than the joint moments need, and the reserves
carry the rest. EMG-constrained solvers in the field therefore scale each channel: the KU Leuven
MuscleRedundancySolver (EMG-constrained mode) has a bounded factor per muscle (``MinScale``,
``MaxScale``) that it optimises together with the activations; CEINMS adjusts EMG-to-activation
gains during calibration.

``fit_scales`` does the former on calibration frames, as one convex QP over every frame's
activations ``a``, reserve controls ``r`` and the channels' scales ``s``::

    min  sum_f [ sum_m a_fm^2 + w_r sum_c r_fc^2 + gamma sum_(m mapped to j) (a_fm - s_j e_fj)^2 ]
    s.t. moments matched at every frame (the trial's moment arms, capacities, reserves),
         |a_fm - s_j e_fj| <= tol for every mapped muscle (the run's tracking band),
         0 <= a <= 1,  lo_j <= s_j <= hi_j.

The first two terms are the reference static optimisation (all weights 1) with heavy reserves
(``w_r``), so the scales are those under which the band is feasible with the least reserve and
effort; the ``gamma`` term breaks the tie between scales that all admit the same activations
(it makes the fit exact when the EMG is a scaled SO solution). Compliant tendons make the
capacities depend on the previous frame's activation: the fit is repeated with the capacities of
its own activations (``passes``). The scales are then fixed for a whole Monte Carlo run.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import SolveError


@dataclass(frozen=True)
class ScaleSettings:
    """Bounds and weights of the fit (``[emg] scale_bounds``, ``scale_reserve_weight``, ``scale_gamma``)."""

    lower: float = 0.2
    upper: float = 5.0
    reserve_weight: float = 1000.0
    gamma: float = 10.0
    tolerance: float = 0.02
    passes: int = 3
    unmapped_weight: float = 1.0  # effort weight of the muscles no channel drives


@dataclass(frozen=True)
class CalibrationFrames:
    """One calibration window: its prepared trial, its unscaled per-channel EMG (F, J) on the
    trial's frames, and the muscles each channel drives (indices into ``trial.muscles``)."""

    trial: object
    emg: np.ndarray
    muscles: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class ScaleFit:
    channels: tuple[str, ...]
    scales: np.ndarray  # (J,)
    at_bound: tuple[str, ...]  # channels whose scale sits on a bound
    upper: np.ndarray  # (J,) the upper bound used (also capped so that s * max EMG - tol <= 1)
    frames: int
    max_reserve: float  # the fit's largest |reserve actuation| (N.m) over every coordinate and frame

    def as_dict(self) -> dict[str, float]:
        return {c: float(s) for c, s in zip(self.channels, self.scales)}


def _previous(trial, a: np.ndarray) -> np.ndarray:
    """(F, M) activation of the frame before each frame (frame 0: the trial's initial activation)."""
    prev = np.empty_like(a)
    prev[0] = trial.initial_activation
    prev[1:] = a[:-1]
    return prev


def _frame_data(trial, prev: np.ndarray):
    from .solve.structure import frame_capacity

    caps, passives = [], []
    for f in range(trial.n_frames):
        cap, passive = frame_capacity(trial, f, prev[f][None, :])
        caps.append(np.asarray(cap)[0])
        passives.append(np.asarray(passive)[0])
    return np.array(caps), np.array(passives)


def _qp(windows: list[CalibrationFrames], prevs: list[np.ndarray], settings: ScaleSettings, upper: np.ndarray):
    """One pass of the fit's QP; returns (scales, per-window activations, per-window reserve actuation)."""
    import qpsolvers

    J = upper.size
    blocks_P, q_parts, rows_A, b_eq, rows_G, g_lo, g_hi, lo, hi = [], [], [], [], [], [], [], [], []
    sizes = []
    s_cols = []  # (row-block, column in s, coefficient) collected as sparse triplets
    offset = 0
    for w, prev in zip(windows, prevs):
        trial = w.trial
        F, M, C = trial.n_frames, trial.n_muscles, len(trial.coordinates)
        cap, passive = _frame_data(trial, prev)
        n = M + C
        sizes.append((offset, F, M, C))
        effort = np.full(M, float(settings.unmapped_weight))
        effort[np.concatenate(w.muscles)] = 1.0
        for f in range(F):
            base = offset + f * n
            diag = np.concatenate([2.0 * effort, np.full(C, 2.0 * settings.reserve_weight)])
            lin = np.zeros(n)
            for j, ms in enumerate(w.muscles):
                diag[ms] += 2.0 * settings.gamma
                # cross term -2 gamma e a s and gamma e^2 s^2 go in the (a, s) and (s, s) blocks
                s_cols.append((base + ms, j, -2.0 * settings.gamma * w.emg[f, j]))
                s_cols.append((None, j, 2.0 * settings.gamma * w.emg[f, j] ** 2 * len(ms)))
            blocks_P.append(sp.diags(diag))
            q_parts.append(lin)
            MA = trial.moment_arms[f]
            A = sp.hstack([sp.csr_matrix(MA.T * cap[f]), sp.diags(trial.reserve_strength)])
            rows_A.append((base, A))
            b_eq.append(trial.id_moments[f] - passive[f] @ MA)
            for j, ms in enumerate(w.muscles):
                for m in ms:
                    rows_G.append((base + m, j, -w.emg[f, j]))
                    g_lo.append(-settings.tolerance)
                    g_hi.append(settings.tolerance)
            lo.append(np.concatenate([np.zeros(M), np.full(C, -np.inf)]))
            hi.append(np.concatenate([np.ones(M), np.full(C, np.inf)]))
        offset += F * n
    N = offset + J
    diag = sp.block_diag(blocks_P + [sp.csr_matrix((J, J))], format="coo")
    rows, cols, vals = [diag.row], [diag.col], [diag.data]
    for row, j, v in s_cols:
        if row is None:  # gamma e^2 s^2 per mapped muscle: P_ss = 2 gamma e^2
            rows.append(np.array([offset + j])), cols.append(np.array([offset + j])), vals.append(np.array([v]))
        else:  # -2 gamma e a s = 1/2 (P_as + P_sa) a s with P_as = P_sa = -2 gamma e
            r = np.atleast_1d(row)
            rows += [r, np.full(r.size, offset + j)]
            cols += [np.full(r.size, offset + j), r]
            vals += [np.full(r.size, v), np.full(r.size, v)]
    P = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
    q = np.concatenate(q_parts + [np.zeros(J)])
    eq_blocks = []
    for base, A in rows_A:
        A = sp.csr_matrix(A)
        eq_blocks.append(sp.hstack([sp.csr_matrix((A.shape[0], base)), A,
                                    sp.csr_matrix((A.shape[0], N - base - A.shape[1]))]))
    Aeq = sp.vstack(eq_blocks, format="csc")
    beq = np.concatenate(b_eq)
    k = len(rows_G)
    cols_a = np.array([r for r, _, _ in rows_G])
    cols_s = np.array([offset + j for _, j, _ in rows_G])
    vals_s = np.array([v for _, _, v in rows_G])
    G = sp.csc_matrix((np.concatenate([np.ones(k), vals_s]),
                       (np.concatenate([np.arange(k), np.arange(k)]), np.concatenate([cols_a, cols_s]))), shape=(k, N))
    Gall = sp.vstack([G, -G], format="csc")
    hall = np.concatenate([np.array(g_hi), -np.array(g_lo)])
    lower = np.concatenate(lo + [np.full(J, settings.lower)])
    upper_x = np.concatenate(hi + [upper])
    problem = qpsolvers.Problem(P, q, Gall, hall, Aeq, beq, lower, upper_x)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        sol = qpsolvers.solve_problem(problem, solver="osqp", eps_abs=1e-9, eps_rel=1e-9, max_iter=400_000,
                                      polishing=True, verbose=False)
    if not sol.found:
        raise SolveError("EMG scale fit: the QP found no solution (is the tracking band infeasible at every scale?)")
    x = sol.x
    acts, reserves = [], []
    for (start, F, M, C), w in zip(sizes, windows):
        block = x[start: start + F * (M + C)].reshape(F, M + C)
        acts.append(np.clip(block[:, :M], 0.0, 1.0))
        reserves.append(block[:, M:] * w.trial.reserve_strength)
    return np.clip(x[offset:], settings.lower, upper), acts, reserves


def fit_scales(channels: tuple[str, ...], windows: list[CalibrationFrames], settings: ScaleSettings = ScaleSettings(),
               start: list[np.ndarray] | None = None) -> ScaleFit:
    """The bounded per-channel scales of the module docstring, on ``windows``' frames.

    start: per window (F, M) activations whose previous frames set the compliant tendons' state
    in the first pass (default: the trial's initial activation everywhere)."""
    if not windows:
        raise SolveError("EMG scale fit: no calibration frames")
    if not (0 < settings.lower <= 1.0 <= settings.upper):
        raise SolveError(f"EMG scale bounds must satisfy 0 < lower <= 1 <= upper (got {settings.lower}, {settings.upper})")
    peak = np.max([w.emg.max(axis=0) for w in windows], axis=0)
    # a scale whose band lies above full activation somewhere cannot be tracked
    upper = np.minimum(settings.upper, (1.0 + settings.tolerance) / np.maximum(peak, 1e-12))
    upper = np.maximum(upper, settings.lower)
    prevs = [np.full((w.trial.n_frames, w.trial.n_muscles), w.trial.initial_activation) if start is None
             else _previous(w.trial, start[i]) for i, w in enumerate(windows)]
    for _ in range(max(settings.passes, 1)):
        scales, acts, reserves = _qp(windows, prevs, settings, upper)
        if windows[0].trial.tendon == "rigid":
            break
        prevs = [_previous(w.trial, a) for w, a in zip(windows, acts)]
    eps = 1e-6
    at_bound = tuple(c for c, s, u in zip(channels, scales, upper)
                     if s <= settings.lower + eps or s >= u - eps)
    return ScaleFit(tuple(channels), scales, at_bound, upper, sum(w.trial.n_frames for w in windows),
                    float(max(np.abs(r).max() for r in reserves)))


# --- a configuration's scales (the edge: prepare, EMG files, the run folder) --------------------


def leg_reserve_max(trial, sol) -> float:
    """The analysed leg's largest |reserve actuation| (N.m) over every frame and sample of ``sol``."""
    from .feasibility import leg_coordinates

    leg = leg_coordinates(trial.coordinates, trial.leg)
    return float(np.abs(sol.reserve_actuation[..., leg]).max()) if leg else 0.0
