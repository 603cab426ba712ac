"""Cohort comparisons in the layout of the Monte Carlo paper's Tables 2 and 3.

A cohort file (TOML) names groups of run configurations::

    name = "kainz_td_vs_pa"
    runs = "runs"            # one run folder per configuration: <runs>/<config name>
    paired = false           # true: the groups hold the same subjects (e.g. a simulated change)
    simulated = ["aged"]     # group names that are simulated, stated in every output
    [groups]
    TD = ["kainz2024_TD01", ...]
    PA = ["kainz2024_PA01", ...]

Per subject: the knee band width at the two GRF peaks (with the band's min and max), and the
mean +- SD over stance of the hip, knee and ankle band widths (all solutions and 10-90 band).
Per group: mean +- SD. Between groups: Mann-Whitney U (unpaired) or Wilcoxon signed-rank
(paired), two-sided, each with its rank-biserial effect size (``stats``); with fewer than 5
subjects per group, or differences within numerical noise, no test is made and the verdict says so.

**EMG cohorts** (``conditions = ["unconstrained", "emg_constrained"]``): every member is run in
both conditions with the same weight vectors, and the cohort gets the Monte Carlo paper's Table 1
(knee RAD between the GRF peaks per unit: increase / decrease mean +- SD and counts, a star where
the within-unit Wilcoxon says the EMG-constrained areas are larger, p < 0.05), the radar of the
knee band-width ratio across units (axes = units, not joints: Fig. 1 right) and a Wilcoxon
signed-rank test across units of the mean band width, unconstrained vs EMG-constrained. Where
too few subjects have EMG, a member can stand for its strides: ``[strides] <config> = n`` makes
n consecutive stances of that recording units of their own (``workflows.inputs.stride_configs``). Strides
of one person are repeated measures of that person: the across-unit test then says whether the
constraint narrows the band consistently across that person's strides, not across people; every
output says how many units and how many distinct subjects it rests on. ``compare_groups = false``
skips the between-group tests (groups that are data sources, not populations);
``reserve_threshold`` adds the same numbers without the solutions whose analysed-leg
reserves exceed it: ``"run"`` (each unit's own ``[run] reserve_threshold`` as its feasibility
verdict resolves it, ``report.feasibility.report_threshold``, in N.m) or a number of N.m.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import read_toml
from ..stats import MIN_UNITS, describe, paired_test, significant, unpaired_test

from ..errors import ConfigError

METRICS = {
    "knee_peak1_bw": lambda s: s["table2_knee_peaks"]["peak1"]["bandwidth"],
    "knee_peak2_bw": lambda s: s["table2_knee_peaks"]["peak2"]["bandwidth"],
    **{f"{j}_stance_bw": (lambda s, j=j: s["table3_stance"][j]["mean"]) for j in ("hip", "knee", "ankle")},
    **{f"{j}_stance_bw_10_90": (lambda s, j=j: s["table3_stance"][j]["mean_10_90"]) for j in ("hip", "knee", "ankle")},
    "fig6_max_minus_ref_peak1": lambda s: s["fig6_peak_differences_bw"]["max_minus_ref"][0],
    "fig6_max_minus_ref_peak2": lambda s: s["fig6_peak_differences_bw"]["max_minus_ref"][1],
    "fig6_min_minus_ref_peak1": lambda s: s["fig6_peak_differences_bw"]["min_minus_ref"][0],
    "fig6_min_minus_ref_peak2": lambda s: s["fig6_peak_differences_bw"]["min_minus_ref"][1],
    "fig5_hip_min_knee_pct": lambda s: s["fig5_cross_joint_pct"]["hip"]["min_knee_vs_band_min"],
    "fig5_ankle_min_knee_pct": lambda s: s["fig5_cross_joint_pct"]["ankle"]["min_knee_vs_band_min"],
    "fig5_hip_max_knee_pct": lambda s: s["fig5_cross_joint_pct"]["hip"]["max_knee_vs_band_max"],
    "fig5_ankle_max_knee_pct": lambda s: s["fig5_cross_joint_pct"]["ankle"]["max_knee_vs_band_max"],
}


@dataclass(frozen=True)
class Cohort:
    """Groups of runs to compare (``configs/cohorts/*.toml``): names, groups of members, where their runs are."""
    name: str
    groups: dict[str, tuple[str, ...]]
    runs: str = "runs"
    paired: bool = False
    simulated: tuple[str, ...] = ()
    description: str = ""
    source: str = ""
    conditions: tuple[str, ...] = field(default=("unconstrained",))
    strides: dict[str, int] = field(default_factory=dict)  # member config -> consecutive stances as units
    compare_groups: bool = True
    reserve_threshold: float | str | None = None  # N.m, or "run": each unit's run threshold

    @property
    def emg(self) -> bool:
        return set(self.conditions) >= {"unconstrained", "emg_constrained"}

    def run_folder(self, config_name: str, runs: str | Path | None = None) -> Path:
        """``<runs>/<config name>``; ``runs`` overrides the cohort file's (relative to the cwd)."""
        return Path(runs or self.runs) / config_name


def _groups(table, path: Path) -> dict[str, tuple[str, ...]]:
    """[groups]: each a list of member names, each a safe file name (it names ``<configs>/<member>.toml``
    and the run folder ``<runs>/<member>``), no member in two groups (the groups would share data)."""
    from ..config import safe_name_problem

    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [groups] must be a table of group = [member, ...]")
    groups, seen = {}, {}
    for group, members in table.items():
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            raise ConfigError(f"{path}: groups.{group} must be a list of configuration names, not {members!r}")
        problems = [p for m in members if (p := safe_name_problem(m, f"groups.{group} member"))]
        if problem := safe_name_problem(group, "group name"):
            problems.insert(0, problem)
        if problems:
            raise ConfigError(f"{path}: {problems[0]}")
        for m in members:
            if m in seen:
                where = f"groups {seen[m]} and {group}" if seen[m] != group else f"group {group} twice"
                raise ConfigError(f"{path}: member {m!r} is in {where}; a member belongs to one group once")
            seen[m] = group
        groups[group] = tuple(members)
    return groups


def load_cohort(path: str | Path) -> Cohort:
    """Read and check a cohort file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"cohort file not found: {path}")
    raw = read_toml(path, "cohort file")
    allowed = {"name", "groups", "runs", "paired", "simulated", "description", "conditions", "strides",
               "compare_groups", "reserve_threshold"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)}")
    groups = _groups(raw.get("groups", {}), path)
    conditions = tuple(raw.get("conditions", ("unconstrained",)))
    from ..config import CONDITIONS

    if not conditions or set(conditions) - set(CONDITIONS) or conditions[0] != "unconstrained":
        raise ConfigError(f"{path}: conditions must start with 'unconstrained' and name only {', '.join(CONDITIONS)}")
    emg = "emg_constrained" in conditions
    if len(groups) < (1 if emg else 2) or any(not v for v in groups.values()):
        raise ConfigError(f"{path}: a cohort needs at least two non-empty groups (one for an EMG cohort)")
    strides = dict(raw.get("strides", {}))
    members = {n for v in groups.values() for n in v}
    bad = sorted(k for k, v in strides.items() if k not in members or not isinstance(v, int) or isinstance(v, bool) or v < 2)
    if bad:
        raise ConfigError(f"{path}: [strides] needs member names with a whole number >= 2 of stances: {', '.join(bad)}")
    threshold = raw.get("reserve_threshold")
    if threshold is not None and threshold != "run" and not (
            isinstance(threshold, (int, float)) and not isinstance(threshold, bool) and threshold > 0):
        raise ConfigError(f"{path}: reserve_threshold must be \"run\" (each unit's [run] reserve_threshold) "
                          f"or a positive number of N.m, not {threshold!r}")
    paired = bool(raw.get("paired", False))
    if paired and len({len(v) for v in groups.values()}) != 1:
        raise ConfigError(f"{path}: paired groups must have the same number of subjects")
    simulated = tuple(raw.get("simulated", ()))
    if set(simulated) - set(groups):
        raise ConfigError(f"{path}: simulated names unknown group(s) {sorted(set(simulated) - set(groups))}")
    return Cohort(raw.get("name", path.stem), groups, raw.get("runs", "runs"), paired, simulated,
                  raw.get("description", ""), str(path), conditions, strides,
                  bool(raw.get("compare_groups", True)), threshold if threshold in (None, "run") else float(threshold))


def group_stats(values: list[float]) -> dict:
    """Mean and SD of a per-subject statistic over a group."""
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"), "n": int(v.size)}


def compare(a: list[float], b: list[float], paired: bool, units: str = "subjects") -> dict:
    """Between-group test of a statistic: Mann-Whitney U, or Wilcoxon signed-rank for paired
    cohorts (``stats.unpaired_test`` / ``stats.paired_test``: effect size, refusals, units)."""
    if paired:
        return paired_test(a, b, units=units)
    return unpaired_test(a, b, units=units)


def _units_label(cohort: Cohort) -> str:
    return "units (strides of one person count as units)" if cohort.strides else "subjects"


def cohort_tables(cohort: Cohort, summaries: dict[str, dict]) -> dict:
    """summaries: config name -> ``bands.summarise`` output. Returns rows, group stats and tests."""
    out = {"cohort": cohort.name, "paired": cohort.paired, "simulated_groups": list(cohort.simulated),
           "subjects": {}, "groups": {}, "tests": {}}
    for group, names in cohort.groups.items():
        for n in names:
            s = summaries[n]
            out["subjects"][n] = {"group": group, "trial": s["trial"], "samples": s["samples"],
                                  **{m: float(f(s)) for m, f in METRICS.items()},
                                  "peak1": s["table2_knee_peaks"]["peak1"], "peak2": s["table2_knee_peaks"]["peak2"],
                                  "table3": s["table3_stance"]}
        out["groups"][group] = {m: group_stats([out["subjects"][n][m] for n in names]) for m in METRICS}
    names = list(cohort.groups) if cohort.compare_groups else []
    for i, ga in enumerate(names):
        for gb in names[i + 1:]:
            key = f"{ga} vs {gb}"
            out["tests"][key] = {m: compare([out["subjects"][n][m] for n in cohort.groups[ga]],
                                            [out["subjects"][n][m] for n in cohort.groups[gb]], cohort.paired,
                                            _units_label(cohort))
                                 for m in METRICS}
    return out


def _short(test: dict) -> str:
    """``p=0.031 (r=0.87)``, or why there is no p."""
    if test["verdict"] == "tested":
        return f"p={test['p']:.3g} ({test['effect_size_name'].split()[-1]}={test['effect_size']:.2f})"
    return test["verdict"].split(":")[0]


def _pm(stat: dict) -> str:
    return f"{stat['mean']:.2f}±{stat['sd']:.2f}" if stat["n"] > 1 else f"{stat['mean']:.2f}"


def markdown_tables(tables: dict) -> str:
    """Tables 2 and 3 of the Monte Carlo knee paper as Markdown (for notes and papers)."""
    lines = []
    if tables["simulated_groups"]:
        lines.append(f"**Simulated groups (not measured subjects): {', '.join(tables['simulated_groups'])}.**\n")
    lines.append("Knee band width at the GRF peaks, BW [band min, max] (Table 2 layout)\n")
    lines.append("| subject | group | 1st peak | 2nd peak |\n|---|---|---|---|")
    for n, s in tables["subjects"].items():
        p1, p2 = s["peak1"], s["peak2"]
        lines.append(f"| {n} | {s['group']} | {p1['bandwidth']:.2f} [{p1['min']:.2f},{p1['max']:.2f}] | "
                     f"{p2['bandwidth']:.2f} [{p2['min']:.2f},{p2['max']:.2f}] |")
    for g, st in tables["groups"].items():
        lines.append(f"| Avg {g} | | {_pm(st['knee_peak1_bw'])} | {_pm(st['knee_peak2_bw'])} |")
    lines.append("\nBand width over stance, mean±SD, BW (Table 3 layout)\n")
    lines.append("| subject | group | hip | knee | ankle | hip 10-90 | knee 10-90 | ankle 10-90 |\n|---|---|---|---|---|---|---|---|")
    for n, s in tables["subjects"].items():
        t3 = s["table3"]
        cells = [f"{t3[j]['mean']:.2f}±{t3[j]['sd']:.2f}" for j in ("hip", "knee", "ankle")]
        cells += [f"{t3[j]['mean_10_90']:.2f}±{t3[j]['sd_10_90']:.2f}" for j in ("hip", "knee", "ankle")]
        lines.append(f"| {n} | {s['group']} | " + " | ".join(cells) + " |")
    for g, st in tables["groups"].items():
        cells = [_pm(st[f"{j}_stance_bw"]) for j in ("hip", "knee", "ankle")]
        cells += [_pm(st[f"{j}_stance_bw_10_90"]) for j in ("hip", "knee", "ankle")]
        lines.append(f"| Avg {g} | | " + " | ".join(cells) + " |")
    for key, tests in tables["tests"].items():
        lines.append(f"\n{key}: " + "; ".join(f"{m} {_short(t)}" for m, t in tests.items()
                                                if m in ("knee_peak1_bw", "knee_peak2_bw", "hip_stance_bw",
                                                         "knee_stance_bw", "ankle_stance_bw")))
        first = next(iter(tests.values()))
        lines.append(f"({first['test']}, {first['effect_size_name']}; units: {first['units']}"
                     + ("" if first["verdict"] == "tested" else f"; {first['verdict']}") + ")")
    return "\n".join(lines)


# --- the cohort workflow: run the missing members, then tables and figures ---------------------


def emg_cohort_tables(cohort: Cohort, comparisons: dict[str, dict], summaries: dict[str, dict[str, dict]],
                      subjects: dict[str, str], groups: dict[str, list[str]]) -> dict:
    """Table 1 over the cohort, the knee band-width ratio per unit (the radar), and the
    across-unit Wilcoxon signed-rank tests of the mean band width, unconstrained vs EMG-constrained.

    comparisons: unit -> ``compare_conditions``; summaries: unit -> condition -> ``summarise``."""
    units = [u for g in groups.values() for u in g]
    n_subjects = len({subjects[u] for u in units})
    out = {"units": len(units), "subjects": n_subjects, "unit_subject": {u: subjects[u] for u in units},
           "groups": groups, "table1": {}, "bandwidth_ratio": {}, "bandwidth_ratio_between_peaks": {},
           "across_units": {}}
    for u in units:
        c = comparisons[u]
        rad, w = c["rad_knee_pct"], c["wilcoxon_knee_area"]
        out["table1"][u] = {"increase": rad["increase"], "decrease": rad["decrease"], "mean": rad["mean"],
                            "wilcoxon_p": w["p"], "constrained_larger": w["constrained_larger"],
                            "wilcoxon_effect_size": w.get("effect_size", float("nan")), "wilcoxon_verdict": w.get("verdict"),
                            "star": bool(significant(w) and w["constrained_larger"]), "samples": c["samples"]}
        out["bandwidth_ratio"][u] = c["bandwidth_ratio"]
        out["bandwidth_ratio_between_peaks"][u] = c["bandwidth_ratio_between_peaks"]
        if "reserve_filter" in c:
            out.setdefault("reserve_filter", {})[u] = c["reserve_filter"]
    label = ("strides of one subject" if n_subjects == 1 else "subjects" if n_subjects == len(units)
             else f"units ({n_subjects} subjects; strides of one person count as units)")
    for kind in ("hip", "knee", "ankle"):
        a = [summaries[u]["unconstrained"]["table3_stance"][kind]["mean"] for u in units]
        b = [summaries[u]["emg_constrained"]["table3_stance"][kind]["mean"] for u in units]
        test = compare(a, b, paired=True, units=label)
        test.update({"unconstrained_mean_bw": float(np.mean(a)), "emg_constrained_mean_bw": float(np.mean(b)),
                     "n_units": len(units)})
        out["across_units"][f"{kind}_stance_bw"] = test
    same = n_subjects == 1
    out["scope"] = (f"{len(units)} unit(s) from {n_subjects} subject(s). "
                    + ("All units are strides of one person: the across-unit Wilcoxon tests whether the EMG "
                       "constraint changes the band width consistently across that person's strides; it says "
                       "nothing about a population. " if same else
                       "Strides of one person are repeated measures of that person, not independent subjects: "
                       "the across-unit test mixes within- and between-subject variation and is descriptive. ")
                    + (f"With {len(units)} units the smallest two-sided exact Wilcoxon p is "
                       f"{2.0 / 2 ** len(units):.3g}." if len(units) >= MIN_UNITS else
                       f"No across-unit test with fewer than {MIN_UNITS} units."))
    return out


def emg_markdown(emg: dict) -> str:
    """Table 1 (knee RAD) and the across-unit tests as Markdown."""
    lines = [f"**{emg['scope']}**\n", "Knee RAD between the GRF peaks, EMG-constrained vs unconstrained (Table 1 layout; "
             "% of the unconstrained area; * = within-unit Wilcoxon p < 0.05, EMG-constrained larger; "
             "r = matched-pairs rank-biserial effect size)\n",
             "| unit | subject | increase mean±SD (%) | n | decrease mean±SD (%) | n | knee bw ratio | p | r |",
             "|---|---|---|---|---|---|---|---|---|"]
    for u, t in emg["table1"].items():
        inc, dec = t["increase"], t["decrease"]
        lines.append(f"| {u}{' *' if t['star'] else ''} | {emg['unit_subject'][u]} | {inc['mean']:.1f}±{inc['sd']:.1f} | "
                     f"{inc['n']} | {dec['mean']:.1f}±{dec['sd']:.1f} | {dec['n']} | "
                     f"{emg['bandwidth_ratio'][u]['knee']:.3f} | {t['wilcoxon_p']:.3g} | "
                     f"{t.get('wilcoxon_effect_size', float('nan')):.2f} |")
    lines.append("\nMean band width over stance (BW), unconstrained vs EMG-constrained, across units "
                 "(Wilcoxon signed-rank, two-sided)\n")
    lines.append("| joint | unconstrained | EMG-constrained | units | test |\n|---|---|---|---|---|")
    for k, t in emg["across_units"].items():
        lines.append(f"| {k.split('_')[0]} | {t['unconstrained_mean_bw']:.2f} | {t['emg_constrained_mean_bw']:.2f} | "
                     f"{t['n_units']} | {describe(t)} |")
    if "reserve_filter" in emg:
        lines.append("\nWithout solutions whose analysed-leg reserves exceed the threshold (either condition)\n")
        lines.append("| unit | threshold (N.m) | excluded pairs | knee bw ratio (all) | knee bw ratio (filtered) |\n|---|---|---|---|---|")
        for u, f in emg["reserve_filter"].items():
            ratio = f.get("bandwidth_ratio", {}).get("knee", float("nan"))
            # with (nearly) every pair excluded there is no band to compare: say so instead of "nan"
            shown = f"{ratio:.3f}" if ratio == ratio else "none (too few pairs left)"
            lines.append(f"| {u} | {f['threshold_nm']:g} | {f['excluded_pairs']} | "
                         f"{emg['bandwidth_ratio'][u]['knee']:.3f} | {shown} |")
    return "\n".join(lines)
