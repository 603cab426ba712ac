"""A plain (non-editable) install works outside the checkout.

Planted bugs this catches: ``datasets.toml`` left out of the wheel's package data (``data fetch``
then fails with FileNotFoundError), or a data folder computed inside site-packages; the shipped
configurations left out of the wheel (drop the package-data line for ``mcmc_coord.configs``, or
the ``package_dir`` mapping in setup.py) or looked for beside site-packages rather than through
importlib.resources (``configs list`` prints nothing, ``diagnosis_configs`` finds no trial); a
missing dataset whose message names only ``make data``.
"""
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT




@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
                   check=True, capture_output=True)
    (path,) = out.glob("mcmc_coord-*.whl")
    return path


def test_wheel_carries_the_dataset_registry(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "mcmc_coord/datasets.toml" in names
    # the dask side is inside the package; no generic top-level "workers" package in site-packages
    assert "mcmc_coord/cluster.py" in names and not any(n.startswith("workers/") for n in names)


def test_wheel_carries_every_shipped_configuration(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = sorted(p.relative_to(ROOT / "configs").as_posix() for p in (ROOT / "configs").rglob("*.toml"))
    assert len(shipped) > 20
    assert [s for s in shipped if f"mcmc_coord/configs/{s}" not in names] == []


def _installed(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    work = tmp_path / "work"  # no checkout around: neither configs/ nor ../shared/data
    work.mkdir()
    env = {"PYTHONPATH": str(target), "HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}
    return target, work, env


def test_installed_package_lists_copies_and_uses_its_configurations(wheel, tmp_path):
    target, work, env = _installed(wheel, tmp_path)
    cli = [sys.executable, "-m", "mcmc_coord.cli"]
    listed = subprocess.run([*cli, "configs", "list"], capture_output=True, text=True, cwd=work, env=env)
    assert listed.returncode == 0, listed.stderr[-2000:]
    assert str(target) in listed.stderr  # the package data, not a checkout's folder
    assert {"uhlrich2022_sub1", "bicer2022_gc5_ss1", "cohorts/kainz_td_vs_pa"} <= set(listed.stdout.split())
    copied = subprocess.run([*cli, "configs", "copy", "uhlrich2022_sub1", "."], capture_output=True, text=True,
                            cwd=work, env=env)
    assert copied.returncode == 0, copied.stderr[-2000:]
    assert (work / "uhlrich2022_sub1.toml").read_bytes() == (ROOT / "configs" / "uhlrich2022_sub1.toml").read_bytes()
    again = subprocess.run([*cli, "configs", "copy", "uhlrich2022_sub1", "."], capture_output=True, text=True,
                           cwd=work, env=env)
    assert again.returncode == 2 and "already exists" in again.stderr and len(again.stderr.splitlines()) == 1
    code = ("import mcmc_coord as mc; from mcmc_coord.api import diagnosis_configs; "
            "from mcmc_coord.datasets import CONFIG_DIR; import pathlib; "
            "cfg = mc.load_config('uhlrich2022_sub1.toml'); "
            "print(len(diagnosis_configs('bicer2022_gc5', 'all')), CONFIG_DIR, cfg.name)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=work, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    count, folder, name = proc.stdout.split()
    assert int(count) == len(list((ROOT / "configs").glob("bicer2022_gc5_*.toml"))) and name == "uhlrich2022_sub1"
    assert folder.startswith(str(target))


def test_installed_package_without_data_says_what_a_pip_user_runs(wheel, tmp_path):
    target, work, env = _installed(wheel, tmp_path)
    cli = [sys.executable, "-m", "mcmc_coord.cli"]
    where = subprocess.run([*cli, "data", "where"], capture_output=True, text=True, cwd=work, env=env)
    assert where.returncode == 1 and where.stdout == ""
    assert "mcmc-coord data fetch" in where.stderr and "MCMC_COORD_DATA" in where.stderr
    assert "make" not in where.stderr
    (work / "cfg.toml").write_bytes((ROOT / "configs" / "uhlrich2022_sub1.toml").read_bytes())
    run = subprocess.run([*cli, "run", "cfg.toml", "--samples", "2", "--out", "r"], capture_output=True, text=True,
                         cwd=work, env=env)
    assert run.returncode == 2, run.stderr[-2000:]
    (line,) = run.stderr.splitlines()
    assert "mcmc-coord data fetch uhlrich2022_sub1" in line and str(tmp_path) in line  # the per-user folder
    assert not (tmp_path / ".local" / "share" / "mcmc_coord" / "data").exists()  # nothing downloaded


def test_installed_package_finds_its_registry_and_a_user_data_folder(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    code = ("import mcmc_coord.datasets as d, pathlib; "
            f"assert pathlib.Path(d.__file__).is_relative_to({str(target)!r}), d.__file__; "
            "print(len(d.load_sources()), d.default_fetch_root())")
    env = {"PYTHONPATH": str(target), "HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    count, root = proc.stdout.split()
    assert int(count) >= 4
    assert root.startswith(str(tmp_path)) and "site-packages" not in root and str(target) not in root
