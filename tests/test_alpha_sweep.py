"""``mcmc-coord alpha-sweep``: the contact term's weight swept against a measurement (Amiri and Bull
2022's sensitivity analysis of alpha), its table and figure."""
import csv
import json

import numpy as np
import pytest

from mcmc_coord.conditions import SolverConditions
from mcmc_coord.errors import ConfigError
from mcmc_coord.metrics import VALIDATION_METRICS, validation_metrics
from mcmc_coord.solve import ContactTerm, SOProblem, simulate
from mcmc_coord.workflows.alpha_sweep import parse_alphas, sweep_alphas

from conftest import CONFIGS
from synthetic import synthetic_trial


def knee_force(trial, alpha, joint="knee_l"):
    contact = ContactTerm(joint, "squared", alpha) if alpha > 0 else None
    sim = simulate(trial, SOProblem(np.ones((1, trial.n_muscles)), contact=contact))
    return sim.loads.resultant[0, :, trial.joints.index("knee_l")]


def test_parse_alphas():
    assert parse_alphas("1, 0,0.5,1") == (0.0, 0.5, 1.0)
    for bad in ("", "a,1", "-1", "1,inf"):
        with pytest.raises(ConfigError, match="--alphas"):
            parse_alphas(bad)


def test_the_sweep_finds_the_alpha_that_made_the_measurement(tmp_path):
    """Measured = the knee force the alpha = 1 problem predicts (squared form: an exact QP): at
    alpha 1 every error is 0 and both R^2 are 1, elsewhere the RMSE is not; alpha 0 is plain SO;
    the penalised peak never rises with alpha (a penalty's monotonicity, frame by frame); every
    solve is certified optimal. Planted bugs: alpha ignored (every row the plain-SO one); the term
    on the other leg's knee; the rows' metrics from another alpha's curve."""
    trial = synthetic_trial(frames=12, seed=3)
    measured = knee_force(trial, 1.0)
    sweep = sweep_alphas(trial, SolverConditions(), {"knee": measured}, (4.0, 0.0, 1.0), "knee", "squared",
                         log=lambda msg: None)
    rows = {r["alpha"]: r for r in sweep.rows}
    assert list(rows) == [0.0, 1.0, 4.0] and sweep.contact_joint == "knee_l"
    assert all(r["solver_optimal"] for r in sweep.rows)
    exact = rows[1.0]
    assert exact["rmse_pct_bw"] == pytest.approx(0.0, abs=1e-6)
    assert exact["r2_determination"] == pytest.approx(1.0) and exact["r2_correlation"] == pytest.approx(1.0)
    assert all(exact[n] == pytest.approx(0.0, abs=1e-6) for n in VALIDATION_METRICS if n.startswith("peak"))
    assert rows[0.0]["rmse_pct_bw"] > 1.0 and rows[4.0]["rmse_pct_bw"] > 1e-3
    grf, pct = trial.grf_vertical[:, 0], (trial.time - trial.time[0]) / (trial.time[-1] - trial.time[0]) * 100
    plain = validation_metrics(measured, knee_force(trial, 0.0), trial.body_weight_n, pct, grf)
    assert {n: rows[0.0][n] for n in VALIDATION_METRICS} == pytest.approx(plain)
    peaks = [rows[a]["contact_peak_bw"] for a in (0.0, 1.0, 4.0)]
    assert peaks[0] >= peaks[1] - 1e-9 >= peaks[2] - 2e-9 and peaks[0] > peaks[2]
    np.testing.assert_allclose(sweep.predicted["knee"][1], measured, rtol=1e-9)

    paths = sweep.write(tmp_path)
    assert {p.name for p in paths} == {"alpha_sweep.csv", "alpha_sweep.json", "alpha_sweep.svg", "alpha_sweep.pdf"}
    table = list(csv.reader((tmp_path / "alpha_sweep.csv").open()))
    assert table[0][:3] == ["alpha", "joint", "rmse_pct_bw [% BW]"] and "contact_peak_bw [BW]" in table[0]
    assert len(table) == 4 and [float(r[0]) for r in table[1:]] == [0.0, 1.0, 4.0]
    doc = json.loads((tmp_path / "alpha_sweep.json").read_text())
    assert doc["columns"]["r2_correlation"]["label"] == "R^2, squared Pearson correlation"
    assert doc["columns"]["max_reserve_nm"]["unit"] == "N.m" and doc["alphas"] == [0.0, 1.0, 4.0]
    assert doc["objective"] == "sum w a^2 + alpha |F_knee_l|^2 / BW^2"


def test_the_sweep_keeps_the_selected_metrics_only():
    trial = synthetic_trial(frames=12, seed=3)
    sweep = sweep_alphas(trial, SolverConditions(), {"knee": knee_force(trial, 1.0)}, (0.0,), "knee", "squared",
                         metrics=("r2_correlation",), log=lambda msg: None)
    assert set(sweep.rows[0]) == {"alpha", "joint", "r2_correlation", "contact_peak_bw", "max_reserve_nm",
                                  "silenced_muscles", "solver_optimal"}
    assert list(sweep.to_dict()["columns"]) == ["alpha", "joint", "contact_peak_bw", "max_reserve_nm",
                                                "silenced_muscles", "solver_optimal", "r2_correlation"]


def test_alpha_sweep_refuses_bad_input_with_one_line(capsys, tmp_path):
    from mcmc_coord.cli import main

    base = ["alpha-sweep", str(CONFIGS / "bicer2022_gc5_ss1.toml"), "--measured", "eTibia_data.mat",
            "--out", str(tmp_path)]
    for extra, message in ((["--alphas", "0,x"], "--alphas"), (["--alphas", "0,1", "--metrics", "r2"], "unknown metric")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_alpha_sweep_on_a_gc5_trial(tmp_path, cache_dir, data_dir):
    """GC5 ss1 against its eTibia knee force: the knee term lowers the knee's stance peak and,
    on this trial, the RMSE (plain SO overestimates the second peak)."""
    from mcmc_coord.cli import main

    code = main(["alpha-sweep", str(CONFIGS / "bicer2022_gc5_ss1.toml"), "--alphas", "0,1", "--joint", "knee",
                 "--measured", "eTibia_data.mat", "--out", str(tmp_path), "--cache", str(cache_dir), "-q"])
    assert code == 0
    doc = json.loads((tmp_path / "alpha_sweep.json").read_text())
    plain, penalised = (r for r in doc["rows"] if r["joint"] == "knee")
    assert (plain["alpha"], penalised["alpha"]) == (0.0, 1.0)
    # eTibia also holds the compartments: each scored against the analysed knee's two-point split
    split = [r for r in doc["rows"] if r["joint"] in ("knee_medial", "knee_lateral")]
    assert sorted((r["alpha"], r["joint"]) for r in split) == [(0.0, "knee_lateral"), (0.0, "knee_medial"),
                                                               (1.0, "knee_lateral"), (1.0, "knee_medial")]
    assert all(0 < r["rmse_pct_bw"] < plain["rmse_pct_bw"] for r in split if r["alpha"] == 0.0)
    assert penalised["contact_peak_bw"] < plain["contact_peak_bw"]
    assert penalised["rmse_pct_bw"] < plain["rmse_pct_bw"]
    assert plain["solver_optimal"] and penalised["solver_optimal"]
    assert (tmp_path / "figures" / "alpha_sweep.svg").is_file()
