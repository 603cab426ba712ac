"""The modes page (``mcmc-coord modes --report OUT``): the EMG-informed HJCF paper's comparison of
static optimisation, EMG-driven, EMG-hybrid and EMG-assisted, for one configuration or several
side by side (e.g. uncalibrated, minMoments, minHJCF).

Numbers are mean +- SD (sample SD, ddof 1) over the strides of one subject (``summarise``;
``emg_modes.mode_metrics`` of each stride), in the units the column headers name. Tests across
modes and across configurations go through ``stats`` (refused below ``stats.MIN_UNITS`` strides,
effect size beside every p); only a tested, significant result gets a star.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .. import figures
from ..atomic import write_text_atomic
from ..curves import joint_for
from ..stats import MIN_UNITS, rm_anova_with_posthoc, significant
from .html import STYLE, FigureFiles, figure_html, html_table, json_default

MOMENT_METRICS = {"r2": ("moment R^2", "dimensionless"), "rmse_nm_per_kg": ("moment RMSE", "N.m/kg"),
                  "rmse_stance_nm_per_kg": ("moment RMSE over stance", "N.m/kg")}
EXCITATION_METRICS = {"r2": ("activation vs EMG R^2", "dimensionless"), "rmse": ("activation vs EMG RMSE", "dimensionless")}
PEAKS = {"peak1": "peak 1", "peak2": "peak 2"}
UNITS = "strides of one subject"
POINTS = 101  # the excitation curves, resampled on 0-100 % of each stride's window


def stat(values) -> dict:
    """mean and sample SD (ddof 1; NaN for one value) of a metric over strides, with the values."""
    v = np.asarray(values, float)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
            "n": int(v.size), "values": v.tolist()}


def _num(x: float) -> str:
    """Three decimals; small non-zero values (an SO moment RMSE of 2e-5 N.m/kg) in exponent form."""
    return f"{x:.2e}" if x != 0 and abs(x) < 5e-3 else f"{x:.3f}"


def mean_sd(s: dict, unit: str) -> str:
    """A table cell: ``0.953 +- 0.012 N.m/kg`` (the SD left out for one stride)."""
    u = "" if unit == "dimensionless" else f" {unit}"
    if not np.isfinite(s["sd"]):
        return f"{_num(s['mean'])}{u} (n = 1)"
    return f"{_num(s['mean'])} \u00b1 {_num(s['sd'])}{u}"


def summarise(reports: list) -> dict:
    """mean +- SD over strides of every metric of every mode (``reports``: one ``ModesReport`` per stride)."""
    modes = list(reports[0].metrics)
    out = {"strides": [r.trial for r in reports], "n": len(reports), "moments": {}, "excitations": {},
           "contact_peaks_bw": {}, "max_reserve_nm": {}}
    for mode in modes:
        ms = [r.metrics[mode] for r in reports]
        out["moments"][mode] = {c: {k: stat([m["moments"][c][k] for m in ms]) for k in MOMENT_METRICS}
                                for c in ms[0]["moments"]}
        out["excitations"][mode] = {mus: {k: stat([m["excitations"][mus][k] for m in ms]) for k in EXCITATION_METRICS}
                                    for mus in ms[0].get("excitations", {})}
        out["contact_peaks_bw"][mode] = {j: {p: stat([m["contact_peaks_bw"][j][p] for m in ms]) for p in PEAKS}
                                         for j in ms[0]["contact_peaks_bw"]}
        out["max_reserve_nm"][mode] = stat([m["max_reserve_nm"] for m in ms])
    return out


def _hip_knee(joints, leg: str) -> dict[str, str]:
    out = {}
    for kind in ("hip", "knee"):
        try:
            out[kind] = joint_for(joints, kind, leg)
        except ValueError:  # a model without that joint: its figure is left out
            pass
    return out


def _leg(summary: dict) -> str:
    joint = next(iter(next(iter(summary["contact_peaks_bw"].values()))))
    return joint.rsplit("_", 1)[1]


def peak_tests(summaries: dict[str, dict]) -> list[dict]:
    """Repeated-measures ANOVA (then Bonferroni paired t-tests where p < 0.05) on each hip and knee
    peak: across modes within each configuration, and across configurations within each mode (when
    they have the same number of strides)."""
    out = []
    for label, s in summaries.items():
        joints = _hip_knee(next(iter(s["contact_peaks_bw"].values())), _leg(s))
        modes = list(s["contact_peaks_bw"])
        for kind, j in joints.items():
            for p, pname in PEAKS.items():
                data = np.array([s["contact_peaks_bw"][m][j][p]["values"] for m in modes]).T
                res = rm_anova_with_posthoc(data, modes, units=UNITS)
                out.append({"across": "modes", "within": label, "quantity": f"{kind} {pname} (BW)", **res})
    labels = list(summaries)
    if len(labels) > 1 and len({summaries[k]["n"] for k in labels}) == 1:
        first = summaries[labels[0]]
        joints = _hip_knee(next(iter(first["contact_peaks_bw"].values())), _leg(first))
        common = [m for m in first["contact_peaks_bw"] if all(m in summaries[k]["contact_peaks_bw"] for k in labels)]
        for mode in common:
            for kind, j in joints.items():
                for p, pname in PEAKS.items():
                    data = np.array([summaries[k]["contact_peaks_bw"][mode][j][p]["values"] for k in labels]).T
                    res = rm_anova_with_posthoc(data, labels, units=UNITS)
                    out.append({"across": "configurations", "within": mode, "quantity": f"{kind} {pname} (BW)", **res})
    return out


def _test_line(t: dict) -> str:
    if t["verdict"] != "tested":
        return t["verdict"]
    star = " *" if significant(t) else ""
    line = (f"F({t['df'][0]}, {t['df'][1]}) = {t['F']:.3g}, p = {t['p']:.3g}{star}, partial eta^2 = "
            f"{t['effect_size']:.3g} ({t['n']} {t['units']}); largest difference of means {t['difference']:.3g} BW")
    for ph in t.get("posthoc_bonferroni", []):
        if ph["verdict"] == "tested":
            line += (f"; {ph['a']} vs {ph['b']}: Bonferroni p = {ph['p_bonferroni']:.3g}"
                     f"{' *' if ph['p_bonferroni'] < 0.05 else ''}, d_z = {ph['effect_size']:.3g}")
    return line


def _window_pct(curves: dict) -> np.ndarray:
    t = curves["time_s"]
    return (t - t[0]) / (t[-1] - t[0]) * 100.0


def mean_curves(reports: list) -> dict:
    """Measured EMG and every mode's activation, resampled on 0-100 % of each stride's window and
    averaged over strides: ``pct`` (P,), ``muscles``, ``emg`` (P, k), ``activation`` {mode: (P, k)}."""
    pct = np.linspace(0.0, 100.0, POINTS)
    first = reports[0].curves

    def resampled(curves, a):
        x = _window_pct(curves)
        return np.stack([np.interp(pct, x, a[:, j]) for j in range(a.shape[1])], axis=1)

    emg = np.mean([resampled(r.curves, r.curves["emg"]) for r in reports], axis=0)
    act = {mode: np.mean([resampled(r.curves, r.curves["activation"][mode]) for r in reports], axis=0)
           for mode in first["activation"]}
    return {"pct": pct, "muscles": list(first["muscles"]), "emg": emg, "activation": act}


def _stride_note(n: int) -> str:
    return f"mean \u00b1 SD over {n} strides" if n > 1 else "one trial (no SD)"


def config_section(label: str, reports: list, s: dict, files: FigureFiles) -> str:
    """Figures and tables of one configuration's modes."""
    parts = [f"<h2>{html.escape(label)}</h2>",
             f"<p>{len(reports)} trial(s): {html.escape(', '.join(s['strides']))}; {_stride_note(s['n'])}.</p>"]
    modes = list(s["moments"])
    coords = list(s["moments"][modes[0]])
    err = "\u00b11 SD over strides" if s["n"] > 1 else None
    for key, (what, unit) in MOMENT_METRICS.items():
        if key == "rmse_stance_nm_per_kg":
            continue  # in the table; the figure shows R^2 and RMSE over the window
        series = {m: {c: s["moments"][m][c][key]["mean"] for c in coords} for m in modes}
        sd = {m: {c: s["moments"][m][c][key]["sd"] for c in coords} for m in modes} if err else None
        fig = figures.bar_figure(series, f"{what} ({unit})", f"{label}: {what} per joint, {_stride_note(s['n'])}",
                                 xlabel="coordinate (analysed leg)", errors=sd, error_label=err or "")
        parts.append(figure_html(fig, files, f"{label}_moment_{key}"))
    rows = [[m, c] + [mean_sd(s["moments"][m][c][k], u) for k, (_, u) in MOMENT_METRICS.items()]
            for m in modes for c in coords]
    parts.append(html_table(["mode", "coordinate"] + [f"{w} ({u})" for w, u in MOMENT_METRICS.values()], rows))
    curves = mean_curves(reports)
    if curves["muscles"]:
        fig = figures.excitation_figure(curves["pct"], curves["muscles"], curves["emg"], curves["activation"],
                                        f"{label}: measured EMG and estimated activation, "
                                        f"{'mean over ' + str(s['n']) + ' strides' if s['n'] > 1 else 'one trial'}")
        parts.append(figure_html(fig, files, f"{label}_excitations"))
        rows = [[m, mus] + [mean_sd(s["excitations"][m][mus][k], u) for k, (_, u) in EXCITATION_METRICS.items()]
                for m in modes for mus in s["excitations"][m]]
        parts.append(html_table(["mode", "muscle"] + [f"{w} ({u})" for w, u in EXCITATION_METRICS.values()], rows))
    joints = next(iter(s["contact_peaks_bw"].values()))
    rows = [[m, j] + [mean_sd(s["contact_peaks_bw"][m][j][p], "BW") for p in PEAKS] for m in modes for j in joints]
    parts.append(html_table(["mode", "joint", "peak 1 of stance (BW)", "peak 2 of stance (BW)"], rows))
    parts.append(html_table(["mode", "largest analysed-leg reserve (N.m)"],
                            [[m, mean_sd(s["max_reserve_nm"][m], "N.m")] for m in modes]))
    return "\n".join(parts)


def peaks_figures(summaries: dict[str, dict], files: FigureFiles) -> list[str]:
    """Hip and knee contact peaks 1 and 2 per mode, one series per configuration and peak."""
    first = next(iter(summaries.values()))
    joints = _hip_knee(next(iter(first["contact_peaks_bw"].values())), _leg(first))
    n = min(s["n"] for s in summaries.values())
    parts = []
    for kind, j in joints.items():
        modes = [m for m in first["contact_peaks_bw"] if all(m in s["contact_peaks_bw"] for s in summaries.values())]
        series, sd, styles = {}, {}, {}
        for c, (label, s) in enumerate(summaries.items()):
            for p, pname in PEAKS.items():
                name = pname if len(summaries) == 1 else f"{label}, {pname}"
                series[name] = {m: s["contact_peaks_bw"][m][j][p]["mean"] for m in modes}
                sd[name] = {m: s["contact_peaks_bw"][m][j][p]["sd"] for m in modes}
                # one colour per configuration, peak 2 hatched
                styles[name] = (figures.COLOURS_SERIES[c % len(figures.COLOURS_SERIES)], "//" if p == "peak2" else None)
        err = "\u00b11 SD over strides" if n > 1 else None
        fig = figures.bar_figure(series, f"{kind} contact force (BW)",
                                 f"{kind} ({j}) contact-force peaks of stance, {_stride_note(n)}", xlabel="mode",
                                 errors=sd if err else None, error_label=err or "", styles=styles)
        parts.append(figure_html(fig, files, f"{kind}_contact_peaks"))
    return parts


def build_modes_page(runs: dict[str, list], out: Path, notes: list[str] | None = None) -> Path:
    """Write ``out/modes.html``, ``out/modes.json`` (every number of the page) and
    ``out/figures/*.svg|pdf`` for ``runs`` (label -> one ``ModesReport`` per stride)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = FigureFiles(out / "figures")
    summaries = {label: summarise(reports) for label, reports in runs.items()}
    n = min(s["n"] for s in summaries.values())
    body = ["<h1>neural-solution modes: static optimisation, EMG-driven, EMG-hybrid, EMG-assisted</h1>",
            '<p class="note">Moments: the analysed leg\'s joint moments the muscles produce against inverse dynamics '
            "(R^2 = 1 - SS_res/SS_tot; RMSE in N.m per kg body mass). Excitations: the EMG-mapped muscles' "
            "activations against their processed, scaled EMG (dimensionless; in these static modes an excitation "
            "equals its activation). Contact peaks: peak 1 and peak 2 of stance, the maxima within +-10 % of stance "
            "around the two vertical-GRF peaks (curves.stance_peaks), in body weights. Cells: mean \u00b1 SD "
            "(sample SD) over strides; units in the column headers, and in the cells of dimensioned quantities.</p>"]
    body += [f'<p class="note">{html.escape(note)}</p>' for note in notes or []]
    for label, reports in runs.items():
        body.append(config_section(label, reports, summaries[label], files))
    body.append("<h2>contact-force peaks per mode" + (" and configuration" if len(runs) > 1 else "") + "</h2>")
    if len(runs) > 1:
        rows = []
        labels = list(summaries)
        first = summaries[labels[0]]
        for m in first["contact_peaks_bw"]:
            for j in first["contact_peaks_bw"][m]:
                for p, pname in PEAKS.items():
                    rows.append([m, f"{j} {pname}"] + [mean_sd(summaries[k]["contact_peaks_bw"][m][j][p], "BW")
                                                       if m in summaries[k]["contact_peaks_bw"] else "-" for k in labels])
        body.append(html_table(["mode", "peak of stance"] + [f"{k} (BW)" for k in labels], rows))
    body += peaks_figures(summaries, files)
    tests = peak_tests(summaries)
    body.append("<h2>tests</h2>")
    refused = f" With {n}, none is made and nothing is starred." if n < MIN_UNITS else " * : p < 0.05."
    body.append(f'<p class="note">One-way repeated-measures ANOVA (stats.rm_anova; Bonferroni-corrected paired '
                f"t-tests where p < 0.05), the strides as repeated measures of one subject, partial eta^2 beside "
                f"every p. A test needs at least {MIN_UNITS} strides.{refused}</p>")
    body.append(html_table(["across", "within", "quantity", "result"],
                           [[t["across"], t["within"], t["quantity"], _test_line(t)] for t in tests]))
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>neural-solution modes</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>")
    path = out / "modes.html"
    write_text_atomic(path, page)
    numbers = {"configurations": summaries, "tests": tests, "notes": notes or [],
               "figures": [str(p.relative_to(out)) for p in files.written]}
    write_text_atomic(out / "modes.json", json.dumps(numbers, indent=1, default=json_default))
    return path
