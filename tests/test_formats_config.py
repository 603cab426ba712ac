"""File readers, configuration parsing and validation, data-root resolution and fetch."""
import hashlib

import numpy as np
import pytest

from mcmc_coord import datasets
from mcmc_coord.config import config_from_dict, load_config
from mcmc_coord.errors import ConfigError, DataFileError, DataMissingError
from mcmc_coord.formats import read_storage, read_table, write_storage

from conftest import trial_configs


def test_storage_roundtrip(tmp_path):
    t = np.linspace(0, 1, 11)
    data = np.column_stack([np.sin(t), np.cos(t)])
    write_storage(tmp_path / "x.sto", t, ["a", "b"], data)
    table = read_storage(tmp_path / "x.sto")
    assert table.labels == ("a", "b") and not table.in_degrees
    np.testing.assert_allclose(table.data, data, rtol=1e-11)
    np.testing.assert_allclose(table.time, t)


def test_reads_the_shipped_formats(data_dir):
    ik = read_storage(data_dir / "uhlrich2022_sub1" / "results_ik.sto")
    assert ik.in_degrees and ik.labels[0] == "pelvis_tilt" and ik.data.shape == (3028, 25)
    moco = read_storage(data_dir / "rajagopal2016_moco" / "coordinates.sto")  # version 3, state paths
    assert moco.labels[0] == "/jointset/ground_pelvis/pelvis_tilt/value" and not moco.in_degrees
    emg = read_storage(data_dir / "uhlrich2022_sub1" / "EMG_allMuscles.sto")  # no version line
    assert emg.has("soleus_l_activation")


def test_malformed_files_are_named(tmp_path):
    (tmp_path / "a.sto").write_text("no header here\n1 2 3\n")
    with pytest.raises(DataFileError, match="endheader"):
        read_storage(tmp_path / "a.sto")
    (tmp_path / "b.sto").write_text("x\nendheader\ntime\ta\tb\n0\t1\n")
    with pytest.raises(DataFileError, match="b.sto"):
        read_storage(tmp_path / "b.sto")
    with pytest.raises(DataFileError, match="not found"):
        read_storage(tmp_path / "missing.sto")
    with pytest.raises(DataFileError, match="unsupported"):
        read_table(tmp_path / "x.xlsx")


def test_csv_table(tmp_path):
    (tmp_path / "m.csv").write_text("time,knee\n0,1.5\n0.5,2.5\n")
    table = read_table(tmp_path / "m.csv")
    assert table.labels == ("knee",)
    np.testing.assert_allclose(table.column("knee"), [1.5, 2.5])
    with pytest.raises(DataFileError, match="no column 'hip'"):
        table.column("hip")


@pytest.mark.parametrize("path", trial_configs(), ids=lambda p: p.stem)
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.trial.dataset in datasets.load_sources()
    assert cfg.trial.leg in ("l", "r")


def test_config_rejects_typos_and_nonsense():
    raw = {"trial": {"dataset": "d", "name": "n", "model": "m", "coordinates": "c", "inverse_dynamics": "i",
                     "grf": "g", "start": 0.0, "end": 1.0, "leg": "l", "external_loads": "x.xml"}}
    config_from_dict(raw, "ok")
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict({**raw, "run": {"sampels": 3}}, "typo")
    with pytest.raises(ConfigError, match="leg must be"):
        config_from_dict({**raw, "trial": {**raw["trial"], "leg": "left"}}, "leg")
    with pytest.raises(ConfigError, match="exactly one of"):
        config_from_dict({**raw, "trial": {**raw["trial"], "external_loads": ""}}, "loads")
    with pytest.raises(ConfigError, match="unknown section"):
        config_from_dict({**raw, "solver": {}}, "section")
    with pytest.raises(ConfigError, match="needs run.weight_file"):
        config_from_dict({**raw, "run": {"sampler": "replay"}}, "replay")


def test_data_root_order(tmp_path, monkeypatch):
    monkeypatch.setenv("MCMC_COORD_DATA", str(tmp_path))
    assert datasets.data_root() == tmp_path
    monkeypatch.setenv("MCMC_COORD_DATA", str(tmp_path / "nope"))
    with pytest.raises(DataMissingError, match="not a folder"):
        datasets.data_root()
    monkeypatch.setenv("MCMC_COORD_DATA", str(tmp_path))
    with pytest.raises(DataMissingError, match="mcmc-coord data fetch uhlrich2022_sub1"):
        datasets.dataset_dir("uhlrich2022_sub1")


def test_every_dataset_file_is_listed_with_its_source(data_dir):
    """mcmc_coord/datasets.toml covers every file the configs use, with matching hashes."""
    sources = datasets.load_sources()
    for name, src in sources.items():
        for f in src.files:
            local = data_dir / name / f.dst
            assert local.is_file(), local
            if f.sha256:
                assert hashlib.sha256(local.read_bytes()).hexdigest() == f.sha256, local


def test_fetch_checks_hashes_and_is_atomic(tmp_path, data_dir):
    src = datasets.load_sources()["uhlrich2022_sub1"]
    by_url = {src.url(f): (data_dir / src.name / f.dst).read_bytes() for f in src.files}
    fetched = datasets.fetch_dataset(src, tmp_path / "ok" / src.name, download=by_url.__getitem__, log=lambda m: None)
    assert len(fetched) == len(src.files)
    assert (tmp_path / "ok" / src.name / "reference_so" / "results_forces.sto").is_file()

    corrupted = dict(by_url)
    first_checked = next(f for f in src.files if f.sha256)
    corrupted[src.url(first_checked)] = b"tampered"
    with pytest.raises(DataMissingError, match="SHA-256"):
        datasets.fetch_dataset(src, tmp_path / "bad" / src.name, download=corrupted.__getitem__, log=lambda m: None)
    assert not (tmp_path / "bad" / src.name).exists()
    assert not any((tmp_path / "bad").iterdir())

    def offline(url):
        raise OSError("network unreachable")

    with pytest.raises(DataMissingError, match="MCMC_COORD_DATA"):
        datasets.fetch_dataset(src, tmp_path / "off" / src.name, download=offline, log=lambda m: None)
