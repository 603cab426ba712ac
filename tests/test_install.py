"""A plain (non-editable) install works outside the checkout.

Planted bugs this catches: ``datasets.toml`` left out of the wheel's package data (``data fetch``
then fails with FileNotFoundError), or a data folder computed inside site-packages.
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
    assert any(n.startswith("workers/") for n in names)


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
