"""Curve-agreement metrics, with the definition of each number in its name.

Two R^2 are in use in the papers, and they differ whenever the prediction is biased or scaled:

- ``r2_determination``: the coefficient of determination ``1 - SS_res / SS_tot`` (how much of
  the measured variance the prediction explains; negative when it does worse than the mean).
  Used by ``modes`` (moments, EMG) as ``r2``, and by the EMG-informed HJCF paper's tables.
- ``r2_correlation``: the squared Pearson correlation ``r^2`` between measured and predicted
  curves (shape agreement; blind to offset and scale). Amiri and Bull 2022 name theirs the
  "coefficient of determination (R^2) between the measured and predicted ... waveforms"
  (section 2.5, item 4) and give no formula; the phrase is used in the field for both, so
  ``validation_metrics`` reports both, each under its own name.

RMSE is given over the whole cycle (every point) and over stance only; peak errors are absolute
(|predicted peak - measured peak|, in the curve's unit) and relative (% of the measured peak),
peak 1 and 2 of both curves found by ``curves.stance_peaks`` (around the vertical-GRF peaks).

**The contact-force paper's validation metrics** (Amiri and Bull 2022, section 2.5;
``VALIDATION_METRICS``, computed by ``validation_metrics``): for each of the two stance peaks the
magnitude error in % of the measured peak (item 1: "the absolute difference between the predicted
and measured peak ..., normalized to the measured peak") and the timing error in % of the cycle
(item 2, "absolute value"); the body-weight-normalised RMSE (item 3, % BW); R^2 (item 4, both
definitions above). The paper reports the absolute errors; the signed ones (predicted - measured)
are given beside them, because the sign says whether the model over- or underestimates a peak
and whether it comes late or early. ``select_metrics`` turns a comma-separated list of names (or
``all``, ``paper``, ``signed``) into the names, with an error that lists the valid ones.
"""
from __future__ import annotations

import numpy as np

from .curves import STANCE_THRESHOLD_N, stance_peaks
from .errors import ConfigError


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


def peak_errors(measured, predicted, grf, threshold: float = STANCE_THRESHOLD_N, pct_cycle=None) -> dict:
    """Peak 1 and 2 of each curve (``curves.stance_peaks`` with the vertical GRF ``grf`` on the
    same points): the peaks and their points, magnitude error absolute (curve unit), relative (% of
    the measured peak; ``rel_error_pct`` absolute, ``rel_error_signed_pct`` predicted - measured)
    and timing error (points; with ``pct_cycle``, the points' % of the cycle, also in % of the
    cycle: ``timing_error_pct_cycle`` signed, predicted - measured, ``timing_abs_error_pct_cycle``)."""
    m, p = np.asarray(measured, float), np.asarray(predicted, float)
    pm, pp = stance_peaks(m, grf, threshold), stance_peaks(p, grf, threshold)
    out = {}
    for k in (1, 2):
        im, ip = int(pm[f"frame{k}"]), int(pp[f"frame{k}"])
        signed = p[ip] - m[im]
        rel = signed / abs(m[im]) * 100.0 if m[im] else float("nan")
        out[f"peak{k}"] = {"measured": float(m[im]), "predicted": float(p[ip]), "measured_point": im,
                           "predicted_point": ip, "abs_error": float(abs(signed)),
                           "rel_error_pct": float(abs(rel)), "rel_error_signed_pct": float(rel),
                           "timing_error_points": int(abs(ip - im))}
        if pct_cycle is not None:
            dt = float(pct_cycle[ip] - pct_cycle[im])
            out[f"peak{k}"].update(timing_error_pct_cycle=dt, timing_abs_error_pct_cycle=abs(dt))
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


#: name -> (label, unit) of the contact-force paper's validation metrics (Amiri and Bull 2022,
#: section 2.5, items 1-4), in report order; "abs" are the paper's, "signed" predicted - measured
VALIDATION_METRICS = {
    "rmse_pct_bw": ("RMSE", "% BW"),
    "r2_determination": ("R^2, coefficient of determination (1 - SS_res/SS_tot)", "dimensionless"),
    "r2_correlation": ("R^2, squared Pearson correlation", "dimensionless"),
    **{name: (f"peak {k} {what}", unit) for k in (1, 2) for name, what, unit in (
        (f"peak{k}_magnitude_abs_error_pct", "magnitude error, absolute", "% measured peak"),
        (f"peak{k}_magnitude_error_pct", "magnitude error, signed (model - measured)", "% measured peak"),
        (f"peak{k}_timing_abs_error_pct_cycle", "timing error, absolute", "% cycle"),
        (f"peak{k}_timing_error_pct_cycle", "timing error, signed (model - measured)", "% cycle"))},
}

#: named selections for ``select_metrics``: the paper's own numbers (absolute errors, both R^2)
METRIC_SETS = {
    "all": tuple(VALIDATION_METRICS),
    "paper": tuple(n for n in VALIDATION_METRICS if "error_pct" not in n or "abs" in n),
    "signed": ("rmse_pct_bw", *(n for n in VALIDATION_METRICS if "error" in n and "abs" not in n)),
}


def select_metrics(text: str | None) -> tuple[str, ...]:
    """Validation-metric names from ``"name,name,..."`` (names of ``VALIDATION_METRICS`` or sets of
    ``METRIC_SETS``; None or empty: all), in report order, each once."""
    if not text:
        return METRIC_SETS["all"]
    chosen = set()
    for item in (s.strip() for s in text.split(",")):
        if item in METRIC_SETS:
            chosen.update(METRIC_SETS[item])
        elif item in VALIDATION_METRICS:
            chosen.add(item)
        else:
            raise ConfigError(f"unknown metric {item!r} (known: {', '.join([*METRIC_SETS, *VALIDATION_METRICS])})")
    return tuple(n for n in VALIDATION_METRICS if n in chosen)


def validation_metrics(measured, predicted, bw: float, pct_cycle, grf, names=None) -> dict[str, float]:
    """The contact-force paper's validation metrics of one curve pair (``VALIDATION_METRICS``;
    ``names``: a selection, default all). ``measured``, ``predicted`` in newtons on the same points
    (no NaN), ``bw`` body weight (N), ``pct_cycle`` each point's % of the cycle, ``grf`` the analysed
    foot's vertical GRF (N) on those points (it places the peak windows, ``curves.stance_peaks``)."""
    m, p = np.asarray(measured, float), np.asarray(predicted, float)
    out = {"rmse_pct_bw": float(rmse(m, p)) / bw * 100.0,
           "r2_determination": float(r2_determination(m, p)), "r2_correlation": float(r2_correlation(m, p))}
    for key, pk in peak_errors(m, p, grf, pct_cycle=np.asarray(pct_cycle, float)).items():
        out[f"{key}_magnitude_abs_error_pct"] = pk["rel_error_pct"]
        out[f"{key}_magnitude_error_pct"] = pk["rel_error_signed_pct"]
        out[f"{key}_timing_abs_error_pct_cycle"] = pk["timing_abs_error_pct_cycle"]
        out[f"{key}_timing_error_pct_cycle"] = pk["timing_error_pct_cycle"]
    return {n: out[n] for n in (names or VALIDATION_METRICS)}
