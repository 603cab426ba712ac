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
(paired), two-sided; with fewer than two subjects per group no test is made.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu, wilcoxon

from ..config import RunConfig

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

    def run_folder(self, config_name: str, runs: str | Path | None = None) -> Path:
        """``<runs>/<config name>``; ``runs`` overrides the cohort file's (relative to the cwd)."""
        return Path(runs or self.runs) / config_name


def load_cohort(path: str | Path) -> Cohort:
    """Read and check a cohort file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"cohort file not found: {path}")
    raw = tomllib.loads(path.read_text())
    allowed = {"name", "groups", "runs", "paired", "simulated", "description", "conditions"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)}")
    groups = {g: tuple(v) for g, v in raw.get("groups", {}).items()}
    if len(groups) < 2 or any(not v for v in groups.values()):
        raise ConfigError(f"{path}: a cohort needs at least two non-empty groups")
    paired = bool(raw.get("paired", False))
    if paired and len({len(v) for v in groups.values()}) != 1:
        raise ConfigError(f"{path}: paired groups must have the same number of subjects")
    simulated = tuple(raw.get("simulated", ()))
    if set(simulated) - set(groups):
        raise ConfigError(f"{path}: simulated names unknown group(s) {sorted(set(simulated) - set(groups))}")
    return Cohort(raw.get("name", path.stem), groups, raw.get("runs", "runs"), paired, simulated,
                  raw.get("description", ""), str(path), tuple(raw.get("conditions", ("unconstrained",))))


def group_stats(values: list[float]) -> dict:
    """Mean and SD of a per-subject statistic over a group."""
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"), "n": int(v.size)}


def compare(a: list[float], b: list[float], paired: bool) -> dict:
    """Between-group test of a statistic: Mann-Whitney U, or Wilcoxon signed-rank for paired cohorts."""
    if min(len(a), len(b)) < 2:
        return {"test": "none (fewer than two subjects in a group)", "p": float("nan")}
    if paired:
        res = wilcoxon(a, b)
        return {"test": "Wilcoxon signed-rank", "statistic": float(res.statistic), "p": float(res.pvalue)}
    res = mannwhitneyu(a, b, alternative="two-sided")
    return {"test": "Mann-Whitney U", "statistic": float(res.statistic), "p": float(res.pvalue)}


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
    names = list(cohort.groups)
    for i, ga in enumerate(names):
        for gb in names[i + 1:]:
            key = f"{ga} vs {gb}"
            out["tests"][key] = {m: compare([out["subjects"][n][m] for n in cohort.groups[ga]],
                                            [out["subjects"][n][m] for n in cohort.groups[gb]], cohort.paired)
                                 for m in METRICS}
    return out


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
        lines.append(f"\n{key}: " + "; ".join(f"{m} p={t['p']:.3g}" for m, t in tests.items()
                                                if m in ("knee_peak1_bw", "knee_peak2_bw", "hip_stance_bw",
                                                         "knee_stance_bw", "ankle_stance_bw")))
        lines.append(f"({next(iter(tests.values()))['test']})")
    return "\n".join(lines)


# --- the cohort workflow: run the missing members, then tables and figures ---------------------


def run_complete(out: Path, cfg: RunConfig) -> bool:
    """Whether ``out`` holds the complete run of ``cfg`` with its configured sample count."""
    from ..pipeline import trial_label
    from ..store import read_manifest

    manifest = read_manifest(out) or {}
    key = f"{trial_label(cfg)}/{cfg.run.condition}"
    return bool(manifest.get("complete", {}).get(key)) and manifest["plans"][key]["samples"] == cfg.run.samples


def run_cohort(cohort, config_dir: Path, out_dir: Path, executor=None, run_missing: bool = False,
               samples: int | None = None, cache: Path | None = None, log=print) -> Path:
    """Tables and figures of a cohort; runs the missing members first when asked."""
    from ..pipeline import run_config, trial_label
    from .bands import load_bands, summarise
    from ..config import load_config
    from ..errors import RunError
    from ..report import build_cohort

    bands, summaries = {}, {}
    for names in cohort.groups.values():
        for name in names:
            cfg = load_config(Path(config_dir) / f"{name}.toml")
            if samples:
                cfg = cfg.with_run(samples=samples)
            folder = cohort.run_folder(name)
            if not run_complete(folder, cfg):
                if not run_missing or executor is None:
                    raise RunError(f"{folder} holds no complete {cfg.run.samples}-sample run of {name}; "
                                   f"run `mcmc-coord run configs/{name}.toml --out {folder}` or pass --run-missing")
                log(f"cohort {cohort.name}: running {name}")
                run_config(cfg, folder, executor, cache=cache, log=log)
            bands[name] = load_bands(folder, trial_label(cfg), cfg.run.condition)
            summaries[name] = summarise(bands[name])
    tables = cohort_tables(cohort, summaries)
    return build_cohort(cohort, bands, summaries, tables, out_dir)
