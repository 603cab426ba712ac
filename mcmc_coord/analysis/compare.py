"""Unconstrained vs EMG-constrained solutions of the same weight vectors (the Monte Carlo knee paper, Table 1, Fig. 1).

Band width ratio (constrained / unconstrained mean band width, over stance and between the two
GRF peaks), relative area difference (RAD) per weight vector between the peaks, and the Wilcoxon
signed-rank test on the paired areas (``stats.paired_test``: with its rank-biserial effect size,
refused below 5 pairs). The comparison window is between the peaks, as the seed
does, because EMG artefacts at the start of stance would otherwise dominate.
"""
from __future__ import annotations

import numpy as np

from .bands import Bands, area, bandwidth, relative_area_difference
from ..stats import paired_test


def compare_conditions(unconstrained: Bands, constrained: Bands, reserve_threshold: float | None = None) -> dict:
    """Unconstrained vs EMG-constrained bands of the same weight vectors: band width ratios, RAD between the GRF peaks, Wilcoxon signed-rank.

    ``reserve_threshold`` (N.m): also report the ratios without the weight vectors whose
    analysed-leg reserves exceed it in either condition (``reserve_filter``; pairs stay paired).
    Conditions run with different sample counts are compared on the weight vectors both solved
    (a trial's conditions share them sample by sample); the output says how many each holds."""
    held = {"unconstrained": int(unconstrained.samples.size), "emg_constrained": int(constrained.samples.size)}
    unconstrained, constrained = paired_bands(unconstrained, constrained)
    out = _compare(unconstrained, constrained)
    if len(set(held.values())) > 1:
        out["samples_held"] = held
    if reserve_threshold is not None:
        from .bands import reserve_flags

        flagged = reserve_flags(unconstrained, reserve_threshold)["samples"] | \
            reserve_flags(constrained, reserve_threshold)["samples"]
        keep = ~flagged
        keep[unconstrained.reference] = True
        filt = {"threshold_nm": float(reserve_threshold), "excluded_pairs": int((~keep).sum()),
                "flagged_unconstrained": int(reserve_flags(unconstrained, reserve_threshold)["samples"].sum()),
                "flagged_emg_constrained": int(reserve_flags(constrained, reserve_threshold)["samples"].sum()),
                "reference_flagged": bool(flagged[unconstrained.reference])}
        # frames: the stance points where no solution of either condition exceeds the threshold
        clean = ~((unconstrained.reserve > reserve_threshold).any(axis=0) | (constrained.reserve > reserve_threshold).any(axis=0))
        filt["clean_points"] = int(clean.sum())
        filt["bandwidth_ratio_clean_points"] = {
            k: float(bandwidth(constrained.curves[k][:, clean]).mean() / bandwidth(unconstrained.curves[k][:, clean]).mean())
            if clean.any() else float("nan") for k in unconstrained.curves}
        if keep.sum() >= 3:
            sub = _compare(_subset(unconstrained, keep), _subset(constrained, keep))
            filt.update({k: sub[k] for k in ("samples", "bandwidth_ratio", "bandwidth_ratio_between_peaks",
                                             "rad_knee_pct", "wilcoxon_knee_area")})
        out["reserve_filter"] = filt
    return out


def _subset(b: Bands, keep: np.ndarray) -> Bands:
    import dataclasses

    return dataclasses.replace(b, samples=b.samples[keep], curves={k: v[keep] for k, v in b.curves.items()},
                               weights=b.weights[keep], muscle_impulse={k: v[keep] for k, v in b.muscle_impulse.items()},
                               reserve=None if b.reserve is None else b.reserve[keep])


def paired_bands(unconstrained: Bands, constrained: Bands) -> tuple[Bands, Bands]:
    """The two conditions' solutions of the weight vectors both hold, in sample order."""
    if np.array_equal(unconstrained.samples, constrained.samples):
        return unconstrained, constrained
    common = np.intersect1d(unconstrained.samples, constrained.samples)
    u = _subset(unconstrained, np.isin(unconstrained.samples, common))
    c = _subset(constrained, np.isin(constrained.samples, common))
    if common.size < 2 or not np.array_equal(u.weights, c.weights):
        raise ValueError("the two conditions hold different samples; run both with the same seed and sampler")
    return u, c


def _compare(unconstrained: Bands, constrained: Bands) -> dict:
    if not np.array_equal(unconstrained.samples, constrained.samples):
        raise ValueError("the two conditions hold different samples; run both with the same seed and sampler")
    i1, i2 = unconstrained.peaks
    out = {"trial": unconstrained.trial, "samples": int(unconstrained.samples.size), "peaks_pct": [i1, i2],
           "bandwidth_ratio": {}, "bandwidth_ratio_between_peaks": {}}
    for kind in unconstrained.curves:
        u, c = unconstrained.curves[kind], constrained.curves[kind]
        out["bandwidth_ratio"][kind] = float(bandwidth(c).mean() / bandwidth(u).mean())
        out["bandwidth_ratio_between_peaks"][kind] = float(bandwidth(c[:, i1:i2 + 1]).mean()
                                                           / bandwidth(u[:, i1:i2 + 1]).mean())
    rad = relative_area_difference(unconstrained.curves["knee"], constrained.curves["knee"], (i1, i2))
    inc, dec = rad[rad > 0], -rad[rad < 0]
    out["rad_knee_pct"] = {
        "increase": {"mean": float(inc.mean()) if inc.size else 0.0, "sd": float(inc.std(ddof=1)) if inc.size > 1 else 0.0,
                     "n": int(inc.size)},
        "decrease": {"mean": float(dec.mean()) if dec.size else 0.0, "sd": float(dec.std(ddof=1)) if dec.size > 1 else 0.0,
                     "n": int(dec.size)},
        "mean": float(rad.mean())}
    a_u = area(unconstrained.curves["knee"], between=(i1, i2))
    a_c = area(constrained.curves["knee"], between=(i1, i2))
    # the units are the run's weight vectors, each solved in both conditions (stats' rules)
    test = paired_test(a_c, a_u, units="weight vectors (paired solutions of one trial)")
    out["wilcoxon_knee_area"] = {**test, "median_difference": float(np.median(a_c - a_u)),
                                 "median_difference_unit": "BW x % stance (area between the GRF peaks)",
                                 "constrained_larger": bool(np.median(a_c - a_u) > 0)}
    return out
