"""Every figure the run report draws keeps the figure conventions (``mcmc_coord.figures``): each
line has a legend entry, legends sit outside the data, numeric axes carry units, percentage
changes are on a symmetric-log axis; the configuration is collapsed at the end of the page.

The figures come from a real report of a small synthetic run (no OpenSim) in both conditions
(EMG-constrained: the same weights with two muscles held low), so the two-condition figures (the
reserve histograms, the knee comparison, the band-width radar) and the Table 1 section are drawn
too: ``figure_html`` is wrapped to keep each figure before it is rendered. Lines, bars, histogram
patches and fills are all checked against the legends. Planted bugs this catches: the GRF-peak
lines without a label (the issue's "GRF-peak lines are in no legend"), a legend placed inside the
axes (``loc="upper left"`` over the hip band), the knee-muscle bars on a linear axis, an axis label
without a unit (or with "(-)", which says none), a reserve histogram without its legend, the knee
comparison listing "10th-90th percentile" once per condition without saying whose, the
configuration JSON written open as the page's bulk.
"""
import dataclasses
import re

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from mcmc_coord.report import run as report, html as report_html  # noqa: E402
from mcmc_coord.conditions import SolverConditions  # noqa: E402
from mcmc_coord.config import config_from_dict  # noqa: E402
from mcmc_coord.runner import execute  # noqa: E402
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles  # noqa: E402

from test_export import RAW, six_joint_trial, write_model  # noqa: E402
from mcmc_coord.workflows.run import run_settings

UNIT = re.compile(r"\((?:BW|N|N\.m|N\.m/kg|%|dimensionless|count|s|samples|rad|m|BW x % stance|BW s|BW s, over the window)\)")


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """(figures, page) of a report of a 40-sample synthetic run in both conditions' place: one."""
    root = tmp_path_factory.mktemp("data")
    (root / "synth").mkdir()
    write_model(root / "synth" / "model.osim")
    mp = pytest.MonkeyPatch()
    mp.setenv("MCMC_COORD_DATA", str(root))
    trial = six_joint_trial()
    sampled = leg_muscles(trial.muscles, "l")
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=2).draw(40))
    out = tmp_path_factory.mktemp("run")
    cfg = config_from_dict(RAW, "synthetic")
    execute(run_settings(cfg), trial, weights, out, condition="unconstrained", sampler_info={"name": "iid"})
    # the same weights under EMG-like bounds (two muscles of the analysed leg held low), so the
    # two-condition figures are drawn: reserve histograms, the knee comparison, Table 1's section
    lb = np.zeros((trial.n_frames, trial.n_muscles))
    ub = np.ones_like(lb)
    ub[:, [trial.muscles.index(m) for m in sampled[:2]]] = 0.05
    execute(run_settings(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, condition="emg_constrained"))), trial, weights,
            out, condition="emg_constrained", sampler_info={"name": "iid"}, conditions=SolverConditions(bounds=(lb, ub)))
    kept = []
    original = report.figure_html

    def keep(fig, files=None, name=""):
        kept_figure(kept, fig, name)
        return original(fig, files, name)

    mp.setattr(report, "figure_html", keep)
    mp.setattr(report_html, "figure_html", keep)  # the reserve section takes it from there
    try:
        page = report.build(out).read_text()
    finally:
        mp.undo()
    assert len(kept) >= 3
    return kept, page


def _numeric(labels) -> bool:
    texts = [t.get_text().replace("\u2212", "-").replace(",", "") for t in labels if t.get_text()]
    return bool(texts) and all(re.fullmatch(r"-?[\d.]+(e-?\d+)?|\$.*\$", t) for t in texts)


def _axes_facts(ax) -> dict:
    legend = ax.get_legend()
    return {
        "colorbar": ax.get_label() == "<colorbar>",
        "polar": ax.name == "polar",
        "lines": [ln.get_label() for ln in ax.get_lines() if ln.get_gid() != "boxplot" and ln.get_visible()],
        # bars (their container carries the label), histograms (the first patch does), fills
        "artists": [a.get_label() for a in [*ax.containers, *ax.patches, *ax.collections]
                    if a.get_label() and not a.get_label().startswith("_")],
        "fills": [type(a).__name__ + ":" + a.get_label() for a in ax.collections],
        "legend": [t.get_text() for t in legend.get_texts()] if legend else [],
        "legend_box": legend.get_window_extent() if legend else None,
        "box": ax.get_window_extent(),
        "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(),
        "x_numeric": _numeric(ax.get_xticklabels()), "y_numeric": _numeric(ax.get_yticklabels()),
        "yscale": ax.get_yscale(), "title": ax.get_title(),
    }


def assert_legends_outside(kept):
    """Every line, bar, histogram and fill of every kept figure has a legend entry, none listed
    twice, and no legend over any axes' data (``kept``: (name, fig, axes facts, figure legend boxes))."""
    for name, fig, axes, fig_legends in kept:
        figure_texts = [t.get_text() for lg in fig.legends for t in lg.get_texts()]
        for facts in axes:
            if facts["colorbar"]:
                continue
            entries = set(facts["legend"]) | set(figure_texts)
            unlisted = [lab for lab in facts["lines"] + facts["artists"] if not lab.startswith("_") and lab not in entries]
            assert len(facts["legend"]) == len(set(facts["legend"])), (name, facts["title"], "an entry twice", facts["legend"])
            hidden = [lab for lab in facts["lines"] if lab.startswith("_") and lab != "_peak"]
            assert not unlisted and not hidden, (name, facts["title"], unlisted, hidden)
            if facts["legend_box"] is not None and not facts["polar"]:
                assert not facts["legend_box"].overlaps(facts["box"]), (name, facts["title"], "legend over the data")
            for box in fig_legends:
                assert not box.overlaps(facts["box"]), (name, facts["title"], "figure legend over the data")


def assert_units(kept):
    """Every axis of every kept figure is labelled, and every numeric one says its unit."""
    for name, _, axes, _ in kept:
        for facts in axes:
            if facts["polar"]:
                assert UNIT.search(facts["ylabel"]), (name, facts["ylabel"])
                continue
            for axis in ("x", "y"):
                label = facts[f"{axis}label"]
                if facts["colorbar"] and not label and axis == "x":
                    continue
                assert label, (name, facts["title"], f"no {axis} label")
                if facts[f"{axis}_numeric"]:
                    assert UNIT.search(label), (name, facts["title"], label)


def kept_figure(kept: list, fig, name: str) -> None:
    """Keep a figure's facts as drawn (legends and ticks placed as in the file), for the checks above."""
    fig.canvas.draw()
    kept.append((name, fig, [_axes_facts(ax) for ax in fig.axes], [lg.get_window_extent() for lg in fig.legends]))


def test_every_line_has_a_legend_entry_outside_the_data(drawn):
    assert_legends_outside(drawn[0])


def test_every_numeric_axis_has_a_unit(drawn):
    assert_units(drawn[0])


def test_percentage_changes_are_on_a_symmetric_log_axis(drawn):
    kept, _ = drawn
    percent = [(n, f) for n, _, axes, _ in kept for f in axes if f["ylabel"].endswith("vs reference (%)")]
    assert percent, "the knee-muscle bar chart is missing"
    assert all(f["yscale"] == "symlog" for _, f in percent), [(n, f["yscale"]) for n, f in percent]


def test_configuration_is_collapsed_at_the_end(drawn):
    _, page = drawn
    details = page.rfind("<details>")
    key = "&quot;config&quot;"  # the JSON, HTML-escaped
    assert details > 0 and page.find(key) > details  # inside the last <details>, nowhere before it
    assert page.rstrip().endswith("</details></body></html>")
    # impulses over normalised stance are BW x % stance; the only BW s on the page is the edge
    # statistic's, and it says it is over the window (another statistic, not a unit mix-up)
    assert "BW x % stance" in page
    assert page.count("BW s") == page.count("BW s, over the window") and "BW·s" not in page


def test_both_conditions_are_drawn(drawn):
    kept, page = drawn
    names = {name for name, *_ in kept}
    assert {"synthetic_reserves", "synthetic_knee_comparison", "synthetic_bandwidth_ratio"} <= names, names
    assert {"synthetic_unconstrained_bands", "synthetic_emg_constrained_bands"} <= names, names
    assert "Table 1" in page  # the seed's Table 1 section, which needs both conditions
