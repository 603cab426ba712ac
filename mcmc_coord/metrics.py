"""Curve-agreement metrics, with the definition of each number in its name.

Two R^2 are in use in the papers, and they differ whenever the prediction is biased or scaled:

- ``r2_determination``: the coefficient of determination ``1 - SS_res / SS_tot`` (how much of
  the measured variance the prediction explains; negative when it does worse than the mean).
  Used by ``modes`` (moments, EMG) as ``r2``, and by the EMG-informed HJCF paper's tables.
- ``r2_correlation``: the squared Pearson correlation ``r^2`` between measured and predicted
  curves (shape agreement; blind to offset and scale). Amiri and Bull 2022 report this one for
  the hip contact force waveforms ("coefficient of determination between the measured and
  predicted waveforms").

RMSE is given over the whole cycle (every point) and over stance only; peak errors are absolute
(|predicted peak - measured peak|, in the curve's unit) and relative (% of the measured peak),
peak 1 and 2 of both curves found by ``curves.stance_peaks`` (around the vertical-GRF peaks).
"""
from __future__ import annotations

import numpy as np

from .curves import STANCE_THRESHOLD_N, stance_peaks


def r2_determination(measured, predicted, axis=-1) -> np.ndarray:
    """``1 - SS_res / SS_tot`` along ``axis`` (NaN where the measurement is constant)."""
    measured, predicted = np.asarray(measured, float), np.asarray(predicted, float)
    ss_res = ((measured - predicted) ** 2).sum(axis=axis)
    ss_tot = ((measured - measured.mean(axis=axis, keepdims=True)) ** 2).sum(axis=axis)
    return 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, np.nan)


def r2_correlation(measured, predicted, axis=-1) -> np.ndarray:
    """Squared Pearson correlation along ``axis`` (NaN where either curve is constant)."""
    x = np.asarray(measured, float)
    y = np.asarray(predicted, float)
    x = x - x.mean(axis=axis, keepdims=True)
    y = y - y.mean(axis=axis, keepdims=True)
    den = np.sqrt((x * x).sum(axis=axis) * (y * y).sum(axis=axis))
    r = (x * y).sum(axis=axis) / np.where(den > 0, den, np.nan)
    return r * r


def rmse(measured, predicted, mask=None, axis=-1) -> np.ndarray:
    """Root-mean-square error along ``axis``, over every point or only where ``mask`` is true."""
    d2 = (np.asarray(measured, float) - np.asarray(predicted, float)) ** 2
    if mask is None:
        return np.sqrt(d2.mean(axis=axis))
    m = np.broadcast_to(np.asarray(mask, bool), d2.shape)
    return np.sqrt(np.where(m, d2, 0.0).sum(axis=axis) / m.sum(axis=axis))


def peak_errors(measured, predicted, grf, threshold: float = STANCE_THRESHOLD_N) -> dict:
    """Peak 1 and 2 of each curve (``curves.stance_peaks`` with the vertical GRF ``grf`` on the
    same points): absolute magnitude error (curve unit), relative error (% of the measured peak)
    and timing error (points)."""
    m, p = np.asarray(measured, float), np.asarray(predicted, float)
    pm, pp = stance_peaks(m, grf, threshold), stance_peaks(p, grf, threshold)
    out = {}
    for k in (1, 2):
        im, ip = int(pm[f"frame{k}"]), int(pp[f"frame{k}"])
        err = abs(p[ip] - m[im])
        out[f"peak{k}"] = {"measured": float(m[im]), "predicted": float(p[ip]), "abs_error": float(err),
                           "rel_error_pct": float(err / abs(m[im]) * 100.0) if m[im] else float("nan"),
                           "timing_error_points": int(abs(ip - im))}
    return out


def curve_agreement(measured, predicted, grf, stance=None) -> dict:
    """Every metric above for one pair of curves; ``grf``: vertical GRF (N) on the same points;
    ``stance``: boolean mask of the stance points."""
    out = {"r2_determination": float(r2_determination(measured, predicted)),
           "r2_correlation": float(r2_correlation(measured, predicted)),
           "rmse_whole_cycle": float(rmse(measured, predicted)), **peak_errors(measured, predicted, grf)}
    if stance is not None:
        out["rmse_stance"] = float(rmse(measured, predicted, stance))
    return out
