"""The contact-term sweep's table and figure (``workflows.alpha_sweep``): ``alpha_sweep.csv`` (one
row per alpha and measured joint; the units are in ``alpha_sweep.json``'s ``columns`` and in the
CSV's header), ``alpha_sweep.json`` and ``figures/alpha_sweep.svg|pdf``: per measured joint, the
measured and predicted contact force over stance for every alpha, the errors against alpha and
both R^2 against alpha."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from .. import figures
from ..atomic import write_text_atomic
from .html import json_default


def _header(name: str, columns: dict) -> str:
    unit = columns[name]["unit"]
    return f"{name} [{unit}]" if unit and unit != "dimensionless" else name


def sweep_csv(result: dict) -> str:
    """The rows as CSV, each column headed ``name [unit]``."""
    names = list(result["rows"][0]) if result["rows"] else []
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([_header(n, result["columns"]) for n in names])
    for r in result["rows"]:
        w.writerow([f"{r[n]:.6g}" if isinstance(r[n], float) else r[n] for n in names])
    return buf.getvalue()


def sweep_figure(sweep):
    """One row per measured joint: curves over % stance (measured black, one colour per alpha),
    RMSE and absolute peak errors against alpha, both R^2 against alpha."""
    import matplotlib.pyplot as plt

    kinds = list(sweep.measured)
    alphas = np.array(sweep.alphas)
    fig, axes = plt.subplots(len(kinds), 3, figsize=(13, 3.4 * len(kinds)), squeeze=False)
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(alphas)))
    bw = sweep.body_weight_n
    for row, kind in zip(axes, kinds):
        ax = row[0]
        for a, c, pred in zip(alphas, colours, sweep.predicted[kind]):
            ax.plot(sweep.pct_stance, pred / bw, color=c, lw=1.2, label=f"alpha {a:g}")
        ax.plot(sweep.pct_stance, sweep.measured[kind] / bw, color="k", lw=2, label="measured")
        ax.set(title=f"{kind} contact force ({sweep.contact_joint} penalised, {sweep.form})", xlabel="% stance",
               ylabel="force (BW)")
        ax.legend(fontsize=7)
        rows = [r for r in sweep.rows if r["joint"] == kind]
        x = [r["alpha"] for r in rows]
        ax = row[1]
        for name, label in (("rmse_pct_bw", "RMSE (% BW)"), ("peak1_magnitude_abs_error_pct", "|peak 1 error| (% peak)"),
                            ("peak2_magnitude_abs_error_pct", "|peak 2 error| (% peak)")):
            if name in rows[0]:
                ax.plot(x, [r[name] for r in rows], "o-", label=label)
        ax.set(title="errors", xlabel="alpha", ylabel="%")
        ax.legend(fontsize=7)
        ax = row[2]
        for name, label in (("r2_determination", "R^2 = 1 - SS_res/SS_tot"), ("r2_correlation", "R^2 = Pearson r^2")):
            if name in rows[0]:
                ax.plot(x, [r[name] for r in rows], "o-", label=label)
        ax.set(title="R^2 (both definitions)", xlabel="alpha", ylabel="R^2")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_alpha_sweep(sweep, out: Path) -> list[Path]:
    """Write the table (CSV, JSON) and the figure (SVG, PDF) into ``out``; returns the paths."""
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    result = sweep.to_dict()
    paths = [out / "alpha_sweep.csv", out / "alpha_sweep.json"]
    write_text_atomic(paths[0], sweep_csv(result))
    write_text_atomic(paths[1], json.dumps(result, indent=1, default=json_default))
    fig = sweep_figure(sweep)
    paths += figures.to_files(fig, out / "figures" / "alpha_sweep")
    plt.close(fig)
    return paths
