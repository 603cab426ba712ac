"""Figures in the style of the Monte Carlo paper (matplotlib). Each returns a Figure.

Conventions (tests/test_figures.py checks them on every figure the reports draw): every line is
in a legend, and legends sit outside the data (beside or below the axes); every numeric axis says
its unit in parentheses ("(dimensionless)" for ratios and weights, "(count)" for steps); when
two bands share an axes, each entry names its condition, so no legend lists one name twice; percentage changes, which span -100 % to
thousands of per cent, go on a symmetric-log axis, so a +3000 % bar does not flatten a -18 % one.

The backend is left to the caller: notebooks keep their inline one; the command line, which
only writes files, selects Agg (``cli``)."""
from __future__ import annotations

import matplotlib.patheffects as path_effects
import matplotlib.pyplot as plt
import numpy as np

from .analysis.bands import Bands, band

COLOURS = {"unconstrained": "#303030", "emg_constrained": "#1f5fbf"}


def band_axes(ax, pct, curves, peaks, colour="#303030", label=None, reference=0):
    """Light full band, darker 10-90 band, dashed median, reference line, lines at the GRF peaks."""
    b = band(curves, reference)
    who = f"{label} " if label else ""  # two bands on one axes: every entry says whose it is
    ax.fill_between(pct, b["min"], b["max"], color=colour, alpha=0.18, lw=0, label=f"{who}all solutions")
    ax.fill_between(pct, b["p10"], b["p90"], color=colour, alpha=0.45, lw=0, label=f"{who}10th-90th percentile")
    ax.plot(pct, b["median"], "--", color=colour, lw=1.2, label=f"{who}median")
    halo = [path_effects.Stroke(linewidth=1.8, foreground="white"), path_effects.Normal()]  # visible on the band
    ax.plot(pct, b["reference"], color=colour, lw=0.6, label=f"{who}reference (all weights 1)", path_effects=halo)
    named = any(line.get_label() == "vertical GRF peaks" for line in ax.get_lines())  # the same peaks: one entry
    for k, p in enumerate(peaks):
        ax.axvline(pct[p], color="#c0392b", lw=0.8, label="vertical GRF peaks" if k == 0 and not named else "_peak")
    ax.set_xlim(0, 100)
    ax.set_xlabel("stance (%)")
    return b


def band_figure(bands: Bands, kinds=("hip", "knee", "ankle"), title: str | None = None):
    """Hip, knee and ankle bands over stance (full band, 10th-90th percentile, median, reference)."""
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.2 * len(kinds), 3.4), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, kind in zip(axes, kinds):
        band_axes(ax, bands.pct, bands.curves[kind], bands.peaks, COLOURS.get(bands.condition, "#303030"),
                  reference=bands.reference)
        ax.set_title(f"{kind} ({bands.joints[kind]})")
        ax.set_ylabel("contact force (BW)")
    fig.suptitle(title or f"{bands.trial}: {bands.samples.size} solutions, {bands.condition}", fontsize=10)
    legend_below(fig, axes[0])
    return fig


def legend_below(fig, ax, ncol: int = 5):
    """One legend for the figure, under the axes (never over the bands)."""
    handles, labels = ax.get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=min(ncol, len(labels)), fontsize=7, frameon=False)


def legend_beside(ax, **kw):
    """The axes' legend to the right of its data."""
    return ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)


def comparison_figure(unconstrained: Bands, constrained: Bands, kind: str = "knee"):
    """Unconstrained (black) and EMG-constrained (blue) bands of one joint."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for b in (unconstrained, constrained):
        band_axes(ax, b.pct, b.curves[kind], b.peaks, COLOURS.get(b.condition, "#888888"), label=b.condition,
                  reference=b.reference)
    ax.set_ylabel(f"{kind} contact force (BW)")
    ax.set_title(f"{unconstrained.trial}: {kind}")
    fig.set_size_inches(7.8, 3.6)
    legend_beside(ax)
    fig.tight_layout()
    return fig


def radar_figure(ratios: dict[str, float], title: str = "band width ratio EMG / unconstrained"):
    """Band-width ratios on a radar, one axis per label."""
    names = list(ratios)
    values = [ratios[n] for n in names]
    angles = np.linspace(0, 2 * np.pi, len(names), endpoint=False).tolist()
    fig = plt.figure(figsize=(5.6, 4.2))
    ax = fig.add_subplot(111, polar=True)
    ax.plot(angles + angles[:1], [1.0] * (len(names) + 1), "--", color="#303030", lw=0.8, label="unconstrained (1)")
    ax.plot(angles + angles[:1], values + values[:1], color="#1f5fbf", label="EMG-constrained")
    ax.fill(angles + angles[:1], values + values[:1], color="#1f5fbf", alpha=0.25)
    ax.set_xticks(angles)
    ax.set_xticklabels(names, fontsize=8)
    ax.set_ylim(0, max(1.1, max(values) * 1.1))
    ax.set_ylabel("ratio (dimensionless)", labelpad=18, fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.05, 1.1))
    ax.set_title(title, fontsize=9)
    return fig


def boxplot_figure(groups: dict[str, dict[str, list[float]]], ylabel: str, title: str, symlog: bool = False,
                   xlabel: str = "muscle"):
    """groups: series name -> {category -> values}; side by side boxes per category."""
    cats = sorted({c for g in groups.values() for c in g})
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(cats)), 3.6))
    width = 0.8 / max(len(groups), 1)
    colours = COLOURS_SERIES
    for k, (name, data) in enumerate(groups.items()):
        pos = np.arange(len(cats)) + (k - (len(groups) - 1) / 2) * width
        values = [data.get(c, []) for c in cats]
        bp = ax.boxplot(values, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=False)
        for patch in bp["boxes"]:
            patch.set(facecolor=colours[k % len(colours)], alpha=0.5)
        for artist in (a for part in bp.values() for a in part):
            artist.set_gid("boxplot")  # parts of a box: the series' legend entry stands for them
        ax.plot([], [], color=colours[k % len(colours)], lw=6, alpha=0.5, label=name)
    return _categorical(fig, ax, cats, ylabel, title, symlog, xlabel)


COLOURS_SERIES = ["#1f5fbf", "#c0392b", "#27ae60", "#8e44ad"]


def _categorical(fig, ax, cats, ylabel, title, symlog: bool = False, xlabel: str = "muscle"):
    ax.axhline(0, color="k", lw=0.6, label="reference (0)")
    if symlog:  # -100 % ... thousands of %: linear within +-10 %, logarithmic beyond
        ax.set_yscale("symlog", linthresh=10.0)
        ax.yaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:,.0f}"))
    ax.set_xticks(np.arange(len(cats)))
    ax.set_xticklabels(cats, rotation=45, ha="right", fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.set_size_inches(fig.get_size_inches()[0] + 1.8, fig.get_size_inches()[1])
    legend_beside(ax)
    fig.tight_layout()
    return fig


def bar_figure(series: dict[str, dict[str, float]], ylabel: str, title: str, symlog: bool = False,
               xlabel: str = "muscle", errors: dict[str, dict[str, float]] | None = None,
               error_label: str = "+-1 SD", styles: dict[str, tuple[str, str]] | None = None):
    """Grouped bars: series name -> {category -> value} (one subject); ``errors`` (same shape):
    error bars, one legend entry ``error_label`` for all of them; ``styles``: series name ->
    (colour, hatch), e.g. one colour per configuration and a hatch per peak."""
    cats = list(next(iter(series.values())))
    fig, ax = plt.subplots(figsize=(max(5, 0.7 * len(cats)), 3.4))
    width = 0.8 / max(len(series), 1)
    colours = COLOURS_SERIES
    for k, (name, data) in enumerate(series.items()):
        pos = np.arange(len(cats)) + (k - (len(series) - 1) / 2) * width
        yerr = None if errors is None else [errors[name][c] for c in cats]
        colour, hatch = (styles or {}).get(name, (colours[k % len(colours)], None))
        bars = ax.bar(pos, [data[c] for c in cats], width * 0.9, color=colour, alpha=0.7, hatch=hatch,
                      edgecolor="white" if hatch else None, label=name, yerr=yerr,
                      error_kw={"capsize": 0, "elinewidth": 0.9, "ecolor": "#202020"})
        if bars.errorbar is not None:  # whiskers without caps: one collection per series, one entry for all
            bars.errorbar.lines[2][0].set_label(error_label if k == 0 else "_sd")
    return _categorical(fig, ax, cats, ylabel, title, symlog, xlabel)


#: colour and line style of each neural-solution mode (``emg_modes.MODES``) in the modes report
MODE_STYLE = {"static_optimisation": ("#303030", "-"), "emg_driven": ("#c0392b", "--"),
              "emg_hybrid": ("#27ae60", ":"), "emg_assisted": ("#1f5fbf", "-")}


def excitation_figure(pct: np.ndarray, muscles: list[str], measured: np.ndarray, estimated: dict[str, np.ndarray],
                      title: str, xlabel: str = "analysed window (%)"):
    """Measured EMG (wide grey, underneath) and each mode's activation of every EMG-mapped muscle,
    one panel per muscle: ``measured`` (P, k), ``estimated`` {mode: (P, k)}, over ``pct`` (P,) of
    the window. EMG-driven and EMG-hybrid hold the mapped muscles at their EMG: dashed and dotted
    on the grey line."""
    n = len(muscles)
    cols = min(4, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.3 * rows + 0.6), sharex=True, squeeze=False)
    for j, (ax, m) in enumerate(zip(axes.ravel(), muscles)):
        ax.plot(pct, measured[:, j], "-", color="#b0b0b0", lw=3.2, label="measured EMG (processed, scaled)")
        for k, (mode, a) in enumerate(estimated.items()):
            colour, ls = MODE_STYLE.get(mode, (COLOURS_SERIES[k % len(COLOURS_SERIES)], "-."))
            ax.plot(pct, a[:, j], ls, color=colour, lw=1.1, label=f"{mode} activation")
        ax.set_title(m, fontsize=8)
        ax.set_xlim(0, 100)
        ax.set_xlabel(xlabel, fontsize=7)
        ax.set_ylabel("activation (dimensionless)", fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.remove()
    fig.suptitle(title, fontsize=10)
    handles, labels = axes[0][0].get_legend_handles_labels()
    bottom = 0.55 / fig.get_size_inches()[1]  # two legend rows under the panels
    fig.tight_layout(rect=(0, bottom, 1, 0.97))
    fig.legend(handles, labels, loc="lower center", ncol=min(3, len(labels)), fontsize=7, frameon=False)
    return fig


def heatmap_figure(rows: dict[str, list[float]], columns: list[str], title: str, ylabel: str = "strategy"):
    """Weights (levels 1, 10, 100) of extreme strategies: one row per subject."""
    names = list(rows)
    data = np.log10(np.array([rows[n] for n in names], dtype=float))
    fig, ax = plt.subplots(figsize=(max(6, 0.22 * len(columns)), 0.35 * len(names) + 1.6))
    im = ax.imshow(data, aspect="auto", cmap="viridis", vmin=0, vmax=2)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    ax.set_xticks(range(len(columns)))
    ax.set_xticklabels([c.rsplit("_", 1)[0] for c in columns], rotation=90, fontsize=7)
    cbar = fig.colorbar(im, ax=ax, ticks=[0, 1, 2])
    cbar.ax.set_yticklabels(["1", "10", "100"])
    cbar.set_label("weight (dimensionless)")
    ax.set_xlabel("muscle")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


#: vector formats the report writes besides the embedded PNG; no dates in the metadata, so the
#: same run gives byte-identical files
VECTOR_FORMATS = {"svg": {"Date": None}, "pdf": {"CreationDate": None, "ModDate": None}}


def to_files(fig, stem, formats=tuple(VECTOR_FORMATS)) -> list:
    """Save ``fig`` as ``<stem>.<format>`` for each format (SVG, PDF); returns the paths.

    The figure stays open (``to_png`` closes it)."""
    from pathlib import Path

    from .atomic import atomic_output

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = stem.with_name(f"{stem.name}.{fmt}")
        # fixed SVG element ids, not random ones; written whole or not at all (a full disk
        # leaves the previous figure, not a truncated one)
        with plt.rc_context({"svg.hashsalt": "mcmc_coord"}), atomic_output(path) as tmp:
            fig.savefig(tmp, format=fmt, metadata=VECTOR_FORMATS.get(fmt))
        paths.append(path)
    return paths


def to_png(fig, dpi: int = 110) -> bytes:
    """A figure as PNG bytes (closed afterwards)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def subject_radar_figure(ratios: dict[str, float], joint: str = "knee",
                         title: str | None = None):
    """The Monte Carlo paper's Fig. 1 (right): band-width ratio EMG-constrained / unconstrained of
    one joint, one axis per subject (or stride), with the unconstrained reference (1) dashed."""
    names = list(ratios)
    values = [float(ratios[n]) for n in names]
    if len(names) < 3:  # a polygon needs three axes: show the few units as bars instead
        fig, ax = plt.subplots(figsize=(max(3.5, 1.2 * len(names)), 3.2))
        ax.bar(range(len(names)), values, color="#1f5fbf", alpha=0.7)
        ax.axhline(1.0, color="#303030", ls="--", lw=0.8, label="unconstrained (reference)")
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, fontsize=7, rotation=20)
        ax.set_ylabel(f"{joint} band width ratio (dimensionless)")
        ax.set_xlabel("unit")
        fig.set_size_inches(fig.get_size_inches()[0] + 2.0, 3.2)
        legend_beside(ax)
        ax.set_title(title or f"{joint} band width ratio EMG / unconstrained", fontsize=9)
        fig.tight_layout()
        return fig
    angles = np.linspace(0, 2 * np.pi, len(names), endpoint=False).tolist()
    fig = plt.figure(figsize=(4.6, 4.6))
    ax = fig.add_subplot(111, polar=True)
    ax.plot(angles + angles[:1], [1.0] * (len(names) + 1), "--", color="#303030", lw=0.8, label="unconstrained")
    ax.plot(angles + angles[:1], values + values[:1], color="#1f5fbf", label="EMG-constrained")
    ax.fill(angles + angles[:1], values + values[:1], color="#1f5fbf", alpha=0.25)
    ax.set_xticks(angles)
    ax.set_xticklabels(names, fontsize=7)
    ax.set_ylim(0, max(1.1, max(values) * 1.1))
    ax.set_ylabel("ratio (dimensionless)", labelpad=18, fontsize=8)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.05, 1.1))
    ax.set_title(title or f"{joint} band width ratio EMG / unconstrained, per unit", fontsize=9)
    return fig


def trace_figure(trace: np.ndarray, adapt_steps: int, ladder_history: np.ndarray, label: str):
    """Replica exchange: the cold chain's (the rung at inverse temperature 1) statistic per chain against the step (the adaptation
    steps shaded), and the inverse temperatures of the rungs while the ladder adapted."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 3.2), gridspec_kw={"width_ratios": [3, 1.2]})
    steps = np.arange(trace.shape[1])
    for c in range(trace.shape[0]):
        ax.plot(steps, trace[c], lw=0.6, alpha=0.8, label=f"chain {c}")
    ax.axvspan(0, adapt_steps, color="#cccccc", alpha=0.5, lw=0, label="ladder adapting (not in diagnostics)")
    ax.set_xlabel("step (count)")
    ax.set_ylabel(label, fontsize=8)
    ax.set_title("cold chain, one line per chain", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=min(6, trace.shape[0] + 1), frameon=False)
    history = np.asarray(ladder_history)
    for r, line in enumerate(history.T if history.ndim == 2 else [history]):
        bx.plot(line, lw=1.0, label=f"rung {r}")
    bx.set_yscale("log")
    bx.set_xlabel("swap round while adapting (count)")
    bx.set_ylabel("inverse temperature (dimensionless)")
    bx.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    bx.set_title("ladder", fontsize=9)
    fig.tight_layout()
    return fig
