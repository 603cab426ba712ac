"""``mcmc-coord modes --report``: the modes page on two strides of the Uhlrich subject.

The page and every figure (SVG and PDF) are written; every figure keeps the figure conventions
of the run report (``test_figures``: each line in a legend outside the data, units on every
numeric axis); the tables' means and SDs are those of ``emg_modes.mode_metrics`` computed here
directly on the same strides; with 2 strides no test is made and nothing is starred, while 6
strides of clearly different modes are tested and starred (so the refusal is the rule, not a
page that never tests). Planted bugs these catch: the SD over strides with ddof 0 (or the mean of
stride 1 only), peak 1 and peak 2 swapped in the summary, the RMSE axis labelled without its unit,
the SD whiskers left out of the legend, a test made on 2 strides (``min_units`` bypassed), a
figure not written to disk; in the three-way comparison, a compared configuration's calibrated
strengths not applied.
"""
import html
import json
import re

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from mcmc_coord.config import load_config  # noqa: E402
from mcmc_coord.emg_modes import MODES, mode_metrics, run_mode  # noqa: E402
from mcmc_coord.report import modes as page_module  # noqa: E402
from mcmc_coord.workflows.modes import config_labels, modes_study  # noqa: E402

from conftest import CONFIGS  # noqa: E402
from test_figures import assert_legends_outside, assert_units, kept_figure  # noqa: E402


@pytest.fixture(scope="module")
def written(cache_dir, data_dir, tmp_path_factory):
    """(study, page text, numbers, kept figures, out folder) of the page on 2 strides."""
    study = modes_study(config_labels([load_config(CONFIGS / "uhlrich2022_sub1.toml")]), strides=2, cache=cache_dir)
    kept = []
    original = page_module.figure_html

    def keep(fig, files=None, name=""):
        kept_figure(kept, fig, name)
        return original(fig, files, name)

    mp = pytest.MonkeyPatch()
    mp.setattr(page_module, "figure_html", keep)
    out = tmp_path_factory.mktemp("modes")
    try:
        path = study.report(out)
    finally:
        mp.undo()
    return study, path.read_text(), json.loads((out / "modes.json").read_text()), kept, out


def test_page_and_every_figure_are_written(written):
    study, page, numbers, kept, out = written
    label = next(iter(study.runs))
    names = {name for name, *_ in kept}
    assert names == {f"{label}_moment_r2", f"{label}_moment_rmse_nm_per_kg", f"{label}_excitations",
                     "hip_contact_peaks", "knee_contact_peaks"}, names
    for name in names:
        for fmt in ("svg", "pdf"):
            f = out / "figures" / f"{name}.{fmt}"
            assert f.is_file() and f.stat().st_size > 1000, f
    assert sorted(numbers["figures"]) == sorted(f"figures/{n}.{fmt}" for n in names for fmt in ("svg", "pdf"))
    assert page.count("<img ") == len(names)


def test_every_figure_has_units_and_legends_outside_the_data(written):
    kept = written[3]
    assert_units(kept)
    assert_legends_outside(kept)
    # the bar charts' whiskers (an unlabelled LineCollection each) are named once, in the legend
    for name, _, axes, _ in kept:
        if not name.endswith("_excitations"):
            assert any(f.startswith("LineCollection:") for f in axes[0]["fills"]), name
            assert "\u00b11 SD over strides" in axes[0]["legend"], (name, axes[0]["legend"])
    # the excitation panels: one per EMG-mapped muscle, each with the measured EMG and every mode
    exc = next(facts for name, _, facts, _ in kept if name.endswith("_excitations"))
    assert len(exc) == 7
    assert all(len(f["lines"]) == 1 + len(MODES) for f in exc)


def _direct(study, label, cache):
    """mode -> list over strides of ``mode_metrics``, computed here from the strides' configurations."""
    from mcmc_coord.effects import apply_effects
    from mcmc_coord.workflows.inputs import calibrated_strength, emg_targets_for
    from mcmc_coord.workflows.prepare import prepare

    out = {m: [] for m in MODES}
    for c in study.configs[label]:
        trial = apply_effects(prepare(c, cache=cache)[0], c.effects)
        targets = emg_targets_for(c, trial).values
        e = c.emg
        strength = calibrated_strength(c, trial)
        for m in MODES:
            res = run_mode(m, trial, targets, alpha=e.assisted_alpha, beta=e.assisted_beta, gamma=e.assisted_gamma,
                           strength=None if strength is None else strength[None])
            out[m].append(mode_metrics(trial, res, targets))
    return out


def _row(*cells) -> str:
    return "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>"


def test_tables_are_mean_and_sd_of_mode_metrics_over_the_strides(written, cache_dir):
    study, page, numbers, _, _ = written
    label = next(iter(study.runs))
    assert len(study.configs[label]) == 2 and study.configs[label][0].emg.scale != "fit"  # scales resolved once
    direct = _direct(study, label, cache_dir)
    s = numbers["configurations"][label]
    assert s["n"] == 2
    checked = 0
    for mode, per_stride in direct.items():
        for coord in per_stride[0]["moments"]:
            cells = []
            for key, (_, unit) in page_module.MOMENT_METRICS.items():
                v = np.array([m["moments"][coord][key] for m in per_stride])
                got = s["moments"][mode][coord][key]
                assert got["mean"] == pytest.approx(v.mean(), rel=1e-9, abs=1e-12)
                assert got["sd"] == pytest.approx(v.std(ddof=1), rel=1e-9, abs=1e-12)
                cells.append(page_module.mean_sd({"mean": v.mean(), "sd": v.std(ddof=1)}, unit))
            assert _row(mode, coord, *cells) in page, (mode, coord, cells)
            checked += 1
        for joint in per_stride[0]["contact_peaks_bw"]:
            cells = []
            for p in ("peak1", "peak2"):
                v = np.array([m["contact_peaks_bw"][joint][p] for m in per_stride])
                assert s["contact_peaks_bw"][mode][joint][p]["values"] == pytest.approx(v.tolist(), rel=1e-9)
                cells.append(page_module.mean_sd({"mean": v.mean(), "sd": v.std(ddof=1)}, "BW"))
            assert _row(mode, joint, *cells) in page, (mode, joint, cells)
        for muscle in per_stride[0]["excitations"]:
            v = np.array([m["excitations"][muscle]["r2"] for m in per_stride])
            assert s["excitations"][mode][muscle]["r2"]["mean"] == pytest.approx(v.mean(), rel=1e-9, abs=1e-12)
            assert s["excitations"][mode][muscle]["r2"]["sd"] == pytest.approx(v.std(ddof=1), rel=1e-9, abs=1e-12)
    assert checked == len(MODES) * 6  # six analysed-leg coordinates with reserves of strength 1


def test_two_strides_are_not_tested_and_nothing_is_starred(written):
    _, page, numbers, _, _ = written
    tests = numbers["tests"]
    assert len(tests) == 4  # hip and knee, peak 1 and 2, across the four modes
    assert all(t["verdict"].startswith("refused: 2 strides") and not np.isfinite(t["p"]) for t in tests)
    section = page[page.index("<h2>tests</h2>"):]
    assert "*" not in section.replace("* : p", "") and "none is made" in section


def test_six_strides_of_different_modes_are_tested_and_starred():
    """The same tests with 6 strides whose modes clearly differ: made, with an effect size, starred."""
    rng = np.random.default_rng(3)
    peaks = {m: {"hip_l": {p: page_module.stat(base + rng.normal(0, 0.05, 6)) for p in ("peak1", "peak2")},
                 "walker_knee_l": {p: page_module.stat(base / 2 + rng.normal(0, 0.05, 6)) for p in ("peak1", "peak2")}}
             for m, base in zip(MODES, (4.0, 1.3, 4.4, 4.2))}
    tests = page_module.peak_tests({"one": {"n": 6, "contact_peaks_bw": peaks}})
    assert len(tests) == 4 and all(t["verdict"] == "tested" and t["p"] < 1e-6 for t in tests)
    assert all(np.isfinite(t["effect_size"]) for t in tests)
    assert all(re.search(r"p = [^,]+ \*, partial eta\^2", page_module._test_line(t)) for t in tests)


@pytest.fixture(scope="module")
def three_way(cache_dir, data_dir, tmp_path_factory):
    """The page of the configuration beside a copy with calibrated vasti (x1.5) and one with a
    calibrated soleus (x1.4), 2 strides each (the same prepared strides: strengths scale tables)."""
    folder = tmp_path_factory.mktemp("configs")
    base = (CONFIGS / "uhlrich2022_sub1.toml").read_text()
    paths = []
    for name, strength in (("minMoments", "soleus_l = 1.4"), ("minHJCF", "vasmed_l = 1.5, vaslat_l = 1.5")):
        p = folder / f"calibrated_{name}.toml"
        p.write_text(base + f'\n[calibrated]\nstrength = {{ {strength} }}\nsource = "planted for the test"\n')
        paths.append(p)
    cfgs = [load_config(CONFIGS / "uhlrich2022_sub1.toml")] + [load_config(p) for p in paths]
    study = modes_study(config_labels(cfgs), strides=2, cache=cache_dir)
    out = tmp_path_factory.mktemp("modes3")
    return study, study.report(out).read_text(), json.loads((out / "modes.json").read_text())


def test_three_way_comparison_side_by_side(three_way):
    study, page, numbers = three_way
    labels = list(study.runs)
    assert labels == ["uhlrich2022_sub1", "calibrated_minMoments", "calibrated_minHJCF"]
    s = numbers["configurations"]
    for label in labels:
        assert f"<h2>{label}</h2>" in page and s[label]["n"] == 2
    knee = "walker_knee_l"
    row = ["emg_hybrid", f"{knee} peak 1"] + [page_module.mean_sd(s[k]["contact_peaks_bw"]["emg_hybrid"][knee]["peak1"], "BW")
                                             for k in labels]
    assert _row(*row) in page
    # the calibrated strengths are applied: stronger vasti carry the knee differently in SO
    so = {k: s[k]["contact_peaks_bw"]["static_optimisation"][knee]["peak1"]["mean"] for k in labels}
    assert abs(so["calibrated_minHJCF"] - so["uhlrich2022_sub1"]) > 0.01, so
    across = [t for t in numbers["tests"] if t["across"] == "configurations"]
    assert len(across) == 4 * 4 and all(t["verdict"].startswith("refused: 2 strides") for t in across)
