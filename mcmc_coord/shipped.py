"""The configurations shipped with the package: listed, found and copied.

In a checkout they are the top-level ``configs/`` folder (the one copy, the source of truth); a
wheel carries the same files as the package data ``mcmc_coord/configs`` (``setup.py`` maps the
folder), found through importlib.resources. A shipped configuration is named by its path inside
that folder without ``.toml``: ``uhlrich2022_sub1``, ``cohorts/kainz_td_vs_pa``.
"""
from __future__ import annotations

import shutil
from importlib.resources import files
from pathlib import Path

from .errors import ConfigError

CHECKOUT_CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def config_dir() -> Path:
    """The folder of the shipped configurations: the installed package data, else the checkout's
    ``configs/`` (an editable install or ``PYTHONPATH`` on a checkout has no package copy)."""
    packaged = files("mcmc_coord").joinpath("configs")
    if packaged.is_dir() and any(packaged.joinpath(p.name).is_file() for p in packaged.iterdir()):
        return Path(str(packaged))
    return CHECKOUT_CONFIGS


def list_configs(root: Path | None = None) -> list[str]:
    """The shipped configurations' names, trials first, then cohorts."""
    root = Path(root) if root is not None else config_dir()
    trials = sorted(p.stem for p in root.glob("*.toml"))
    cohorts = sorted(f"cohorts/{p.stem}" for p in (root / "cohorts").glob("*.toml"))
    return trials + cohorts


def config_path(name: str, root: Path | None = None) -> Path:
    """The file of shipped configuration ``name`` (``.toml`` optional); a ConfigError naming the
    known ones otherwise."""
    root = Path(root) if root is not None else config_dir()
    stem = name[:-5] if name.endswith(".toml") else name
    known = list_configs(root)
    if stem not in known:
        raise ConfigError(f"no shipped configuration {name!r}; `mcmc-coord configs list` shows the "
                          f"{len(known)} there are")
    return root / f"{stem}.toml"


def copy_config(name: str, dest: Path, force: bool = False, root: Path | None = None) -> Path:
    """Copy shipped configuration ``name`` to ``dest`` (a folder, or a file name); returns the
    written file. An existing file is kept unless ``force``: a user's edited copy is never lost."""
    src = config_path(name, root)
    dest = Path(dest)
    target = dest / src.name if dest.is_dir() or dest.suffix != ".toml" else dest
    if target.exists() and not force:
        raise ConfigError(f"{target} already exists; remove it, copy to another folder, or add --force")
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, target)
    return target
