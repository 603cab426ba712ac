"""Where the simulation leaves the measurement: gap metrics (Amiri and Bull 2022), phases, band containment.

Metrics of one curve pair over the scored window (the analysed foot's stance): RMSE in % body
weight, R^2 (coefficient of determination of the measured curve), and for each of the two peaks
of the measured curve (``curves.stance_peaks``: maxima around the two vertical-GRF peaks,
clear of the heel-strike transient) the magnitude error in % of the measured peak and the timing
error in % of the gait cycle (the simulated peak is the simulated maximum in the same window).
Across trials, the gap (simulated - measured, on stance normalised to 101 points) is tested
point by point against zero (one-sample t-test, ``stats.pointwise_one_sample_t``:
refused with fewer than 5 trials; Benjamini-Hochberg at 5 %); runs of significant points are the
phases where the gap is real, each with its Cohen's d_z (of the trials' mean gaps over the phase).
"""
from __future__ import annotations

import numpy as np

from ..metrics import peak_errors, validation_metrics
from ..stats import cohens_dz, pointwise_one_sample_t

PHASES = {"loading response": (0, 20), "mid-stance": (20, 50), "terminal stance": (50, 80), "pre-swing": (80, 100)}


def rmse(sim: np.ndarray, meas: np.ndarray) -> float:
    ok = ~np.isnan(meas)
    return float(np.sqrt(np.mean((sim[ok] - meas[ok]) ** 2)))


# --- validation metrics: one place, ``metrics.validation_metrics`` (helper "paper", issue 25) ---
def peaks(sim: np.ndarray, meas: np.ndarray, pct_cycle: np.ndarray, grf: np.ndarray) -> list[dict]:
    """Peak 1 and 2 of the measured and the simulated curve, found alike (``metrics.peak_errors``)."""
    ok = np.nonzero(~np.isnan(meas))[0]
    found = peak_errors(meas[ok], sim[ok], grf[ok], pct_cycle=pct_cycle[ok])
    return [{"peak": key, "measured": pk["measured"], "simulated": pk["predicted"],
             "magnitude_error_pct": pk["rel_error_signed_pct"], "timing_error_pct_cycle": pk["timing_error_pct_cycle"]}
            for key, pk in found.items()]


def gap_metrics(sim: np.ndarray, meas: np.ndarray, bw: float, pct_cycle: np.ndarray, grf: np.ndarray) -> dict:
    """sim, meas in newtons over the scored frames; grf: the analysed foot's vertical GRF (N) on
    the same frames (it places the peak windows). ``validation``: every metric of
    ``metrics.VALIDATION_METRICS`` (``r2`` is its ``r2_determination``)."""
    ok = ~np.isnan(meas)
    valid = validation_metrics(meas[ok], sim[ok], bw, pct_cycle[ok], grf[ok])
    return {"rmse_bw": valid["rmse_pct_bw"] / 100.0, "rmse_pct_bw": valid["rmse_pct_bw"],
            "r2": valid["r2_determination"], "peaks": peaks(sim, meas, pct_cycle, grf), "validation": valid}
# --- end validation metrics ---


def significant_phases(gaps: np.ndarray, alpha: float = 0.05, min_points: int = 3) -> list[dict]:
    """gaps: (trials, 101) on % stance. Runs of at least ``min_points`` contiguous points whose mean
    gap differs from 0 (isolated points are the false discoveries a 5 % rate allows)."""
    test = pointwise_one_sample_t(gaps, units="trials")
    if test["verdict"] != "tested":
        return []
    p = np.nan_to_num(test["p"], nan=1.0)
    order = np.argsort(p)
    ranked = p[order] * p.size / (np.arange(p.size) + 1)
    thresh = np.minimum.accumulate(ranked[::-1])[::-1]
    significant = np.zeros(p.size, dtype=bool)
    significant[order] = thresh <= alpha
    phases, start = [], None
    for i, sig in enumerate(np.append(significant, False)):
        if sig and start is None:
            start = i
        elif not sig and start is not None:
            if i - start >= min_points:
                phases.append({"from_pct": start, "to_pct": i - 1, "mean_gap": float(gaps[:, start:i].mean()),
                               "effect_size_dz": cohens_dz(gaps[:, start:i].mean(axis=1)),
                               "n": test["n"], "units": test["units"]})
            start = None
    return phases


def phase_gaps(sim: np.ndarray, meas: np.ndarray, bw: float, pct_stance: np.ndarray) -> dict[str, dict]:
    """Per phase of stance (``PHASES``) the mean signed gap (simulated - measured) and the RMSE,
    in body weights: where the gap lies (for each measured kind: the knee's total and, with GC5's
    data, its medial and lateral compartments)."""
    ok = ~np.isnan(meas)
    out = {}
    for phase, (a, b) in PHASES.items():
        sel = ok & (pct_stance >= a) & (pct_stance <= b)
        if sel.any():
            d = (sim[sel] - meas[sel]) / bw
            out[phase] = {"mean_gap_bw": float(d.mean()), "rmse_bw": float(np.sqrt(np.mean(d ** 2)))}
    return out


def band_containment(meas: np.ndarray, lo: np.ndarray, hi: np.ndarray, pct_stance: np.ndarray) -> dict:
    """Fraction of frames whose measurement lies inside the Monte Carlo band, overall and per phase.

    Inside: a different coordination of the same model can explain it. Outside: the model itself
    has to change."""
    ok = ~np.isnan(meas)
    inside = (meas >= lo) & (meas <= hi)
    out = {"all": float(inside[ok].mean()) if ok.any() else float("nan")}
    for phase, (a, b) in PHASES.items():
        sel = ok & (pct_stance >= a) & (pct_stance <= b)
        out[phase] = float(inside[sel].mean()) if sel.any() else float("nan")
    return out
