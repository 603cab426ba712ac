"""Figures in the style of the Monte Carlo paper (matplotlib). Each returns a Figure.

The backend is left to the caller: notebooks keep their inline one; the command line, which
only writes files, selects Agg (``cli``)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .analysis.bands import Bands, band

COLOURS = {"unconstrained": "#303030", "emg_constrained": "#1f5fbf"}


def band_axes(ax, pct, curves, peaks, colour="#303030", label=None, reference=0):
    """Light full band, darker 10-90 band, dashed median, reference line, lines at the GRF peaks."""
    b = band(curves, reference)
    ax.fill_between(pct, b["min"], b["max"], color=colour, alpha=0.18, lw=0, label=f"{label or ''} all solutions".strip())
    ax.fill_between(pct, b["p10"], b["p90"], color=colour, alpha=0.45, lw=0, label="10th-90th percentile")
    ax.plot(pct, b["median"], "--", color=colour, lw=1.2, label="median")
    ax.plot(pct, b["reference"], color="white", lw=1.6)
    ax.plot(pct, b["reference"], color=colour, lw=0.6, label="reference (all weights 1)")
    for p in peaks:
        ax.axvline(pct[p], color="#c0392b", lw=0.8)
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
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(title or f"{bands.trial}: {bands.samples.size} solutions, {bands.condition}", fontsize=10)
    fig.tight_layout()
    return fig


def comparison_figure(unconstrained: Bands, constrained: Bands, kind: str = "knee"):
    """Unconstrained (black) and EMG-constrained (blue) bands of one joint."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for b in (unconstrained, constrained):
        band_axes(ax, b.pct, b.curves[kind], b.peaks, COLOURS.get(b.condition, "#888888"), label=b.condition,
                  reference=b.reference)
    ax.set_ylabel(f"{kind} contact force (BW)")
    ax.set_title(f"{unconstrained.trial}: {kind}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def radar_figure(ratios: dict[str, float], title: str = "band width ratio EMG / unconstrained"):
    """Band-width ratios on a radar, one axis per label."""
    names = list(ratios)
    values = [ratios[n] for n in names]
    angles = np.linspace(0, 2 * np.pi, len(names), endpoint=False).tolist()
    fig = plt.figure(figsize=(4.2, 4.2))
    ax = fig.add_subplot(111, polar=True)
    ax.plot(angles + angles[:1], values + values[:1], color="#1f5fbf")
    ax.fill(angles + angles[:1], values + values[:1], color="#1f5fbf", alpha=0.25)
    ax.set_xticks(angles)
    ax.set_xticklabels(names, fontsize=8)
    ax.set_ylim(0, max(1.0, max(values) * 1.1))
    ax.set_title(title, fontsize=9)
    return fig


def boxplot_figure(groups: dict[str, dict[str, list[float]]], ylabel: str, title: str):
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
        ax.plot([], [], color=colours[k % len(colours)], lw=6, alpha=0.5, label=name)
    return _categorical(fig, ax, cats, ylabel, title)


COLOURS_SERIES = ["#1f5fbf", "#c0392b", "#27ae60", "#8e44ad"]


def _categorical(fig, ax, cats, ylabel, title):
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(np.arange(len(cats)))
    ax.set_xticklabels(cats, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def bar_figure(series: dict[str, dict[str, float]], ylabel: str, title: str):
    """Grouped bars: series name -> {category -> value} (one subject)."""
    cats = list(next(iter(series.values())))
    fig, ax = plt.subplots(figsize=(max(5, 0.7 * len(cats)), 3.4))
    width = 0.8 / max(len(series), 1)
    colours = COLOURS_SERIES
    for k, (name, data) in enumerate(series.items()):
        pos = np.arange(len(cats)) + (k - (len(series) - 1) / 2) * width
        ax.bar(pos, [data[c] for c in cats], width * 0.9, color=colours[k % len(colours)], alpha=0.7, label=name)
    return _categorical(fig, ax, cats, ylabel, title)


def heatmap_figure(rows: dict[str, list[float]], columns: list[str], title: str):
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
        ax.set_ylabel(f"{joint} band width ratio")
        ax.legend(fontsize=7)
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
    ax.legend(fontsize=7, loc="lower right", bbox_to_anchor=(1.15, -0.1))
    ax.set_title(title or f"{joint} band width ratio EMG / unconstrained, per unit", fontsize=9)
    return fig


def trace_figure(trace: np.ndarray, adapt_steps: int, ladder_history: np.ndarray, label: str):
    """Replica exchange: the cold chain's (the rung at inverse temperature 1) statistic per chain against the step (the adaptation
    steps shaded), and the inverse temperatures of the rungs while the ladder adapted."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 3.2), gridspec_kw={"width_ratios": [3, 1.2]})
    steps = np.arange(trace.shape[1])
    for c in range(trace.shape[0]):
        ax.plot(steps, trace[c], lw=0.6, alpha=0.8)
    ax.axvspan(0, adapt_steps, color="#cccccc", alpha=0.5, lw=0, label="ladder adapting (not in diagnostics)")
    ax.set_xlabel("step")
    ax.set_ylabel(label)
    ax.set_title("cold chain, one line per chain", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    bx.plot(np.asarray(ladder_history), lw=1.0)
    bx.set_yscale("log")
    bx.set_xlabel("swap round while adapting")
    bx.set_ylabel("inverse temperature")
    bx.set_title("ladder", fontsize=9)
    fig.tight_layout()
    return fig
