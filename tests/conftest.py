"""Shared fixtures. Data-dependent tests read the public datasets from the data root
(``$MCMC_COORD_DATA``, else ``../shared/data``, else ``data/``); without data they fail with
the command that fetches it, rather than silently skipping."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mcmc_coord.config import load_config
from mcmc_coord.datasets import data_root

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def trial_configs() -> list[Path]:
    return sorted(p for p in CONFIGS.glob("*.toml") if p.name != "datasets.toml")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    root = data_root(required=False)
    if root is None:
        pytest.fail("no data root: run `make data` (or set $MCMC_COORD_DATA)")
    return root


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    """One prepare cache for the whole session (each trial runs OpenSim once)."""
    env = os.environ.get("MCMC_COORD_TEST_CACHE")
    return Path(env) if env else tmp_path_factory.mktemp("prepared")


@pytest.fixture(scope="session")
def prepared(cache_dir, data_dir):
    """prepared(config_name) -> PreparedTrial, cached across tests."""
    from mcmc_coord.workflows.prepare import prepare

    done = {}

    def get(name: str):
        if name not in done:
            done[name] = prepare(load_config(CONFIGS / f"{name}.toml"), cache=cache_dir)[0]
        return done[name]

    return get


@pytest.fixture(scope="session")
def uhlrich(prepared):
    return prepared("uhlrich2022_sub1")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
