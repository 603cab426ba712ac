"""The contact-force paper's validation metrics (Amiri and Bull 2022, section 2.5) on hand-computed
curves, their selection and labels, and the diagnosis' use of them (one place: ``metrics``)."""
import numpy as np
import pytest

from mcmc_coord.errors import ConfigError
from mcmc_coord.metrics import METRIC_SETS, VALIDATION_METRICS, select_metrics, validation_metrics

# 7 points, 10 % of the cycle apart; the GRF peaks at points 1 and 5 put the peak windows at 0-2 and 4-6
PCT = np.arange(7) * 10.0
GRF = np.array([100, 800, 500, 300, 500, 800, 100.0])
MEASURED = np.array([0, 3, 1, 0, 2, 5, 1.0])  # peaks 3 (point 1) and 5 (point 5)
PREDICTED = np.array([0, 1, 2, 0, 6, 5, 1.0])  # peaks 2 (point 2: low, late) and 6 (point 4: high, early)
BW = 2.0


def test_validation_metrics_of_a_hand_computed_pair():
    """By hand: differences 0,-2,1,0,4,0,0 -> RMSE sqrt(21/7) = sqrt(3), / BW 2 = 86.6 % BW;
    SS_tot = 40 - 12^2/7 = 136/7 -> R^2 = 1 - 21 / (136/7) = -11/136; Pearson: S_xy = 43 - 12 * 15/7
    = 121/7, S_yy = 67 - 15^2/7 = 244/7 -> r^2 = 121^2 / (136 * 244). Peak 1: 2 vs 3, one point late:
    -33.3 % signed, 33.3 % absolute, +10 % cycle; peak 2: 6 vs 5, one point early: +20 %, -10 % cycle.
    Planted bugs this catches: the R^2 definitions swapped; absolute and signed errors swapped (or the
    signed one taken as measured - model); timing in points, not % of the cycle; RMSE not divided by
    BW; the magnitude error normalised to the predicted peak (-50 %), not the measured one."""
    m = validation_metrics(MEASURED, PREDICTED, BW, PCT, GRF)
    assert list(m) == list(VALIDATION_METRICS)
    assert m["rmse_pct_bw"] == pytest.approx(np.sqrt(3.0) / 2 * 100)
    assert m["r2_determination"] == pytest.approx(-11 / 136)
    assert m["r2_correlation"] == pytest.approx(121 ** 2 / (136 * 244))
    assert m["peak1_magnitude_error_pct"] == pytest.approx(-100 / 3)
    assert m["peak1_magnitude_abs_error_pct"] == pytest.approx(100 / 3)
    assert m["peak1_timing_error_pct_cycle"] == pytest.approx(10.0)
    assert m["peak1_timing_abs_error_pct_cycle"] == pytest.approx(10.0)
    assert m["peak2_magnitude_error_pct"] == pytest.approx(20.0)
    assert m["peak2_magnitude_abs_error_pct"] == pytest.approx(20.0)
    assert m["peak2_timing_error_pct_cycle"] == pytest.approx(-10.0)
    assert m["peak2_timing_abs_error_pct_cycle"] == pytest.approx(10.0)
    perfect = validation_metrics(MEASURED, MEASURED, BW, PCT, GRF)
    assert perfect["r2_determination"] == perfect["r2_correlation"] == pytest.approx(1.0)
    assert all(perfect[n] == 0 for n in VALIDATION_METRICS if n.startswith(("rmse", "peak")))
    # an offset prediction keeps the shape (Pearson 1) but not the variance explained (1 - 7 * 7/136)
    shifted = validation_metrics(MEASURED, MEASURED + 1, BW, PCT, GRF)
    assert shifted["r2_correlation"] == pytest.approx(1.0) and shifted["r2_determination"] == pytest.approx(1 - 49 / 136)


def test_metric_selection_and_labels():
    """Names and sets select in report order, once each; an unknown name fails with the valid ones.
    Every metric has a label and a unit. Planted bug: the paper's set holding the signed errors."""
    assert select_metrics(None) == select_metrics("all") == tuple(VALIDATION_METRICS)
    assert select_metrics("r2_correlation,rmse_pct_bw,r2_correlation") == ("rmse_pct_bw", "r2_correlation")
    paper = select_metrics("paper")
    assert paper == ("rmse_pct_bw", "r2_determination", "r2_correlation", "peak1_magnitude_abs_error_pct",
                     "peak1_timing_abs_error_pct_cycle", "peak2_magnitude_abs_error_pct",
                     "peak2_timing_abs_error_pct_cycle")
    assert set(METRIC_SETS["signed"]) == {"rmse_pct_bw", "peak1_magnitude_error_pct", "peak1_timing_error_pct_cycle",
                                          "peak2_magnitude_error_pct", "peak2_timing_error_pct_cycle"}
    with pytest.raises(ConfigError, match="unknown metric 'r2'.*paper.*r2_determination"):
        select_metrics("r2")
    assert all(label and unit for label, unit in VALIDATION_METRICS.values())
    m = validation_metrics(MEASURED, PREDICTED, BW, PCT, GRF, names=select_metrics("signed"))
    assert list(m) == list(METRIC_SETS["signed"])


def test_the_diagnosis_reports_the_validation_metrics_selected_and_labelled(tmp_path):
    """``gap_metrics`` (the diagnosis' per-trial numbers) carries ``validation_metrics`` itself; the
    report's selection keeps only the chosen metrics in ``where`` and the held-out tables and labels
    them; the page shows the labels. Planted bugs: gap_metrics' R^2 not the determination one; the
    selection leaving unselected metrics in ``where``."""
    from mcmc_coord.diagnosis.gap import gap_metrics
    from mcmc_coord.report.diagnosis import build_diagnosis, select_metrics as select_in_result

    g = gap_metrics(PREDICTED * 100, MEASURED * 100, BW * 100, PCT, GRF)
    assert g["validation"] == pytest.approx(validation_metrics(MEASURED, PREDICTED, BW, PCT, GRF))
    assert g["r2"] == g["validation"]["r2_determination"] and g["rmse_bw"] == pytest.approx(np.sqrt(3.0) / 2)
    assert [p["magnitude_error_pct"] for p in g["peaks"]] == pytest.approx([-100 / 3, 20.0])
    where = [{"trial": "t1", "joint": "knee", "metric": n, "value": v, "phase_pct": None} for n, v in g["validation"].items()]
    where.append({"trial": "t1", "joint": "knee", "metric": "inside_band_fraction", "value": 0.5, "phase_pct": "all"})
    result = {"trials": ["t1"], "gap_metric": "rmse", "verdict": "none", "verdict_params": {}, "where": where,
              "held_out_best_physical": [{"trial": "t1", "effect": "e", "params": [1.0],
                                          "before": {"knee": g}, "after": {"knee": g}}]}
    chosen = select_in_result(result, ("r2_correlation", "peak1_timing_abs_error_pct_cycle"))
    assert [w["metric"] for w in chosen["where"]] == ["r2_correlation", "peak1_timing_abs_error_pct_cycle",
                                                      "inside_band_fraction"]
    assert list(chosen["held_out_best_physical"][0]["after"]["knee"]["validation"]) == [
        "r2_correlation", "peak1_timing_abs_error_pct_cycle"]
    assert chosen["metrics"]["r2_correlation"] == {"label": "R^2, squared Pearson correlation", "unit": "dimensionless"}
    assert len(result["where"]) == len(VALIDATION_METRICS) + 1  # the input is left as it was
    page = build_diagnosis(chosen, tmp_path / "d.html").read_text()
    assert "R^2, squared Pearson correlation" in page and "peak 1 timing error, absolute" in page
    assert "coefficient of determination" not in page


def test_diagnose_refuses_an_unknown_metric_with_one_line(capsys):
    from mcmc_coord.cli import main

    code = main(["diagnose", "--dataset", "bicer2022_gc5", "--trial", "GC5_ss1", "--measured", "eTibia_data.mat",
                 "--metrics", "paper,r2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "unknown metric 'r2'" in err[0]
