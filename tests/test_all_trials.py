"""prepare + run work for every configured trial of the shared datasets."""
import json

import numpy as np
import pytest

from mcmc_coord.cli import main
from mcmc_coord.config import load_config
from mcmc_coord.workflows.run import trial_label
from mcmc_coord.store import read_results, read_weights

from conftest import CONFIGS, trial_configs

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("config", trial_configs(), ids=lambda p: p.stem)
def test_prepare_and_run(config, cache_dir, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", str(config), "--samples", "6", "--chunk-size", "4", "--out", str(out),
                 "--cache", str(cache_dir), "--scheduler", "inline"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    cfg = load_config(config)
    table = read_results(out)
    frames = table["frame"].to_numpy().max() + 1
    assert table.num_rows == 6 * frames
    assert sorted(set(table["sample"].to_numpy())) == list(range(6))
    # docs/guide/optimisation.md: the final Newton step is exact, "so moments are matched to ~1e-12
    # N.m" (the gate, solve.problem.OPTIMAL_MOMENT_NM, is 1e-6); measured with this test's 6 samples:
    # 5.7e-14 .. 4.9e-13 N.m on the 23 other trials, 1.0e-12 and 1.9e-12 on the Uhlrich ageing and
    # scaled-strength variants. Float32 storage keeps such values (relative precision, not absolute).
    # Planted bug caught: forces off by one part in 1e9 (1.5e-7 N.m: inside the gate and the old 1e-4).
    residual = float(table["so_moment_residual"].to_numpy().max())
    print(f"{config.stem}: largest moment residual {residual:.3g} N.m")  # shown with pytest -rP
    assert residual < 1e-11
    jcf = [c for c in table.column_names if c.startswith("jcf_") and c.endswith("_res")]
    assert len(jcf) == 8
    assert all(np.isfinite(table[c].to_numpy()).all() for c in jcf)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"][f"{trial_label(cfg)}/unconstrained"] is True
    weights = read_weights(out)
    w = np.column_stack([weights[c].to_numpy() for c in weights.column_names if c.startswith("w_")])
    assert weights["sample"].to_numpy().tolist() == list(range(6))
    assert (w[0] == 1).all() and set(np.unique(w[1:])) <= {1.0, 10.0, 100.0}


def test_computed_inverse_dynamics_agrees_with_opensim_id_files(data_dir):
    """Our ID (filtered kinematics, InverseDynamicsSolver) vs the ID files OpenSim's tool made."""
    from mcmc_coord.formats import read_storage
    from mcmc_coord.opensim_io.inverse_dynamics import compute_inverse_dynamics, id_moments
    from mcmc_coord.opensim_io.positioned import PositionedModel
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    for subject in ("PA02", "TD05"):
        cfg = load_config(CONFIGS / f"kainz2024_{subject}.toml")
        pm = PositionedModel(prepare_spec(cfg), trial_files(cfg))  # 6 Hz Butterworth kinematics, as the configs say
        assert cfg.trial.ik_lowpass_hz == 6.0 and cfg.model.kinematics != "opensim"
        built = pm.built
        ours = compute_inverse_dynamics(built, pm.kin, pm.rows)
        theirs = id_moments(built.model, read_storage(pm.files.inverse_dynamics), built.coordinates, pm.frame_time)
        for k, c in enumerate(built.coordinates):
            if c.startswith(("hip", "knee", "ankle", "subtalar")):
                rms = np.sqrt(np.mean((ours[:, k] - theirs[:, k]) ** 2))
                assert rms <= 0.03 * np.ptp(theirs[:, k]) + 0.05, (subject, c, rms)
