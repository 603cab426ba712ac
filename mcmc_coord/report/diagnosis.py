"""The diagnosis page: verdict (with identifiability), where the gap is (a figure over % stance),
physical and objective effects ranked apart with support and range-edge flags, held-out metrics.

Validation metrics (``metrics.VALIDATION_METRICS``: the contact-force paper's peak magnitude and
timing errors, absolute and signed, RMSE in % BW and both R^2) are chosen by ``select_metrics``
(``diagnose --metrics``) and shown with their label and unit, in the JSON too (``result["metrics"]``)."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from ..atomic import write_text_atomic
from ..metrics import VALIDATION_METRICS
from .html import STYLE, figure_html, html_table


def gap_figure(result: dict):
    """The base model's gap (simulated - measured, BW) over 0-100 % stance: every trial thin, the
    mean thick, phases where the gap is significant across trials shaded."""
    import matplotlib.pyplot as plt

    curves = result.get("gap_curves") or {}
    fig, axes = plt.subplots(1, max(1, len(curves)), figsize=(4.2 * max(1, len(curves)), 3.2), squeeze=False)
    for ax, (kind, c) in zip(axes[0], curves.items()):
        pct = np.asarray(c["pct_stance"])
        for row in c["per_trial"]:
            ax.plot(pct, row, color="#9aa", lw=0.8)
        ax.plot(pct, c["mean"], color="#c0392b", lw=2, label="mean gap")
        for w in result["where"]:
            if w["metric"] == "significant_gap_bw" and w["joint"] == kind:
                ax.axvspan(*w["phase_pct"], color="#f5b7b1", alpha=0.5, lw=0)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{kind}: model - measured")
        ax.set_xlabel("% stance")
        ax.set_ylabel("gap (BW)")
    fig.tight_layout()
    return fig


def _rows(entries: list[dict]) -> list[list]:
    out = []
    for r in entries:
        edge = ", ".join(f"{k} at {v} end" for k, v in (r.get("at_edge") or {}).items() if v) or "-"
        ci = r.get("shrink_pct_ci") or [None, None]
        out.append([r["effect"], json.dumps({k: round(v, 3) for k, v in r["params"].items()}), r["gap_before"],
                    r["gap_after"], f"{r['shrink_pct']:.1f}",
                    "-" if ci[0] is None else f"{ci[0]:.0f} to {ci[1]:.0f}", f"{r.get('support', 0):.2f}", edge])
    return out


def select_metrics(result: dict, names: tuple[str, ...]) -> dict:
    """The result with only the ``names`` validation metrics (``metrics.select_metrics``) in its
    ``where`` list and held-out tables, and ``result["metrics"]``: name -> label and unit."""
    out = dict(result)
    drop = set(VALIDATION_METRICS) - set(names)
    out["where"] = [w for w in result["where"] if w["metric"] not in drop]
    for label in ("held_out_best_physical", "held_out_best_objective"):
        out[label] = [{**h, **{side: {kind: {**m, "validation": {n: m["validation"][n] for n in names}}
                                      for kind, m in h[side].items()} for side in ("before", "after")}}
                      for h in result.get(label, [])]
    out["metrics"] = {n: {"label": VALIDATION_METRICS[n][0], "unit": VALIDATION_METRICS[n][1]} for n in names}
    return out


def validation_rows(result: dict) -> list[list]:
    """One row per trial, joint and validation metric of the base model: label, unit, value."""
    names = result.get("metrics") or {n: {"label": lab, "unit": u} for n, (lab, u) in VALIDATION_METRICS.items()}
    return [[w["trial"], w["joint"], names[w["metric"]]["label"], names[w["metric"]]["unit"], w["value"]]
            for w in result["where"] if w["metric"] in names]


def _held_out_rows(h: dict) -> list[list]:
    rows = []
    for kind, m in h["after"].items():
        before = h["before"][kind]
        rows.append([h["trial"], h["effect"], kind, "RMSE (BW)", before["rmse_bw"], m["rmse_bw"]])
        for n, value in m.get("validation", {}).items():
            label, unit = VALIDATION_METRICS[n]
            rows.append([h["trial"], h["effect"], kind, f"{label} ({unit})", before["validation"][n], value])
    return rows


def build_diagnosis(result: dict, out: Path) -> Path:
    """Write the HTML page of one diagnosis result (``engine.diagnose`` / ``run_diagnosis``)."""
    head = ["effect", "params", "gap before (BW)", "gap after (BW)", "held-out shrink %", "bootstrap shrink 5-95 %",
            "support", "range edge"]
    body = [f"<h1>diagnosis: {html.escape(', '.join(result['trials']))}</h1>",
            f"<p>gap metric: {html.escape(result['gap_metric'])}; preset: {html.escape(result.get('preset', 'none'))}; "
            f"band contains the measurement in {result.get('band_contains_measurement', float('nan')) * 100:.0f} % of frames</p>",
            f"<h2>verdict: {html.escape(result.get('verdict_text', result['verdict']))}</h2>",
            f"<p>parameters: {html.escape(json.dumps(result['verdict_params']))}</p>"]
    if result.get("gap_curves"):
        import matplotlib.pyplot as plt

        fig = gap_figure(result)
        body += ["<h2>where: the gap over stance</h2>", figure_html(fig)]
        plt.close(fig)
    body += ["<h2>physical effects</h2>", html_table(head, _rows(result.get("ranking_physical", []))),
             "<h2>objective changes</h2>", html_table(head, _rows(result.get("ranking_objective", [])))]
    sparse = result.get("sparse_strength")
    if sparse:
        body.append(f"<h2>which muscles must change (sparse strength fit, in-sample)</h2><p>"
                    f"{html.escape(json.dumps(sparse['muscles']))}: gap {sparse['gap_before']:.3f} -> "
                    f"{sparse['gap_after']:.3f} BW</p>")
    valid = validation_rows(result)
    if valid:
        body += ["<h2>validation metrics of the base model (Amiri and Bull 2022, section 2.5)</h2>",
                 html_table(["trial", "joint", "metric", "unit", "value"], valid)]
    for label in ("held_out_best_physical", "held_out_best_objective"):
        rows = [r for h in result.get(label, []) for r in _held_out_rows(h)]
        if rows:
            body += [f"<h3>{label.replace('_', ' ')}: held-out metrics</h3>",
                     html_table(["trial", "effect", "joint", "metric (unit)", "before", "after"], rows)]
    body.append(html_table(["trial", "joint", "metric", "value", "phase"],
                       [[w["trial"], w["joint"], w["metric"], w["value"], json.dumps(w["phase_pct"])] for w in result["where"]]))
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>diagnosis</title><style>{STYLE}</style></head>"
            f"<body>{''.join(body)}</body></html>")
    write_text_atomic(out, page)
    return Path(out)
