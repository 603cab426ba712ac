"""``mcmc-coord report RUN``: one self-contained HTML page (figures embedded as PNG), and every
figure of it as SVG and PDF under ``RUN/figures/`` (listed in the report's JSON under ``figures``)."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .. import figures
from ..analysis.bands import load_bands, reserve_dependence, run_trials, summarise
from ..analysis.compare import compare_conditions
from ..stats import describe
from .html import STYLE, FigureFiles, figure_html, html_table, json_default
from ..store import RunLayout, check_run, plan_key, read_manifest, read_sampler_file, split_plan_key, write_text_atomic


def trial_section(run: Path, trial: str, conditions: list[str], files: FigureFiles | None = None,
                  reserve_setting="auto") -> tuple[str, dict]:
    """HTML of one trial's conditions (bands, tables, strategies, diagnostics) and its numbers.
    ``reserve_setting``: the run's ``[run] reserve_threshold`` (``feasibility``)."""
    from .feasibility import feasibility_section, report_threshold, threshold_nm

    parts, summaries, loaded = [], {}, {}
    if "unconstrained" in conditions and not _tempered(run, trial, "unconstrained"):
        loaded["unconstrained"] = load_bands(run, trial, "unconstrained")  # the threshold derives from it
    reserve_nm = None
    for condition in conditions:
        edges_html, edges, tempered = sampler_section(run, trial, condition, files)
        if tempered:  # a tempered run's solutions are no uniform sample: edges only, never band tables
            parts.append(edges_html)
            summaries[condition] = edges
            continue
        b = loaded[condition] = loaded.get(condition) or load_bands(run, trial, condition)
        if reserve_nm is None:
            reserve_nm = threshold_nm(report_threshold(reserve_setting, loaded, run, trial), loaded, run, trial)
        s = summarise(b)
        summaries[condition] = {**s, "edges": edges}
        t2, t3 = s["table2_knee_peaks"], s["table3_stance"]
        parts.append(f"<h3>{html.escape(trial)} / {html.escape(condition)}: {s['samples']} solutions</h3>")
        parts.append(figure_html(figures.band_figure(b), files, f"{trial}_{condition}_bands"))
        parts.append("<p>Knee band at the two peaks of the vertical GRF (BW; Table 2 of the Monte Carlo paper):</p>")
        parts.append(html_table(["GRF peak", "band width (BW)", "min (BW)", "max (BW)", "10-90 width (BW)"],
                            [[k, v["bandwidth"], v["min"], v["max"], v["bandwidth_10_90"]] for k, v in t2.items()]))
        parts.append("<p>Band width over stance, mean &plusmn; SD (BW; Table 3):</p>")
        parts.append(html_table(["joint", "all solutions (BW)", "10-90 percentile (BW)"],
                            [[k, f"{v['mean']:.2f} ± {v['sd']:.2f}", f"{v['mean_10_90']:.2f} ± {v['sd_10_90']:.2f}"]
                             for k, v in t3.items()]))
        f6, f5 = s["fig6_peak_differences_bw"], s["fig5_cross_joint_pct"]
        parts.append(html_table(["extreme knee strategy", "peak 1 - ref (BW)", "peak 2 - ref (BW)",
                             "hip AUC vs band extreme (%)", "ankle AUC vs band extreme (%)"],
                            [["min knee impulse", *f6["min_minus_ref"], f5["hip"]["min_knee_vs_band_min"],
                              f5["ankle"]["min_knee_vs_band_min"]],
                             ["max knee impulse", *f6["max_minus_ref"], f5["hip"]["max_knee_vs_band_max"],
                              f5["ankle"]["max_knee_vs_band_max"]]]))
        if b.reserve is not None:
            dep = reserve_dependence(b, reserve_nm)
            s["reserve_dependence"] = dep
            parts.append(f"<p>Reserves inside the band: {dep['flagged_samples']} of {dep['samples']} solutions "
                         f"({dep['flagged_fraction'] * 100:.1f} %) need more than {reserve_nm:.2f} N.m of reserve at "
                         f"some stance point of the analysed leg (max {dep['max_reserve_nm']:.2f} N.m"
                         f"{'; the reference is one of them' if dep['reference_flagged'] else ''}). Mean band width "
                         "with and without them (BW):</p>")
            parts.append(html_table(["joint", "all (BW)", "without flagged (BW)", "share from flagged (%)"],
                                [[k, v["all"], v["without_flagged"], v["share_from_flagged_pct"]]
                                 for k, v in dep["bandwidth_mean_bw"].items()]))
        muscles = s["fig78_knee_muscle_impulse_pct"]
        parts.append(figure_html(figures.bar_figure(
            {f"{k.replace('_', ' ')} impulse": d for k, d in muscles.items()},
            "impulse change vs reference (%)", "knee muscles of the extreme strategies (Figs. 7-8)", symlog=True),
            files, f"{trial}_{condition}_knee_muscles"))
        w = s["fig9_weights"]
        parts.append(figure_html(figures.heatmap_figure({"min knee": w["min_knee"], "max knee": w["max_knee"]},
                                                 w["names"], "weights of the extreme strategies (Fig. 9)"),
                          files, f"{trial}_{condition}_extreme_weights"))
        parts.append(edges_html)
    if {"unconstrained", "emg_constrained"} <= set(conditions):
        # read once above, unless a condition was tempered (no bands drawn for it)
        u, c = (loaded.get(k) or load_bands(run, trial, k) for k in ("unconstrained", "emg_constrained"))
        comp = compare_conditions(u, c, (reserve_nm or threshold_nm(report_threshold(reserve_setting, loaded, run, trial),
                                                                    loaded, run, trial))
                                  if u.reserve is not None else None)
        summaries["comparison"] = comp
        parts.append("<h3>unconstrained vs EMG-constrained (same weight vectors)</h3>")
        parts.append(figure_html(figures.comparison_figure(u, c), files, f"{trial}_knee_comparison"))
        parts.append(figure_html(figures.radar_figure(comp["bandwidth_ratio"]), files, f"{trial}_bandwidth_ratio"))
        rad = comp["rad_knee_pct"]
        parts.append(html_table(["EMG / unconstrained (-)", "hip", "knee", "ankle"],
                            [["band width ratio, stance", *[comp["bandwidth_ratio"][k] for k in ("hip", "knee", "ankle")]],
                             ["band width ratio, between peaks",
                              *[comp["bandwidth_ratio_between_peaks"][k] for k in ("hip", "knee", "ankle")]]]))
        w = comp["wilcoxon_knee_area"]
        parts.append(html_table(["knee RAD (between peaks)", "mean (%)", "SD (%)", "simulations"],
                            [["increase (EMG larger)", rad["increase"]["mean"], rad["increase"]["sd"], rad["increase"]["n"]],
                             ["decrease (unconstrained larger)", rad["decrease"]["mean"], rad["decrease"]["sd"],
                              rad["decrease"]["n"]]]))
        filt = comp.get("reserve_filter")
        if filt and "bandwidth_ratio" in filt:
            parts.append(f"<p>Without the {filt['excluded_pairs']} weight vectors whose analysed-leg reserves exceed "
                         f"{filt['threshold_nm']:g} N.m in either condition: knee band width ratio "
                         f"{filt['bandwidth_ratio']['knee']:.3f} (all: {comp['bandwidth_ratio']['knee']:.3f}).</p>")
        parts.append(f"<p>Knee areas between the GRF peaks, EMG-constrained vs unconstrained: {html.escape(describe(w))} "
                     f"(median difference {w['median_difference']:.3g} BW x % stance).</p>")
    banner, section, feas = feasibility_section(run, trial, {k: v for k, v in loaded.items() if v is not None},
                                                reserve_setting, files)
    if feas:
        summaries["feasibility"] = feas
        parts.append(section)
    return banner + "\n".join(parts), summaries


def build(run: Path, out: Path | None = None, log=None) -> Path:
    """The HTML report of a run folder (default ``RUN/report.html``, numbers beside it as JSON).

    Every chunk is first checked against its SHA-256 (``store.check_run``): damaged or missing
    chunks raise ``RunError``; an unfinished (trial, condition) is left out of the page with a
    warning through ``log`` and a note on the page."""
    run = Path(run)
    status = check_run(run, log=log)
    manifest = read_manifest(run)
    out = Path(out) if out else RunLayout(run).report
    plans = manifest.get("plans", {})
    by_trial: dict[str, list[str]] = {}
    for key in plans:
        trial, condition = split_plan_key(key)
        if manifest.get("complete", {}).get(key):
            by_trial.setdefault(trial, []).append(condition)
    body = [f"<h1>mcmc_coord report: {html.escape(run.name)}</h1>"]
    for key in status.incomplete:
        p = status.plans[key]
        body.append(f'<p class="note"><b>{html.escape(key)} is unfinished ({p["verified"]} of {p["chunks"]} chunks) '
                    "and is not shown; run the same command again to finish it.</b></p>")
    cfg = manifest.get("config", {})
    body.append('<p class="note">Contact forces are resultants on the child body, in body weights; '
                "stance is normalised to 101 points (vertical GRF of the analysed foot above 20 N); impulses are "
                "areas under the normalised curves (BW x % stance). Reference = sample 0, all weights 1.</p>")
    changed = sorted({split_plan_key(k)[0] for k, plan in manifest.get("plans", {}).items() if plan.get("effects")})
    if changed:  # from what the run applied, not from the trial's name
        body.append(f'<p class="note"><b>{html.escape(", ".join(changed))}: the model carries simulated changes '
                    "(e.g. literature strength losses); these are not measured subjects.</b></p>")
    summaries = {}
    files = FigureFiles(RunLayout(run).figures)
    for trial in sorted(by_trial) or run_trials(run):
        section, s = trial_section(run, trial, sorted(by_trial.get(trial, ["unconstrained"])), files,
                                   cfg.get("run", {}).get("reserve_threshold", "auto"))
        body.append(f"<h2>{html.escape(trial)}</h2>{section}")
        summaries[trial] = s
        for condition in by_trial.get(trial, []):
            diag = RunLayout(run).diagnostics(trial, condition)
            if diag.is_file():
                d = json.loads(diag.read_text())
                body.append(f"<h4>sampler diagnostics ({html.escape(condition)})</h4>")
                # ESS and R-hat only for the impulse: its range, over the window in BW s, is in
                # diagnostics.json; this page's impulses are over normalised stance (BW x % stance)
                rows = [["knee peak", d["knee_peak"]["ess"], d["knee_peak"]["rhat"], d["knee_peak"]["min"],
                         d["knee_peak"]["max"]], ["knee impulse", d["knee_impulse"]["ess"], d["knee_impulse"]["rhat"],
                                                  "-", "-"]]
                body.append(html_table(["statistic", "ESS (samples)", "split R-hat (-)", "min (BW)", "max (BW)"], rows))
                curve = d["bandwidth_vs_samples_bw"]
                body.append(html_table(["samples"] + list(curve), [["knee band width (BW)"] + list(curve.values())]))
                if "acceptance" in d:
                    body.append(f"<p>acceptance per chain: {', '.join(f'{a:.2f}' for a in d['acceptance'])}</p>")
    body.append("<h2>What was run</h2>")
    for key, plan in plans.items():
        body.append(f"<p><b>{html.escape(key)}</b>: {plan['samples']} samples, sampler "
                    f"{html.escape(json.dumps({k: v for k, v in plan['sampler'].items() if k != 'sampled_muscles'}))}</p>")
    config_json = json.dumps({"config": cfg, "versions": manifest.get("versions", {})}, indent=1)
    body.append(f"<details><summary>configuration and versions (JSON)</summary><pre>{html.escape(config_json)}</pre>"
                "</details>")
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(run.name)}</title>" \
           f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>"
    write_text_atomic(out, page)
    listed = {"figures": [str(p.relative_to(run)) for p in files.written]}  # relative: the run folder may move
    write_text_atomic(out.with_suffix(".json"), json.dumps({**summaries, **listed}, indent=1, default=json_default))
    return out


def cold_chain_trace(run: Path, trial: str, target_rung: int) -> np.ndarray:
    """(chains, steps + 1) statistic of the state each chain's target rung (inverse temperature 1,
    after any edge rungs) held after each step, from the run's sampler files."""
    layout = RunLayout(run)
    draws = read_sampler_file(run, layout.draws(trial)).select(["sample", "value"])
    value = np.empty(draws.num_rows)
    value[draws["sample"].to_numpy()] = draws["value"].to_numpy()
    states = read_sampler_file(run, layout.states(trial))  # rows (step, chain, rung)
    rung, sample, chain = (states[c].to_numpy() for c in ("rung", "sample", "chain"))
    return value[sample[rung == target_rung].reshape(-1, int(chain.max()) + 1).T]


def _tempered(run: Path, trial: str, condition: str) -> bool:
    """Whether a (trial, condition)'s solutions are a tempered, biased sample (as ``sampler_section`` says)."""
    sampler = read_manifest(run)["plans"][plan_key(trial, condition)]["sampler"]
    return sampler.get("name") == "tempering" or sampler.get("target", "uniform") != "uniform"


def sampler_section(run: Path, trial: str, condition: str, files: FigureFiles | None = None) -> tuple[str, dict, bool]:
    """The edges of one (trial, condition) (``analysis.edges``) and, for a replica-exchange run,
    its chain: warnings, cold-chain R-hat and ESS, trace figure, swap and acceptance per rung.
    Returns (HTML, numbers, whether the solutions are a tempered, biased sample)."""

    from ..analysis.edges import condition_draws, edge_map

    sampler = read_manifest(run)["plans"][plan_key(trial, condition)]["sampler"]
    tempered = sampler.get("name") == "tempering" or sampler.get("target", "uniform") != "uniform"
    target = sampler.get("target", "uniform") if tempered else "knee_impulse_high"
    name = sampler.get("target_name", target if isinstance(target, str) else json.dumps(target))
    from ..target_spec import parse_target

    unit = parse_target(target).unit if target != "uniform" else "-"
    over = f"{unit}, over the window" if unit == "BW s" else unit  # not the page's BW x % stance
    values, weights, names = condition_draws(run, trial, condition, target)
    edges = {"statistic": name, "sampler": sampler.get("name"), **edge_map(values, weights, names)}
    parts = []
    if tempered:
        parts.append(f"<h3>{html.escape(trial)} / {html.escape(condition)}: {values.size} solves, "
                     f"{html.escape(sampler['name'])} toward {html.escape(name)}</h3>")
        parts.append('<p class="note"><b>Tempered run: its solutions are biased toward the target (the cold chain '
                     "samples the tilted target, hotter rungs flatter versions of it, edge rungs sharper ones), so no band, percentile or "
                     "median of them is a Monte Carlo band; even the cold chain alone is biased by design. Use an iid "
                     "run for bands; this run maps the edge.</b></p>")
    else:
        parts.append(f"<h4>edges of these {values.size} draws (compare with a replica-exchange run)</h4>")
    diag_path = RunLayout(run).diagnostics(trial, condition)
    diag = json.loads(diag_path.read_text()) if diag_path.is_file() else {}
    for w in diag.get("warnings", []):
        parts.append(f'<p class="note"><b>warning: {html.escape(w)}</b></p>')
    rex = diag.get("tempering")
    if rex:
        target_rung = rex.get("target_rung", 0)
        trace = cold_chain_trace(run, trial, target_rung)
        hist = np.array([rex["ladder_beta_initial"], rex["ladder_beta"]])
        parts.append(figure_html(figures.trace_figure(trace, rex["adapt_steps"], hist, f"{name} ({unit})"), files, f"{trial}_{condition}_trace"))
        parts.append(html_table(["cold chain after adaptation", "rank R-hat", "bulk ESS", "tail ESS", "draws"],
                            [[k, v["rhat"], v["ess_bulk"], v["ess_tail"], v["draws"]] for k, v in rex["cold_chain"].items()]))
        betas, acc = rex["ladder_beta"], rex["acceptance_per_rung"]
        roles = ["edge"] * target_rung + ["target (cold chain)"] + ["hot"] * (len(betas) - target_rung - 1)
        parts.append(html_table(["rung", "role", "inverse temperature", "move acceptance", "swap rate with next"],
                            [[r, roles[r], betas[r], acc[r], rex["swap_rate"][r] if r < len(betas) - 1 else ""]
                             for r in range(len(betas))]))
        edges["chain"] = rex
    parts.append(html_table(["edge", f"{name} ({over})", "sample", f"top {edges['top_count']} threshold ({over})",
                             "muscles fixed in the top 1 %"],
                        [[d, edges[d]["value"], edges[d]["sample"], edges[d]["threshold"],
                          ", ".join(f"{m} {w:g}" for m, w in edges[d]["required"].items()) or "none"]
                         for d in ("low", "high")]))
    mean_level = {f"{d}est 1 %": [10 ** float(np.dot(np.log10(edges["levels"]), edges[d]["level_shares"][m]))
                                  for m in names] for d in ("low", "high")}
    rows = {f"{d}est": list(edges[d]["weights"].values()) for d in ("low", "high")} | mean_level
    parts.append(figure_html(figures.heatmap_figure(rows, list(names), f"edge strategies of {name}: the extremes, and the "
                                             "geometric mean weight among the top 1 %"), files,
                      f"{trial}_{condition}_edge_weights"))
    return "\n".join(parts), edges, tempered
