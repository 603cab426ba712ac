"""Bad input fails before any work with a message that names the problem, and leaves nothing."""
import shutil
import tomllib

import pytest

from mcmc_coord.cli import main
from mcmc_coord.config import config_from_dict
from mcmc_coord.errors import ConfigError, McmcCoordError
from mcmc_coord.workflows.prepare import prepare

from conftest import CONFIGS

pytestmark = pytest.mark.slow


def base_raw():
    return tomllib.loads((CONFIGS / "uhlrich2022_sub1.toml").read_text())


def write_config(tmp_path, raw, name="bad.toml"):
    import json

    def toml_value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(toml_value(x) for x in v) + "]"
        return repr(v)

    lines = [f'name = {toml_value(raw.get("name", "bad"))}']
    for section in ("trial", "model", "reserves", "reactions", "run"):
        if section not in raw:
            continue
        lines.append(f"[{section}]")
        for k, v in raw[section].items():
            if k != "external_forces":
                lines.append(f"{k} = {toml_value(v)}")
        for force in raw[section].get("external_forces", []) if section == "trial" else []:
            lines.append("[[trial.external_forces]]")
            lines += [f"{k} = {toml_value(v)}" for k, v in force.items()]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def copy_data(tmp_path, data_dir):
    root = tmp_path / "data"
    shutil.copytree(data_dir / "uhlrich2022_sub1", root / "uhlrich2022_sub1")
    return root


def expect_failure(capsys, tmp_path, raw, message, monkeypatch, data_root=None, prepared_ok=False):
    if data_root is not None:
        monkeypatch.setenv("MCMC_COORD_DATA", str(data_root))
    cache, out = tmp_path / "cache", tmp_path / "run"
    code = main(["run", str(write_config(tmp_path, raw)), "--samples", "4", "--out", str(out),
                 "--cache", str(cache), "--scheduler", "inline"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err, err
    assert not out.exists(), "a failed run must not leave a run folder"
    if not prepared_ok:
        assert not any(cache.glob("prepared/*")), "a failed prepare must not leave a cache entry"
    assert not any(cache.glob("prepared/*.partial")), "no half-written cache entry"


def test_missing_file(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["trial"]["inverse_dynamics"] = "no_such_id.sto"
    expect_failure(capsys, tmp_path, raw, "inverse_dynamics file not found", monkeypatch)


def test_unknown_config_key(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["model"]["tendons"] = "rigid"
    expect_failure(capsys, tmp_path, raw, "unknown key(s): tendons", monkeypatch)


def test_unknown_coordinate_and_joint_names(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["model"]["skip_coordinates"] = ["knee_angle_r_beta", "knee_angel_l"]
    expect_failure(capsys, tmp_path, raw, "unknown coordinate(s): knee_angel_l", monkeypatch)
    raw = base_raw()
    raw["reactions"] = {"joints": ["hip_l", "kne_l"]}
    expect_failure(capsys, tmp_path, raw, "unknown joint(s): kne_l", monkeypatch)


def test_unknown_grf_column(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["trial"]["external_forces"][1]["force_identifier"] = "9_ground_force_v"
    expect_failure(capsys, tmp_path, raw, "9_ground_force_vy", monkeypatch)


def test_window_outside_the_data(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["trial"]["start"], raw["trial"]["end"] = 60.0, 61.0
    expect_failure(capsys, tmp_path, raw, "lies outside the data", monkeypatch)


def test_empty_window_and_bad_sample_count(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["trial"]["end"] = raw["trial"]["start"]
    expect_failure(capsys, tmp_path, raw, "window is empty", monkeypatch)
    with pytest.raises(ConfigError, match="samples must be at least 1"):
        raw = base_raw()
        raw["run"]["samples"] = 0
        config_from_dict(raw, "x")


def test_nan_frames(capsys, tmp_path, copy_data, monkeypatch):
    ik = copy_data / "uhlrich2022_sub1" / "results_ik.sto"
    lines = ik.read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line.strip().startswith("11.00000000"))
    cells = lines[row].split("\t")
    cells[1 + 14] = "NaN"  # column 14 after time: hip_flexion_l
    lines[row] = "\t".join(cells)
    ik.write_text("\n".join(lines) + "\n")
    expect_failure(capsys, tmp_path, base_raw(), "NaN or infinite values in coordinate(s) hip_flexion_l (first at t=11.0000 s)", monkeypatch,
                   data_root=copy_data)


def test_unknown_muscle_in_weight_file(capsys, tmp_path, data_dir, monkeypatch):
    weights = tmp_path / "weights.csv"
    names = ["soleus_l", "no_such_muscle_l"]
    weights.write_text(",".join(names) + "\n1,10\n")
    raw = base_raw()
    raw["run"].update({"sampler": "replay", "weight_file": str(weights)})
    # the trial itself is fine (and stays cached); the run must not start
    expect_failure(capsys, tmp_path, raw, "weight file muscles do not match", monkeypatch, prepared_ok=True)


def test_missing_dataset_names_the_fetch_command(tmp_path, monkeypatch):
    monkeypatch.setenv("MCMC_COORD_DATA", str(tmp_path / "empty"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(McmcCoordError, match="mcmc-coord data fetch uhlrich2022_sub1"):
        prepare(config_from_dict(base_raw(), "x"), cache=tmp_path / "cache")


def test_unknown_dataset(capsys, tmp_path, monkeypatch):
    raw = base_raw()
    raw["trial"]["dataset"] = "no_such_dataset"
    expect_failure(capsys, tmp_path, raw, "unknown dataset(s): no_such_dataset", monkeypatch)
