"""The Monte Carlo knee seed's Table 1 for one subject, with the numbers that explain its direction.

The seed's Table 1 gives, per subject, the relative area difference (RAD) of the knee contact
force between each weight vector's EMG-constrained and unconstrained solution, between the two
vertical-GRF peaks: the mean (SD) and count of the increases and of the decreases, and a
Wilcoxon signed-rank test of the paired areas. Those numbers are ``compare.compare_conditions``'
(one computation, tested by ``stats``' rules: effect size beside p, refused below 5
pairs); ``table1`` adds the unit of the test, the median RAD and the knee muscles' impulses that
move the area, so that a direction unlike the seed's is explained with numbers.
"""
from __future__ import annotations

import numpy as np

from .bands import KNEE_MUSCLES, Bands, relative_area_difference
from .compare import compare_conditions, paired_bands


def table1(unconstrained: Bands, constrained: Bands) -> dict:
    """Table 1 of the seed on one subject's two conditions (rows: the same weight vectors)."""
    out = compare_conditions(unconstrained, constrained)
    unconstrained, constrained = paired_bands(unconstrained, constrained)
    i1, i2 = unconstrained.peaks
    rad = relative_area_difference(unconstrained.curves["knee"], constrained.curves["knee"], (i1, i2))
    out["rad_knee_pct"]["median"] = float(np.median(rad))
    out.update(window_pct=[int(i1), int(i2)],
               window="between the two vertical-GRF peaks of the analysed foot (the seed's window)",
               unit=f"{rad.size} weight vectors of one subject (paired by weight vector); not subjects",
               seed_direction="larger EMG-constrained knee loads in 18 of 20 subjects")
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
    """One line per row of the seed's Table 1, and the test (``stats.describe``: p with its effect size)."""
    from ..stats import describe

    r = t["rad_knee_pct"]
    return (f"RAD between the GRF peaks: increase {r['increase']['mean']:.1f} ({r['increase']['sd']:.1f}) % in "
            f"{r['increase']['n']}, decrease {r['decrease']['mean']:.1f} ({r['decrease']['sd']:.1f}) % in "
            f"{r['decrease']['n']} of {r['increase']['n'] + r['decrease']['n']} weight vectors; "
            f"{describe(t['wilcoxon_knee_area'])}; median RAD {r['median']:+.1f} %")
