"""Optimality checks of a solution: the moment residual and the stationarity (KKT) residual.

The solver's paths (Newton, qpsolvers, pair constraints, contact term) report the same two
residuals, so one ``is_optimal`` judges every solution. Pure numpy.
"""
from __future__ import annotations

import numpy as np

from ..trial import PreparedTrial

#: solutions used for results must match the moments to this (N.m) and satisfy stationarity to
#: this (scaled) tolerance; the fast path reaches ~1e-12
OPTIMAL_MOMENT_NM = 1e-6
OPTIMAL_DUAL = 1e-6

#: activation below which the weight of a cost exponent p != 2 is held (1e-4 for p < 2 keeps it
#: finite; 0.01 for p > 2 keeps near-zero muscles from becoming free, which stalls the Newton
#: solves). Muscles below it carry negligible force; the KKT check uses the same floored weights.
IRLS_FLOOR = {False: 1e-4, True: 1e-2}


def exponent_floor(p: np.ndarray) -> np.ndarray:
    """(S, 1) activation floor of the cost exponents ``p`` (S,)."""
    return np.where(p > 2.0, IRLS_FLOOR[True], IRLS_FLOOR[False])[:, None]


def stationarity_residual(a, ha, t, lb, ub, p=None) -> np.ndarray:
    """KKT check of the muscle variables: gradient ``ha a - A^T lam`` (``p w a^(p-1) - A^T lam``
    for a cost exponent p) must vanish where a bound is inactive, be >= 0 at the lower and <= 0 at
    the upper bound. Scaled by the gradient size."""
    if p is None:
        g = ha * a - t
    else:  # gradient of w a^p, with the IRLS floor as in the weights
        g = p[:, None] * 0.5 * ha * np.maximum(a, exponent_floor(p)) ** (p[:, None] - 2.0) * a - t
    at_lb = a <= lb + 1e-12
    at_ub = a >= ub - 1e-12
    viol = np.where(at_lb & at_ub, 0.0, np.where(at_lb, np.maximum(-g, 0.0),
                    np.where(at_ub, np.maximum(g, 0.0), np.abs(g))))
    scale = 1.0 + np.abs(t).max(axis=1)
    return viol.max(axis=1) / scale


def moment_residual(trial: PreparedTrial, forces: np.ndarray, reserve_actuation: np.ndarray) -> np.ndarray:
    """Max |sum_i F_i r_ic + reserve_c - M_ID,c| per (sample, frame), from forces alone.

    One stacked product over the frames (speed: a loop of 41 small products was half a
    millisecond of a 10-sample solve's fixed cost): numpy's matmul makes, frame by frame, the same
    BLAS call on the same operands as ``forces[:, f] @ moment_arms[f]``, so the same bits
    (the frame-by-frame loop in ``tests/test_solver_caches.py``)."""
    moments = np.matmul(forces.transpose(1, 0, 2), trial.moment_arms) + reserve_actuation.transpose(1, 0, 2)
    return np.ascontiguousarray(np.abs(moments - trial.id_moments[:, None]).max(axis=2).T)
