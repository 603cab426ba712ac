"""Statistics that cannot mislead: every hypothesis test of the package goes through here.

Four rules, the same for every test (issue 20):

- **Enough units.** A test needs at least ``MIN_UNITS`` (5) independent units (subjects,
  strides, weight vectors, trials). With fewer it is *refused*: no p-value, no effect size, and
  the verdict says why. (With 4 pairs the smallest two-sided exact Wilcoxon p is 0.125; a paired
  t-test or an RM-ANOVA over 2 strides has 1 error degree of freedom, and one wide and one
  narrow stride decide it.)
- **Above the noise.** A test whose differences all lie within the numerical noise floor
  (``noise_floor``: ``NOISE_REL`` = 1e-6 of the largest magnitude in the data, unless the
  caller knows better) is *flagged* and not tested: no p-value. A hip-moment R^2 of 0.99999995
  vs 0.99999999 is solver tolerance, not an effect, however consistent it is across strides.
- **An effect size beside every p.** Wilcoxon signed-rank: matched-pairs rank-biserial
  correlation r = (T+ - T-) / (T+ + T-) (Kerby 2014); Mann-Whitney U: rank-biserial
  r = 2 U_a / (n_a n_b) - 1; paired / one-sample t: Cohen's d_z = mean / SD of the differences;
  one-way RM-ANOVA: partial eta^2 = SS_conditions / (SS_conditions + SS_error).
- **Units named.** Every result carries ``units`` (e.g. ``"strides of one subject"``): strides
  of one person are repeated measures of that person, never "subjects".

A result is a plain JSON-able dict: ``test``, ``units``, ``n``, ``verdict`` (``"tested"``,
``"refused: ..."`` or ``"flagged: ..."``), ``statistic``, ``p``, ``effect_size``,
``effect_size_name``, ``difference`` (in the data's unit) and ``difference_name``,
``noise_floor``. Only ``significant`` decides a star, and only for a tested result.

The one-way repeated-measures ANOVA follows the EMG-informed HJCF paper (across calibrations or
modes, p < 0.05, then Bonferroni-corrected paired t-tests); ``data`` is (n units, k conditions).
No sphericity correction is applied (with k = 2 the test equals the paired t-test, F = t^2).
"""
from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy import stats

#: fewest independent units a test is made on
MIN_UNITS = 5
#: default numerical noise floor, relative to the largest magnitude in the data: results are
#: stored as float32 (relative resolution 6e-8) from a solver converged to 1e-9 (scaled KKT
#: residual); differences below 1e-6 of the quantity are not resolved by the pipeline
NOISE_REL = 1e-6
ALPHA = 0.05
NAN = float("nan")


def noise_floor(values, rel: float = NOISE_REL, absolute: float = 0.0) -> float:
    """Largest difference that is numerical noise: ``rel`` x the largest finite |value|, at least ``absolute``."""
    v = np.abs(np.asarray(values, float)).ravel()
    v = v[np.isfinite(v)]
    return max(float(absolute), rel * (float(v.max()) if v.size else 0.0))


def _screen(n: int, units: str, differences: np.ndarray, floor: float, min_units: int) -> str:
    """``"tested"``, or why the test is not made."""
    if n < min_units:
        return f"refused: {n} {units}; a test needs at least {min_units} independent units"
    d = np.asarray(differences, float)
    d = d[np.isfinite(d)]
    if d.size == 0 or np.all(np.abs(d) <= floor):
        return f"flagged: every difference is within the numerical noise floor ({floor:.2g}); not tested"
    return "tested"


def _result(test: str, units: str, n: int, verdict: str, effect_size_name: str, difference: float,
            difference_name: str, floor: float, **extra) -> dict:
    return {"test": test, "units": units, "n": int(n), "verdict": verdict, "statistic": NAN, "p": NAN,
            "effect_size": NAN, "effect_size_name": effect_size_name, "difference": float(difference),
            "difference_name": difference_name, "noise_floor": float(floor), **extra}


def significant(result: dict, alpha: float = ALPHA) -> bool:
    """Whether a result may be starred: it was tested and its p is below ``alpha``."""
    return result.get("verdict") == "tested" and bool(result.get("p", NAN) < alpha)


def describe(result: dict) -> str:
    """One line for reports: ``p = 0.031, rank-biserial r = 0.87 (Wilcoxon signed-rank, 6 strides of one subject)``,
    or the verdict of a test that was not made."""
    if result.get("verdict") != "tested":
        return f"{result.get('test', 'test')}: {result.get('verdict', 'not tested')}"
    return (f"p = {result['p']:.3g}, {result['effect_size_name']} = {result['effect_size']:.3g} "
            f"({result['test']}, {result['n']} {result['units']})")


# --- effect sizes (exact, by hand-checkable formulas) -------------------------------------------


def rank_biserial_paired(differences) -> float:
    """Matched-pairs rank-biserial correlation (T+ - T-) / (T+ + T-) of paired differences (zeros
    dropped, as the Wilcoxon test's default); +1: every pair favours the first sample."""
    d = np.asarray(differences, float)
    d = d[d != 0]
    if d.size == 0:
        return 0.0
    ranks = stats.rankdata(np.abs(d))
    plus, minus = ranks[d > 0].sum(), ranks[d < 0].sum()
    return float((plus - minus) / (plus + minus))


def rank_biserial_unpaired(a, b) -> float:
    """Rank-biserial correlation 2 U_a / (n_a n_b) - 1 (U_a: pairs where a > b, ties half);
    +1: every value of ``a`` exceeds every value of ``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    u = (a[:, None] > b[None]).sum() + 0.5 * (a[:, None] == b[None]).sum()
    return float(2.0 * u / (a.size * b.size) - 1.0)


def cohens_dz(differences) -> float:
    """Cohen's d_z: mean / SD (ddof 1) of the differences (of paired samples, or of one sample from 0)."""
    d = np.asarray(differences, float)
    sd = d.std(ddof=1)
    if sd > 0:
        return float(d.mean() / sd)
    return float(np.copysign(np.inf, d.mean())) if d.mean() else 0.0  # identical non-zero differences


# --- the tests ----------------------------------------------------------------------------------


def paired_test(a, b, *, units: str, method: str = "wilcoxon", noise: float | None = None,
                min_units: int = MIN_UNITS) -> dict:
    """Two-sided paired test of ``a`` vs ``b`` (same units, same order): ``"wilcoxon"`` (signed
    rank; effect: rank-biserial r) or ``"t"`` (paired t; effect: Cohen's d_z). ``difference``:
    median (Wilcoxon) or mean (t) of ``a - b``. Non-finite pairs are dropped."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    d = a - b
    floor = noise_floor(np.concatenate([a, b])) if noise is None else float(noise)
    verdict = _screen(d.size, units, d, floor, min_units)
    if method == "wilcoxon":
        out = _result("Wilcoxon signed-rank", units, d.size, verdict, "rank-biserial r",
                      np.median(d) if d.size else NAN, "median of the paired differences (a - b)", floor)
        if verdict == "tested":
            res = stats.wilcoxon(a, b)
            out.update(statistic=float(res.statistic), p=float(res.pvalue), effect_size=rank_biserial_paired(d))
    elif method == "t":
        out = _result("paired t-test", units, d.size, verdict, "Cohen's d_z",
                      d.mean() if d.size else NAN, "mean of the paired differences (a - b)", floor)
        if verdict == "tested":
            res = stats.ttest_rel(a, b)
            out.update(statistic=float(res.statistic), p=float(res.pvalue), effect_size=cohens_dz(d))
    else:
        raise ValueError(f"unknown paired test {method!r} (known: wilcoxon, t)")
    return out


def unpaired_test(a, b, *, units: str, noise: float | None = None, min_units: int = MIN_UNITS) -> dict:
    """Two-sided Mann-Whitney U of two independent groups (effect: rank-biserial r); refused when
    either group has fewer than ``min_units``. ``difference``: median(a) - median(b)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    floor = noise_floor(np.concatenate([a, b])) if noise is None else float(noise)
    verdict = _screen(min(a.size, b.size), f"{units} in the smaller group", (a[:, None] - b[None]).ravel(), floor,
                      min_units)
    out = _result("Mann-Whitney U", units, a.size + b.size, verdict, "rank-biserial r",
                  np.median(a) - np.median(b) if a.size and b.size else NAN, "median(a) - median(b)", floor,
                  n_per_group=[int(a.size), int(b.size)])
    if verdict == "tested":
        res = stats.mannwhitneyu(a, b, alternative="two-sided")
        out.update(statistic=float(res.statistic), p=float(res.pvalue), effect_size=rank_biserial_unpaired(a, b))
    return out


def rm_anova(data, conditions=None, *, units: str, noise: float | None = None, min_units: int = MIN_UNITS) -> dict:
    """One-way repeated-measures ANOVA over (n units, k conditions): F, degrees of freedom, p,
    partial eta^2 and the sums of squares. ``difference``: largest difference of two condition
    means. Refused below ``min_units`` units or with fewer than 2 conditions; flagged when every
    within-unit deviation is below the noise floor."""
    y = np.asarray(data, float)
    n, k = y.shape
    names = list(conditions) if conditions is not None else list(range(k))
    floor = noise_floor(y) if noise is None else float(noise)
    means = y.mean(axis=0) if n else np.full(k, NAN)
    verdict = "refused: fewer than 2 conditions" if k < 2 else _screen(
        n, units, (y - y.mean(axis=1, keepdims=True)).ravel(), floor, min_units)
    out = _result("one-way repeated-measures ANOVA", units, n, verdict, "partial eta^2",
                  float(means.max() - means.min()) if k >= 2 and n else NAN,
                  "largest difference of two condition means", floor, k=k, conditions=names,
                  condition_means=[float(m) for m in means])
    if verdict != "tested":
        return out
    grand = y.mean()
    ss_cond = n * ((means - grand) ** 2).sum()
    ss_subj = k * ((y.mean(axis=1) - grand) ** 2).sum()
    ss_err = max(((y - grand) ** 2).sum() - ss_cond - ss_subj, 0.0)
    df1, df2 = k - 1, (k - 1) * (n - 1)
    ms_err = ss_err / df2
    F = (ss_cond / df1) / ms_err if ms_err > 0 else float("inf")
    out.update(statistic=float(F), F=float(F), df=[df1, df2], p=float(stats.f.sf(F, df1, df2)) if np.isfinite(F) else 0.0,
               effect_size=float(ss_cond / (ss_cond + ss_err)) if ss_cond + ss_err > 0 else 0.0,
               ss={"conditions": float(ss_cond), "units": float(ss_subj), "error": float(ss_err)})
    return out


def bonferroni_posthoc(data, conditions=None, *, units: str, noise: float | None = None,
                       min_units: int = MIN_UNITS) -> list[dict]:
    """Paired t-tests (``paired_test``) between every two conditions, p multiplied by the number
    of pairs (capped at 1) in ``p_bonferroni``."""
    y = np.asarray(data, float)
    names = list(conditions) if conditions is not None else list(range(y.shape[1]))
    floor = noise_floor(y) if noise is None else float(noise)
    pairs = list(combinations(range(y.shape[1]), 2))
    out = []
    for a, b in pairs:
        res = paired_test(y[:, a], y[:, b], units=units, method="t", noise=floor, min_units=min_units)
        res.update(a=names[a], b=names[b], p_bonferroni=min(1.0, res["p"] * len(pairs)) if res["verdict"] == "tested" else NAN)
        out.append(res)
    return out


def rm_anova_with_posthoc(data, conditions=None, *, units: str, alpha: float = ALPHA, noise: float | None = None,
                          min_units: int = MIN_UNITS) -> dict:
    """The ANOVA, and the post-hoc tests when it is significant (as the paper did)."""
    out = rm_anova(data, conditions, units=units, noise=noise, min_units=min_units)
    if significant(out, alpha):
        out["posthoc_bonferroni"] = bonferroni_posthoc(data, conditions, units=units, noise=out["noise_floor"],
                                                       min_units=min_units)
    return out


def pointwise_one_sample_t(x, *, units: str, noise: float | None = None, min_units: int = MIN_UNITS) -> dict:
    """One-sample t-tests against 0 of (n units, P points), point by point: ``p`` (P,) and
    Cohen's d_z ``effect_size`` (P,). Refused (every p NaN) below ``min_units`` units; points
    whose every value is within the noise floor are flagged (p NaN) and listed in ``flagged``."""
    x = np.asarray(x, float)
    n, P = x.shape
    floor = noise_floor(x) if noise is None else float(noise)
    verdict = _screen(n, units, x.ravel(), floor, min_units)
    out = {"test": "one-sample t-test per point", "units": units, "n": int(n), "verdict": verdict,
           "effect_size_name": "Cohen's d_z", "noise_floor": floor, "p": np.full(P, NAN),
           "effect_size": np.full(P, NAN), "flagged": np.zeros(P, bool)}
    if verdict != "tested":
        return out
    quiet = np.all(np.abs(x) <= floor, axis=0)
    res = stats.ttest_1samp(x[:, ~quiet], 0.0, axis=0)
    sd = x[:, ~quiet].std(axis=0, ddof=1)
    out["p"][~quiet] = res.pvalue
    out["effect_size"][~quiet] = np.where(sd > 0, x[:, ~quiet].mean(axis=0) / np.where(sd > 0, sd, 1.0), NAN)
    out["flagged"] = quiet
    return out
