"""The prepared-trial cache: one folder per (extraction settings, input files, code and library versions).

A folder's name carries the first 16 hex digits of a hash over the settings the extraction reads
(``PrepareSpec.key``), the SHA-256 of every file it reads (``TrialFiles.digests``) and
``versions()``, which includes a digest of the extraction code itself, so any change to inputs,
OpenSim, numpy/scipy or this package's extraction leads to a new folder instead of a stale hit,
and a change the extraction never reads (reserve weight, EMG, sampler) reuses the folder. Entries are written to a
``.partial`` folder and renamed, so a killed prepare never leaves a half-written entry.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from .._version import __version__
from ..datasets import ensure_inside
from ..digests import stable_hash
from ..errors import ConfigError
from ..specs import PrepareSpec, TrialFiles
from ..trial import FORMAT_VERSION, PreparedTrial, PreparedTrialError

#: the modules whose code decides the prepared arrays; the yardstick and withheld-data modules
#: (reference_tools.py, withheld.py) do not extract, so editing them keeps every cache entry valid
EXTRACTION_FILES = ("__init__.py", "cache.py", "coupled.py", "inputs.py", "inverse_dynamics.py", "kinematics.py",
                    "lengths.py", "model.py", "muscle_tables.py", "positioned.py", "prepare.py", "reactions.py")
SHARED_FILES = ("trial.py", "formats.py", "strides.py")


def versions() -> dict[str, str]:
    import scipy

    return {"mcmc_coord": __version__, "opensim": opensim_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "python": sys.version.split()[0], "trial_format": str(FORMAT_VERSION),
            "extraction_code": code_digest()}


def opensim_version() -> str:
    """The installed OpenSim, read without importing it (the import takes about 2 s, and a run
    whose trial is in the cache needs nothing else of OpenSim): the package's version and a digest
    of its installed-file record, which lists every file's SHA-256 (the libraries' too), so another
    build of the same version is another key. Without such a record (a conda or source install),
    OpenSim's own ``GetVersion()`` (build date and commit), importing it."""
    from importlib import metadata

    try:
        dist = metadata.distribution("opensim")
        record = dist.read_text("RECORD")
    except metadata.PackageNotFoundError:
        record = None
    if record:
        return f"{dist.version}+record.{hashlib.sha256(_installed_files(record).encode()).hexdigest()[:16]}"
    import opensim

    return opensim.GetVersion()


def _installed_files(record: str) -> str:
    """The lines of a ``RECORD`` that name the distribution's own files (beside the package in
    site-packages). The console scripts pip writes outside it (``../../../bin/...``) start with
    the shebang of the environment they were installed into, so with them every venv, even of one
    wheel, had its own keys and prepared every trial again."""
    return "\n".join(line for line in record.splitlines() if not line.startswith("../"))


def code_digest() -> str:
    """Hash of the extraction code, so a changed extraction never reuses an old cache entry."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in [here / n for n in EXTRACTION_FILES] + [here.parent / n for n in SHARED_FILES]:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$MCMC_COORD_CACHE``, else ``./cache``; set but empty is an error, not the current folder."""
    return cache_setting() or Path.cwd() / "cache"


def cache_setting() -> Path | None:
    """The folder ``$MCMC_COORD_CACHE`` names (None when unset)."""
    env = os.environ.get("MCMC_COORD_CACHE")
    if env is None:
        return None
    if not env.strip():
        raise ConfigError("MCMC_COORD_CACHE is set but empty; unset it (the cache is then ./cache) or name a folder")
    return Path(env)


def cache_key(spec: PrepareSpec, files: TrialFiles) -> str:
    return stable_hash({"spec": spec.key(), "inputs": files.digests(), "versions": versions()})


def entry(spec: PrepareSpec, key: str, cache: Path | None = None) -> Path:
    """The cache folder of a trial with this key (checked to lie inside the cache: it may be replaced)."""
    base = Path(cache or cache_root()) / "prepared"
    folder = base / f"{spec.dataset}-{spec.trial}-{key[:16]}"
    ensure_inside(base, folder, "trial name")
    return folder


def load(folder: Path, log) -> PreparedTrial | None:
    """The cached trial, or None when there is none or it is unusable (then it is prepared again)."""
    if not (folder / "trial.json").is_file():
        return None
    try:
        trial = PreparedTrial.load(folder)
    except PreparedTrialError as exc:
        log(f"cached trial unusable ({exc}); preparing again")
        return None
    for w in trial.meta.get("warnings", []):  # said again on every use, not only when extracted
        log(f"warning: {w}")
    return trial


def store(trial: PreparedTrial, spec: PrepareSpec, files: TrialFiles, folder: Path) -> None:
    tmp = folder.with_name(folder.name + ".partial")
    trial.save(tmp)
    # what the entry was extracted from, for a reader (the key is made from the same values)
    (tmp / "spec.json").write_text(json.dumps({"spec": spec.to_dict(), "files": files.to_dict()}, indent=1,
                                              default=str))
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
