"""One-way repeated-measures ANOVA with Bonferroni-corrected paired post-hoc tests (scipy only).

As the EMG-informed HJCF paper's statistics (one-way RM-ANOVA across calibrations or modes, p < 0.05,
then Bonferroni): ``data`` is (n units, k conditions), one row per repeated-measures unit
(a subject, or, where one subject is all there is, a stride: then the test speaks for that
subject's strides only, not for a population). No sphericity correction is applied (with k = 2
the test equals the paired t-test, F = t^2).
"""
from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy import stats


def rm_anova(data, conditions=None) -> dict:
    """F, degrees of freedom and p of the condition effect, and the sums of squares."""
    y = np.asarray(data, float)
    n, k = y.shape
    if n < 2 or k < 2:
        return {"test": "none (needs >= 2 units and >= 2 conditions)", "n": n, "k": k, "p": float("nan")}
    grand = y.mean()
    ss_cond = n * ((y.mean(axis=0) - grand) ** 2).sum()
    ss_subj = k * ((y.mean(axis=1) - grand) ** 2).sum()
    ss_total = ((y - grand) ** 2).sum()
    ss_err = ss_total - ss_cond - ss_subj
    df1, df2 = k - 1, (k - 1) * (n - 1)
    ms_err = ss_err / df2
    F = (ss_cond / df1) / ms_err if ms_err > 0 else float("inf")
    p = float(stats.f.sf(F, df1, df2)) if np.isfinite(F) else 0.0
    return {"test": "one-way repeated-measures ANOVA", "F": float(F), "df": [df1, df2], "p": p, "n": n, "k": k,
            "conditions": list(conditions) if conditions is not None else list(range(k)),
            "ss": {"conditions": float(ss_cond), "units": float(ss_subj), "error": float(ss_err)}}


def bonferroni_posthoc(data, conditions=None) -> list[dict]:
    """Paired t-tests between every two conditions, p multiplied by the number of pairs (capped at 1)."""
    y = np.asarray(data, float)
    names = list(conditions) if conditions is not None else list(range(y.shape[1]))
    pairs = list(combinations(range(y.shape[1]), 2))
    out = []
    for a, b in pairs:
        res = stats.ttest_rel(y[:, a], y[:, b])
        p = float(res.pvalue) if np.isfinite(res.pvalue) else float("nan")
        out.append({"a": names[a], "b": names[b], "mean_difference": float((y[:, a] - y[:, b]).mean()),
                    "t": float(res.statistic), "p": p, "p_bonferroni": min(1.0, p * len(pairs))})
    return out


def rm_anova_with_posthoc(data, conditions=None, alpha: float = 0.05) -> dict:
    """The ANOVA, and the post-hoc tests when it is significant (as the paper did)."""
    out = rm_anova(data, conditions)
    if out.get("p", float("nan")) < alpha:
        out["posthoc_bonferroni"] = bonferroni_posthoc(data, conditions)
    return out
