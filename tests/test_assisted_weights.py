"""The EMG-assisted weight sweep (bench/assisted_weights.py): its picking rule, and that a grid
point's numbers are those the product's ``modes`` computes at those weights."""
import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("assisted_weights", ROOT / "bench" / "assisted_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _point(beta, gamma, moment_rmse, emg_rmse):
    return {"alpha": 1.0, "beta": beta, "gamma": gamma, "moment_rmse_nm_per_kg": moment_rmse, "emg_rmse": emg_rmse}


def test_pick_takes_the_best_emg_tracking_within_the_moment_tolerance(bench):
    so = {"moment_rmse_nm_per_kg": 0.10}
    points = [_point(1, 1, 0.101, 0.080),   # moments like SO, EMG poor
              _point(1, 100, 0.140, 0.030),  # within SO + 0.05: the documented choice
              _point(1, 1e4, 0.151, 0.010),  # best EMG, but moments 0.051 worse than SO's
              _point(10, 100, 0.149, 0.045)]
    chosen = bench.pick(points, so, tolerance=0.05)
    assert (chosen["beta"], chosen["gamma"]) == (1, 100)
    assert chosen["limit_nm_per_kg"] == pytest.approx(0.15)
    # a tie on EMG RMSE goes to the smaller moment RMSE
    tie = bench.pick([_point(1, 1, 0.12, 0.02), _point(2, 2, 0.11, 0.02)], so, tolerance=0.05)
    assert (tie["beta"], tie["gamma"]) == (2, 2)


def test_pick_without_an_eligible_point_takes_the_smallest_moment_error(bench):
    so = {"moment_rmse_nm_per_kg": 0.0}
    chosen = bench.pick([_point(1, 1, 0.3, 0.01), _point(1, 10, 0.2, 0.05)], so, tolerance=0.05)
    assert (chosen["beta"], chosen["gamma"]) == (1, 10)
    assert "no point" in chosen["why"]


@pytest.mark.slow
def test_a_grid_point_measures_what_modes_computes(bench, uhlrich):
    """The sweep at (alpha, beta, gamma) = the product's EMG-assisted metrics with those weights
    in ``[emg]`` (``workflows.modes.modes_on_trial``), on one stride (the configured window)."""
    from conftest import CONFIGS
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.inputs import emg_targets_for
    from mcmc_coord.workflows.modes import modes_on_trial

    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    # the raw EMG (no scale fit, for speed): with it the weights trade moment error against EMG
    alpha, beta, gamma = 1.0, 0.1, 1000.0
    cfg = dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, scale="none", assisted_alpha=alpha,
                                                           assisted_beta=beta, assisted_gamma=gamma))
    product = modes_on_trial(cfg, uhlrich).metrics["emg_assisted"]
    point = bench.point_metrics(uhlrich, emg_targets_for(cfg, uhlrich).values, alpha, beta, gamma)
    moments, exc = product["moments"].values(), product["excitations"].values()
    hip = product["contact_peaks_bw"]["hip_l"]
    expected = {"moment_r2": np.mean([m["r2"] for m in moments]),
                "moment_rmse_nm_per_kg": np.mean([m["rmse_nm_per_kg"] for m in moments]),
                "emg_r2": np.mean([e["r2"] for e in exc]), "emg_rmse": np.mean([e["rmse"] for e in exc]),
                "max_reserve_nm": product["max_reserve_nm"],
                "hip_peak_bw": max(hip["peak1"], hip["peak2"]),
                "knee_window_max_bw": product["peak_contact_bw"]["walker_knee_l"]}
    for key, value in expected.items():
        assert point[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    # the weights matter here: the default point differs, so a swapped or ignored weight is seen
    default = bench.point_metrics(uhlrich, emg_targets_for(cfg, uhlrich).values, 1.0, 1.0, 100.0)
    assert abs(default["emg_rmse"] - point["emg_rmse"]) > 1e-3


def test_the_docs_quote_the_sweep_json():
    """docs/guide/emg-modes.md's assisted-weights numbers are bench/results/assisted_weights.json's
    (planted: a number typed back in by hand, or a sweep rerun without the page)."""
    import json

    d = json.loads((ROOT / "bench" / "results" / "assisted_weights.json").read_text())
    text = (ROOT / "docs" / "guide" / "emg-modes.md").read_text().split("### EMG-assisted weights")[1].split("\n## ")[0]
    text = " ".join(text.split())
    u, m, raw = d["uhlrich"], d["moco"], d["moco_unscaled"]
    for part in (u, m):
        c = part["chosen"]
        assert c["at_grid_edge"] and f"alpha = {c['alpha']:g}, beta = {c['beta']:g}, gamma = {c['gamma']:g}" in text
    ud, uc = u["default_metrics"], u["chosen_metrics"]
    quoted = [f"from {ud['emg_rmse']:.4f} to {uc['emg_rmse']:.4f} (R^2 {ud['emg_r2']:.2f} to {uc['emg_r2']:.2f})",
              f"from {ud['max_reserve_nm']:.2f} to {uc['max_reserve_nm']:.2f} N.m",
              f"from {ud['hip_peak_bw']:.2f} to {uc['hip_peak_bw']:.2f} BW",
              f"{len(u['strides'])} strides",
              f"defaults give a {raw['default_metrics']['hip_peak_bw']:.2f} BW hip peak",
              f"(1, {raw['chosen']['beta']:g}, {raw['chosen']['gamma']:g}) gives {raw['chosen_metrics']['hip_peak_bw']:.2f} BW, "
              f"with a {raw['chosen_metrics']['max_reserve_nm']:.1f} N.m reserve",
              f"defaults give {m['default_metrics']['hip_peak_bw']:.2f} BW (SO: {m['static_optimisation']['hip_peak_bw']:.2f} BW)"]
    for q in quoted:
        assert q in text, q
    worst = max(p["moment_rmse_nm_per_kg"] for part in (u, m) for p in part["points"])
    assert worst < 0.002 and "below 0.002 N.m/kg" in text
    # "only the ratio gamma/beta moves the EMG tracking": equal ratios track within 3 % on the Uhlrich strides
    by = {(p["beta"], p["gamma"]): p["emg_rmse"] for p in u["points"]}
    same = [by[(0.1, 10.0)], by[(1.0, 100.0)], by[(10.0, 1000.0)]]
    assert max(same) / min(same) < 1.03 and "beta 0.1 with gamma 10, 1 with 100 and 10 with 1000 track alike" in text


@pytest.mark.slow
def test_the_sweeps_strides_are_those_of_modes_strides(bench, cache_dir, monkeypatch):
    """The sweep prepares and EMG-scales its strides as ``mcmc-coord modes --strides 2`` does (scales
    fitted on stride 1, used for both): at the default weights its per-stride numbers are the
    product's (planted: the scales fitted per stride, or not at all)."""
    from conftest import CONFIGS
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.modes import modes_study

    monkeypatch.setenv("MCMC_COORD_TEST_CACHE", str(cache_dir))
    monkeypatch.setattr(bench, "GRID", {"alpha": (1.0,), "beta": (1.0,), "gamma": (100.0,)})
    out = bench.sweep("configs/uhlrich2022_sub1.toml", 2, log=lambda m: None)
    study = modes_study({"u": load_config(CONFIGS / "uhlrich2022_sub1.toml")}, strides=2, cache=cache_dir)
    (point,) = out["points"]
    assert out["strides"] == [r.trial for r in study.runs["u"]]
    for row, report in zip(point["per_stride"], study.runs["u"]):
        m = report.metrics["emg_assisted"]
        assert row["emg_rmse"] == pytest.approx(np.mean([e["rmse"] for e in m["excitations"].values()]), rel=1e-12)
        assert row["max_reserve_nm"] == pytest.approx(m["max_reserve_nm"], rel=1e-12)
    so = report.metrics["static_optimisation"]
    assert out["static_optimisation"]["per_stride"][-1]["moment_rmse_nm_per_kg"] == pytest.approx(
        np.mean([v["rmse_nm_per_kg"] for v in so["moments"].values()]), rel=1e-12)
