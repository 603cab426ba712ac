"""The Monte Carlo knee seed's Table 1 for one subject: RAD increases and decreases, Wilcoxon, effect size.

The seed's Table 1 gives, per subject, the relative area difference (RAD) of the knee contact
force between each weight vector's EMG-constrained and unconstrained solution, between the two
vertical-GRF peaks: the mean (SD) and count of the increases and of the decreases, and a
Wilcoxon signed-rank test of the paired areas. ``table1`` computes that on two bands of the same
weight vectors and adds what the seed leaves out: an effect size beside p (matched-pairs
rank-biserial correlation, the Wilcoxon test's own effect size, and the median paired
difference), the unit of the test (weight vectors of one subject, not subjects), and the muscle
impulses that move the knee area, so that a direction unlike the seed's is explained with numbers.
"""
from __future__ import annotations

import numpy as np
from scipy import stats

from .bands import KNEE_MUSCLES, Bands, area, bandwidth, relative_area_difference


def rank_biserial(differences: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation (R+ - R-) / (R+ + R-) over the non-zero
    differences (Kerby 2014): +1 all increase, -1 all decrease, 0 balanced."""
    d = np.asarray(differences, float)
    d = d[d != 0]
    if not d.size:
        return 0.0
    ranks = stats.rankdata(np.abs(d))
    plus, minus = ranks[d > 0].sum(), ranks[d < 0].sum()
    return float((plus - minus) / (plus + minus))


def _summary(x: np.ndarray) -> dict:
    return {"n": int(x.size), "mean": float(x.mean()) if x.size else 0.0,
            "sd": float(x.std(ddof=1)) if x.size > 1 else 0.0}


def table1(unconstrained: Bands, constrained: Bands) -> dict:
    """Table 1 of the seed on one subject's two conditions (rows: the same weight vectors)."""
    if not np.array_equal(unconstrained.samples, constrained.samples):
        raise ValueError("the two conditions hold different samples; run both with the same seed and sampler")
    i1, i2 = unconstrained.peaks
    ku, kc = unconstrained.curves["knee"], constrained.curves["knee"]
    rad = relative_area_difference(ku, kc, (i1, i2))
    a_u, a_c = area(ku, between=(i1, i2)), area(kc, between=(i1, i2))
    d = a_c - a_u
    test = stats.wilcoxon(a_c, a_u)
    out = {
        "trial": unconstrained.trial, "window_pct": [int(i1), int(i2)],
        "window": "between the two vertical-GRF peaks of the analysed foot (the seed's window)",
        "unit": f"{d.size} weight vectors of one subject (paired by weight vector); not subjects",
        "rad_knee_pct": {"increase": _summary(rad[rad > 0]), "decrease": _summary(-rad[rad < 0]),
                         "mean": float(rad.mean()), "median": float(np.median(rad))},
        "wilcoxon_knee_area": {"statistic": float(test.statistic), "p": float(test.pvalue),
                               "rank_biserial": rank_biserial(d),
                               "median_difference_bw_pct": float(np.median(d)),
                               "median_relative_difference_pct": float(np.median(rad)),
                               "constrained_larger": bool(np.median(d) > 0)},
        "bandwidth_ratio": {k: float(bandwidth(constrained.curves[k]).mean() / bandwidth(unconstrained.curves[k]).mean())
                            for k in unconstrained.curves},
        "bandwidth_ratio_between_peaks": {
            k: float(bandwidth(constrained.curves[k][:, i1:i2 + 1]).mean()
                     / bandwidth(unconstrained.curves[k][:, i1:i2 + 1]).mean()) for k in unconstrained.curves},
        "seed_direction": "larger EMG-constrained knee loads in 18 of 20 subjects",
    }
    # why the knee area moves: the knee muscles' mean stance impulse, constrained vs unconstrained
    why = {}
    for name in sorted(unconstrained.muscle_impulse):
        if not any(name.startswith(k) for k in KNEE_MUSCLES):
            continue
        iu, ic = unconstrained.muscle_impulse[name], constrained.muscle_impulse.get(name)
        if ic is None or not np.mean(iu) > 0:
            continue
        why[name] = {"unconstrained_mean": float(np.mean(iu)), "constrained_mean": float(np.mean(ic)),
                     "change_pct": float((np.mean(ic) - np.mean(iu)) / np.mean(iu) * 100.0)}
    out["knee_muscle_impulse_n_pct_stance"] = why
    return out


def table1_text(t: dict) -> str:
    """One line per row of the seed's Table 1, and the test."""
    r, w = t["rad_knee_pct"], t["wilcoxon_knee_area"]
    return (f"RAD between the GRF peaks: increase {r['increase']['mean']:.1f} ({r['increase']['sd']:.1f}) % in "
            f"{r['increase']['n']}, decrease {r['decrease']['mean']:.1f} ({r['decrease']['sd']:.1f}) % in "
            f"{r['decrease']['n']} of {r['increase']['n'] + r['decrease']['n']} weight vectors; Wilcoxon signed-rank "
            f"p = {w['p']:.3g}, rank-biserial r = {w['rank_biserial']:+.2f}, median RAD {w['median_relative_difference_pct']:+.1f} %")
