"""The report's reserve and EMG section of one trial: feasibility verdicts, reserve distributions
of both conditions, the EMG route and scales, and the seed's Table 1.

Per solution the largest analysed-leg reserve over stance is ``Bands.reserve.max(axis=1)``
(N.m). The threshold is the run's ``[run] reserve_threshold`` (``feasibility``): by default
max(2 N.m, 1.1 x the unconstrained run's largest). A condition above it in more than 5 % of its
solutions gets a banner at the top of its trial.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from ..feasibility import FLAGGED_SHARE, resolve_threshold, verdict


def report_threshold(setting, loaded: dict, run: Path | None = None, trial: str | None = None):
    """The threshold (``feasibility.Threshold``) for the bands in ``loaded`` (condition -> Bands).
    With ``run`` and ``trial``: "auto" derives from the unconstrained run's largest analysed-leg
    reserve over the whole window, the number the run's own verdict used (its results'
    ``leg_reserve_max_nm``); else (or for runs without that column) from its bands (over stance)."""
    largest = None if run is None else _unconstrained_window_max(run, trial)
    u = loaded.get("unconstrained")
    if largest is None and u is not None and u.reserve is not None:
        largest = float(u.reserve.max())
    return resolve_threshold(setting, largest)


def _unconstrained_window_max(run: Path, trial: str) -> float | None:
    from ..store import read_results

    try:
        t = read_results(run, columns=["leg_reserve_max_nm"], trial=trial, condition="unconstrained")
    except Exception:  # no unconstrained run, or chunks written before the column
        return None
    return float(t["leg_reserve_max_nm"].to_numpy().max()) if t.num_rows else None


def threshold_nm(threshold, loaded: dict, run: Path | None = None, trial: str | None = None) -> float:
    """An N.m value for the band filters: the threshold's own, or for a relative threshold the
    auto one (the band columns hold N.m only)."""
    if threshold.value_nm is not None:
        return threshold.value_nm
    return report_threshold("auto", loaded, run, trial).value_nm


def reserve_figure(per_solution: dict[str, np.ndarray], threshold: float | None):
    import matplotlib.pyplot as plt

    from ..figures import legend_beside

    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    top = max(float(v.max()) for v in per_solution.values())
    bins = np.linspace(0.0, max(top, threshold or 0.0) * 1.05 + 1e-9, 41)
    for (name, v), colour in zip(per_solution.items(), ("#303030", "#1f77b4", "#d62728")):
        ax.hist(v, bins=bins, alpha=0.55, color=colour, label=f"{name} (n={v.size})")
    if threshold is not None:
        ax.axvline(threshold, color="#d62728", ls="--", lw=1.2, label=f"threshold {threshold:.2f} N.m")
    ax.set_xlabel("largest analysed-leg reserve over stance per solution (N.m)")
    ax.set_ylabel("solutions (samples)")
    fig.tight_layout()
    legend_beside(ax)
    return fig


def feasibility_section(run: Path, trial: str, loaded: dict, setting="auto", files=None) -> tuple[str, str, dict]:
    """(banner HTML, section HTML, numbers) of ``trial``'s conditions in ``loaded`` (condition -> Bands)."""
    from .html import figure_html, html_table

    with_reserves = {c: b for c, b in loaded.items() if b.reserve is not None}
    if not with_reserves:
        return "", "", {}
    threshold = report_threshold(setting, loaded, run, trial)
    out, banner, parts = {"threshold": threshold.describe(), "threshold_how": threshold.how}, [], []
    per_solution = {}
    for condition, b in with_reserves.items():
        nm = b.reserve.max(axis=1)
        per_solution[condition] = nm
        v = verdict(nm, np.zeros_like(nm) if threshold.percent is None else _pct(run, trial, condition, b), threshold)
        out[condition] = v
        if v["flagged"]:
            banner.append(f'<p style="background:#fdd;border:2px solid #c00;padding:.5em"><b>{html.escape(condition)}: '
                          f"{html.escape(v['message'])}.</b></p>")
    parts.append("<h3>reserves and EMG constraint</h3>")
    parts.append(f"<p>Threshold: {html.escape(threshold.how)}. A condition is flagged when more than "
                 f"{FLAGGED_SHARE * 100:g} % of its solutions exceed it.</p>")
    parts.append(html_table(["condition", "solutions", "above threshold", "share (%)", "median (N.m)", "95th pct (N.m)",
                             "largest (N.m)", "flagged"],
                            [[c, v["solutions"], v["above"], v["share_above"] * 100, v["median_nm"], v["p95_nm"], v["max_nm"],
                              "YES" if v["flagged"] else "no"] for c, v in out.items() if isinstance(v, dict)]))
    parts.append(figure_html(reserve_figure(per_solution, threshold.value_nm), files, f"{trial}_reserves"))
    emg = _trial_emg(run, trial)
    if emg:
        out["emg"] = emg
        for condition, record in emg.items():
            sc = record.get("scales", {})
            route = record.get("processing", {})
            parts.append(f"<p>EMG of {html.escape(condition)}: route <b>{html.escape(str(route.get('route', '?')))}</b>"
                         f"; scales {html.escape(str(sc.get('source', '?')))}"
                         + (f", fitted on {len(sc.get('calibration_windows', []))} "
                            f"{'held-out stance(s)' if sc.get('held_out') else 'analysed stance (in-sample)'} "
                            f"within bounds {sc.get('bounds')}; the reference solution's largest reserve "
                            f"{sc['reference_leg_reserve_nm']['unscaled']:.2f} N.m unscaled, "
                            f"{sc['reference_leg_reserve_nm']['scaled']:.2f} N.m scaled" if sc.get("source") == "fit" else "")
                         + ". Fixed for the whole run.</p>")
            if sc.get("scales"):
                at = set(sc.get("at_bound", []))
                parts.append(html_table(["channel", "scale", "at a bound"],
                                        [[c, s, "yes" if c in at else ""] for c, s in sc["scales"].items()]))
    if {"unconstrained", "emg_constrained"} <= set(loaded):
        from ..analysis.rad_table import table1, table1_text

        t = table1(loaded["unconstrained"], loaded["emg_constrained"])
        out["table1"] = t
        parts.append(f"<p>Table 1 of the Monte Carlo seed on this subject ({html.escape(t['unit'])}): "
                     f"{html.escape(table1_text(t))}. Knee band width ratio {t['bandwidth_ratio']['knee']:.3f} "
                     f"(seed: 0.31-0.63). Seed: {html.escape(t['seed_direction'])}.</p>")
        why = t["knee_muscle_impulse_n_pct_stance"]
        if why:
            parts.append(html_table(["knee muscle", "mean impulse, unconstrained", "EMG-constrained", "change (%)"],
                                    [[m, v["unconstrained_mean"], v["constrained_mean"], v["change_pct"]]
                                     for m, v in why.items()]))
    return "\n".join(banner), "\n".join(parts), out


def _trial_emg(run: Path, trial: str) -> dict:
    from ..store import RunLayout

    path = RunLayout(run).trial_info(trial)
    try:
        return json.loads(path.read_text()).get("emg", {})
    except (OSError, ValueError):
        return {}


def _pct(run: Path, trial: str, condition: str, b) -> np.ndarray:
    """Per solution of ``b``: the result column ``leg_reserve_max_pct`` (0 where a run lacks it)."""
    from ..store import read_results

    try:
        t = read_results(run, columns=["sample", "leg_reserve_max_pct"], trial=trial, condition=condition)
    except Exception:
        return np.zeros(b.samples.size)
    s, first = np.unique(t["sample"].to_numpy(), return_index=True)
    pct = dict(zip(s.tolist(), t["leg_reserve_max_pct"].to_numpy()[first].tolist()))
    return np.array([pct.get(int(k), 0.0) for k in b.samples])
