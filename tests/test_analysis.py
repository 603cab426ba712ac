"""Band metrics on synthetic bands whose answers are known by construction."""
import numpy as np
import pytest

from mcmc_coord.analysis.bands import (Bands, area, band, bandwidth, extremes, grf_peaks, normalise,
                                       relative_area_difference, summarise)
from mcmc_coord.curves import stance_window

PCT = np.linspace(0, 100, 101)


def double_hump():
    return np.exp(-((PCT - 25) / 10) ** 2) + 0.9 * np.exp(-((PCT - 75) / 10) ** 2) + 0.2


def synthetic_bands(S=50):
    """Knee curves ref + k * shape with k in [-1, 1]: width 2 * shape, i.e. 2 BW where shape = 1."""
    shape = double_hump() / double_hump().max()
    k = np.concatenate([[0.0], np.linspace(-1, 1, S - 1)])  # sample 0 = reference
    knee = 3.0 + k[:, None] * shape[None, :]
    hip = 2.0 + 0.5 * k[:, None] * np.ones(101)
    ankle = 1.0 - 0.25 * k[:, None] * np.ones(101)
    weights = np.ones((S, 3))
    weights[np.argmax(k)], weights[np.argmin(k)] = [100, 1, 10], [1, 100, 10]
    force = {"vaslat_l": 100 + 50 * k[:, None] * np.ones(101)}
    return Bands("synthetic", "unconstrained", "l", 700.0, (0.0, 0.6), {"hip": "hip_l", "knee": "knee_l", "ankle": "ankle_l"},
                 np.arange(S), {"hip": hip, "knee": knee, "ankle": ankle}, double_hump(), weights, ("a", "b", "c"),
                 {m: area(v) for m, v in force.items()}), k, shape


def test_stance_window_and_normalisation():
    t = np.linspace(0, 1, 21)
    grf = np.where((np.arange(21) >= 4) & (np.arange(21) <= 14), 700.0, 5.0)
    grf[-1] = 700.0  # a second contact later in the window is not this stance
    assert stance_window(t, grf) == (t[4], t[14])
    curves = np.vstack([2 * t + 1, t ** 0])
    out = normalise(t, curves, (0.2, 0.7), points=11)
    np.testing.assert_allclose(out[0], 2 * np.linspace(0.2, 0.7, 11) + 1)
    with pytest.raises(ValueError, match="no stance"):
        stance_window(t, np.zeros_like(t))


def test_grf_peaks():
    assert grf_peaks(double_hump()) == (25, 75)


def test_band_width_is_two_bw_at_the_peaks_by_construction():
    b, k, shape = synthetic_bands()
    width = bandwidth(b.curves["knee"])
    np.testing.assert_allclose(width, 2 * shape, atol=1e-12)
    assert abs(width[25] - 2.0) < 1e-12
    s = summarise(b)
    assert abs(s["table2_knee_peaks"]["peak1"]["bandwidth"] - 2.0) < 1e-12
    assert abs(s["table2_knee_peaks"]["peak1"]["min"] - 2.0) < 1e-12 and abs(s["table2_knee_peaks"]["peak1"]["max"] - 4.0) < 1e-12
    t3 = s["table3_stance"]
    assert abs(t3["hip"]["mean"] - 1.0) < 1e-12 and abs(t3["hip"]["sd"]) < 1e-12
    assert abs(t3["knee"]["mean"] - (2 * shape).mean()) < 1e-12
    # 10-90 band of k uniform on [-1, 1]: width 1.6 x shape
    np.testing.assert_allclose(bandwidth(b.curves["knee"], (10, 90)), 1.6 * shape, rtol=0.03)


def test_extremes_and_differences_to_the_reference():
    b, k, shape = synthetic_bands()
    lo, hi = extremes(b.curves["knee"])
    assert k[lo] == -1 and k[hi] == 1
    s = summarise(b)
    np.testing.assert_allclose(s["fig6_peak_differences_bw"]["max_minus_ref"], [shape[25], shape[75]])
    np.testing.assert_allclose(s["fig6_peak_differences_bw"]["min_minus_ref"], [-shape[25], -shape[75]])
    assert s["fig9_weights"]["max_knee"] == [100, 1, 10] and s["fig9_weights"]["min_knee"] == [1, 100, 10]
    # hip grows with k: the max-knee strategy is also the max-hip one (0 %), the min-knee one is the min-hip one
    assert abs(s["fig5_cross_joint_pct"]["hip"]["max_knee_vs_band_max"]) < 1e-9
    assert abs(s["fig5_cross_joint_pct"]["hip"]["min_knee_vs_band_min"]) < 1e-9
    # ankle falls with k: min-knee ankle area 1.25 vs band min 0.75 -> +66.7 %
    assert abs(s["fig5_cross_joint_pct"]["ankle"]["min_knee_vs_band_min"] - (1.25 - 0.75) / 0.75 * 100) < 1e-6
    assert abs(s["fig78_knee_muscle_impulse_pct"]["max_knee"]["vaslat_l"] - 50.0) < 1e-9


def test_relative_area_difference_of_known_curves():
    a, c = np.full((2, 101), 2.0), np.vstack([np.full(101, 3.0), np.full(101, 1.0)])
    np.testing.assert_allclose(relative_area_difference(a, c, (25, 75)), [50.0, -50.0])
    assert abs(area(np.ones((1, 101)))[0] - 100.0) < 1e-12


def test_band_percentiles():
    curves = np.arange(11, dtype=float)[:, None] * np.ones((1, 5))
    b = band(curves, reference=3)
    assert b["min"][0] == 0 and b["max"][0] == 10 and b["median"][0] == 5
    assert abs(b["p10"][0] - 1) < 1e-12 and abs(b["p90"][0] - 9) < 1e-12 and b["reference"][0] == 3
