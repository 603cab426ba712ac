"""The cohort page: the Monte Carlo paper's Tables 2 and 3 (and Table 1 for EMG cohorts) with the
bands of every unit."""
from __future__ import annotations

import html
import json
from pathlib import Path

from .. import figures
from ..store import write_text_atomic
from .html import STYLE, FigureFiles, figure_html, json_default


def build_cohort(cohort, bands_by_name: dict, summaries: dict, tables: dict, out_dir: Path, emg: dict | None = None) -> Path:
    """Cohort page: per-group knee bands, Fig. 5-9 across subjects, Tables 2-3 with tests; for an
    EMG cohort (``emg``: ``cohorts.emg_cohort_tables``) also Table 1, the radar of the knee band-width
    ratio across units and the across-unit Wilcoxon tests, with what the cohort can and cannot show."""
    from ..analysis.cohorts import emg_markdown, markdown_tables

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    body = [f"<h1>cohort {html.escape(cohort.name)}</h1>", f"<p>{html.escape(cohort.description)}</p>"]
    if cohort.simulated:
        body.append(f'<p class="note"><b>Simulated groups: {html.escape(", ".join(cohort.simulated))}. Their models '
                    "carry literature strength changes; they are not measured subjects.</b></p>")
    for group, names in cohort.groups.items():
        fig, axes = figures.plt.subplots(1, len(names), figsize=(3.0 * len(names), 2.8), sharey=True, squeeze=False)
        for ax, n in zip(axes[0], names):
            b = bands_by_name[n]
            figures.band_axes(ax, b.pct, b.curves["knee"], b.peaks, reference=b.reference)
            ax.set_title(b.trial, fontsize=8)
        axes[0][0].set_ylabel("knee contact force (BW)")
        fig.suptitle(f"{group}{' (simulated)' if group in cohort.simulated else ''}: knee bands", fontsize=10)
        fig.tight_layout()
        body.append(figure_html(fig))
    subjects = tables["subjects"]
    fig6 = {}
    for g, names in cohort.groups.items():
        fig6[g] = {k: [subjects[n][k] for n in names] for k in ("fig6_max_minus_ref_peak1", "fig6_max_minus_ref_peak2",
                                                                  "fig6_min_minus_ref_peak1", "fig6_min_minus_ref_peak2")}
    body.append(figure_html(figures.boxplot_figure(fig6, "difference from reference (BW)",
                                                   "extreme knee strategies minus reference at the peaks (Fig. 6)",
                                                   xlabel="strategy and GRF peak")))
    fig5 = {g: {k: [subjects[n][k] for n in names] for k in ("fig5_hip_min_knee_pct", "fig5_ankle_min_knee_pct",
                                                              "fig5_hip_max_knee_pct", "fig5_ankle_max_knee_pct")}
            for g, names in cohort.groups.items()}
    body.append(figure_html(figures.boxplot_figure(fig5, "impulse vs band extreme (%)",
                                                   "hip and ankle impulse of the extreme knee strategies (Fig. 5)",
                                                   symlog=True, xlabel="joint and strategy")))
    for which in ("min_knee", "max_knee"):
        data = {}
        for g, names in cohort.groups.items():
            vals: dict[str, list[float]] = {}
            for n in names:
                for m, v in summaries[n]["fig78_knee_muscle_impulse_pct"][which].items():
                    vals.setdefault(m.rsplit("_", 1)[0], []).append(v)
            data[g] = vals
        body.append(figure_html(figures.boxplot_figure(data, "impulse change vs reference (%)",
                                                f"knee muscles, {which.replace('_', ' ')} strategy (Figs. 7-8)",
                                                symlog=True)))
        rows, columns = {}, None
        for g, names in cohort.groups.items():
            for n in names:
                w = summaries[n]["fig9_weights"]
                columns = [c.rsplit("_", 1)[0] for c in w["names"]]
                rows[f"{n} ({g})"] = w[which]
        body.append(figure_html(figures.heatmap_figure(rows, columns, f"weights of the {which.replace('_', ' ')} strategy (Fig. 9)",
                                                         ylabel="subject (group)")))
    md = markdown_tables(tables)
    files = FigureFiles(out_dir / "figures")
    if emg is not None:
        body.append("<h2>Unconstrained vs EMG-constrained across units (Monte Carlo paper, Table 1, Fig. 1)</h2>")
        body.append(f'<p class="note"><b>{html.escape(emg["scope"])}</b></p>')
        for kind in ("knee", "hip", "ankle"):
            ratios = {u: r[kind] for u, r in emg["bandwidth_ratio"].items()}
            body.append(figure_html(figures.subject_radar_figure(ratios, kind), files, f"{cohort.name}_{kind}_ratio_radar"))
        emd = emg_markdown(emg)
        body.append(f"<pre>{html.escape(emd)}</pre>")
        md = md + "\n\n" + emd
    body.append(f"<h2>Tables</h2><pre>{html.escape(md)}</pre>")
    body.append('<p class="note">Definitions: band width = max - min over the solutions per stance point (BW; stance = '
                "vertical GRF of the analysed foot > 20 N, 101 points); 10-90 = between the 10th and 90th percentiles; "
                "impulses = areas under the normalised curves (BW x % stance, not the BW x s of diagnostics.json); "
                "RAD = (area EMG-constrained - area unconstrained) / area unconstrained between the GRF peaks (%).</p>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(cohort.name)}</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>")
    out = out_dir / "cohort.html"
    write_text_atomic(out, page)
    write_text_atomic(out_dir / "cohort.md", md + "\n")
    write_text_atomic(out_dir / "cohort.json", json.dumps({**tables, "figures": [str(p.relative_to(out_dir)) for p in files.written]},
                                                   indent=1, default=json_default))
    return out
