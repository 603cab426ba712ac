"""Where the data lives, and how users get it.

Resolution order for the data root: ``$MCMC_COORD_DATA``; else ``../shared/data`` beside the
project checkout when it exists; else the fetch folder, which ``mcmc-coord data fetch NAME``
(``make data`` in a checkout) fills from the public GitHub sources listed in
``mcmc_coord/datasets.toml`` (package data): the checkout's ``data/``, or for a plain install the
platform's per-user data folder (platformdirs). Nothing is downloaded unless asked: a missing
dataset is an error that names the fetch command. No data file is ever part of the repository.

Path containment lives here too (``ensure_inside``, ``data_path``): every name or relative path
that comes from a configuration or a data file and becomes a path is joined through them, so
``name = "../../x"`` can neither read outside the dataset folder nor write outside a run folder
or cache.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path
from .errors import ConfigError, DataMissingError
from .shipped import config_dir

PROJECT_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = config_dir()  # the shipped configurations: package data, or the checkout's configs/
DATASETS_FILE = Path(__file__).resolve().with_name("datasets.toml")


def data_setting() -> Path | None:
    """The folder ``$MCMC_COORD_DATA`` names (None when unset): the one place it is read. Set
    but empty (an unset shell variable exported) is an error, as for ``$MCMC_COORD_CACHE``."""
    env = os.environ.get("MCMC_COORD_DATA")
    if env is None:
        return None
    if not env.strip():
        raise ConfigError("MCMC_COORD_DATA is set but empty; unset it (data is then looked for in ../shared/data, "
                          "data/ or the fetch folder) or name a folder")
    return Path(env).expanduser()


def default_fetch_root() -> Path:
    """Where ``data fetch`` puts data: the checkout's ``data/`` (the README's workflow), or, for a
    package installed from a wheel (no checkout around it), the platform's per-user data folder
    (``~/.local/share/mcmc_coord/data`` on Linux, honouring ``$XDG_DATA_HOME``) rather than
    site-packages. With ``$MCMC_COORD_DATA`` set, there: the fetched data is where it is looked for."""
    env = data_setting()
    if env is not None:
        return env
    if (PROJECT_ROOT / "pyproject.toml").is_file():
        return PROJECT_ROOT / "data"
    from platformdirs import user_data_path

    return user_data_path("mcmc_coord", appauthor=False) / "data"


def how_to_get(names: list[str] | None = None) -> str:
    """The sentence every data-missing message ends with: what a pip user (or a checkout) runs."""
    what = " ".join(names) if names else "NAME"
    return (f"run `mcmc-coord data fetch {what}` (downloads into {default_fetch_root()}), or set "
            f"MCMC_COORD_DATA to a folder that holds {'/, '.join(names) + '/' if names else 'the datasets'}")


@dataclass(frozen=True)
class SourceFile:
    """One file of a dataset: its path upstream, its path in the dataset folder, its SHA-256."""
    src: str  # path in the repository
    dst: str  # path in the dataset folder
    sha256: str  # expected hash ("" = not checked, e.g. licence texts)


@dataclass(frozen=True)
class DatasetSource:
    """A public dataset: the repository and ref it is fetched from, its licence and files."""
    name: str
    repo: str
    ref: str
    license: str
    description: str
    files: tuple[SourceFile, ...]

    def url(self, f: SourceFile) -> str:
        return f"https://raw.githubusercontent.com/{self.repo}/{self.ref}/{f.src}"


def load_sources(path: Path = DATASETS_FILE) -> dict[str, DatasetSource]:
    """The dataset registry (``mcmc_coord/datasets.toml``) by dataset name."""
    raw = tomllib.loads(path.read_text())
    return {name: DatasetSource(name, e["repo"], e["ref"], e.get("license", ""), e.get("description", ""),
                                tuple(SourceFile(f["src"], f["dst"], f.get("sha256", "")) for f in e["files"]))
            for name, e in raw.get("dataset", {}).items()}


def candidate_roots() -> list[Path]:
    """The data roots looked at, in order: ``$MCMC_COORD_DATA``, ``../shared/data`` (beside a
    checkout), the fetch folder."""
    roots = []
    env = data_setting()
    if env is not None:
        roots.append(env)
    if (PROJECT_ROOT / "pyproject.toml").is_file():  # a checkout beside the shared data folder
        roots.append(PROJECT_ROOT.parent / "shared" / "data")
    roots.append(default_fetch_root())
    return list(dict.fromkeys(roots))


def data_root(required: bool = True) -> Path | None:
    """The first existing data root, in the documented order."""
    root = data_setting()
    if root is not None:
        if not root.is_dir() and required:
            raise DataMissingError(f"$MCMC_COORD_DATA points to {root}, which is not a folder")
        return root
    for root in candidate_roots():
        if root.is_dir() and any(root.iterdir()):
            return root
    if required:
        raise DataMissingError(
            "no data found (looked in: " + ", ".join(str(p) for p in candidate_roots())
            + f"): {how_to_get()}"
        )
    return None


def ensure_inside(root: Path, path: Path, what: str = "") -> Path:
    """``path``, if it lies inside ``root`` (lexically: '..' is resolved, symlinks are not, so a
    data folder that links elsewhere on purpose keeps working); a ConfigError otherwise."""
    root_n, path_n = os.path.normpath(os.path.abspath(root)), os.path.normpath(os.path.abspath(path))
    if os.path.commonpath([root_n, path_n]) != root_n:
        raise ConfigError(f"{what + ': ' if what else ''}refusing to use {path}: it lies outside {root}")
    return Path(path)


def data_path(base: Path, relative: str, what: str = "") -> Path:
    """A configured data file: absolute paths as given, relative ones inside ``base`` (the dataset
    folder). The one place a configured path is joined to the data."""
    if Path(relative).is_absolute():
        return Path(relative)
    try:
        return ensure_inside(base, Path(base) / relative)
    except ConfigError:
        raise ConfigError(f"{what or 'data path'} must be a path inside {base} (or an absolute path), "
                          f"not {relative!r}") from None


def dataset_dir(name: str) -> Path:
    """The folder of dataset ``name`` under the data root (a ``DataMissingError`` naming the fetch command)."""
    root = data_root(required=False)
    if root is None:
        raise DataMissingError(f"dataset '{name}' not found (looked in: "
                               + ", ".join(str(p) for p in candidate_roots()) + f"): {how_to_get([name])}")
    path = ensure_inside(root, root / name, "trial.dataset")
    if not path.is_dir():
        sources = load_sources() if DATASETS_FILE.exists() else {}
        known = ", ".join(sorted(sources)) or "?"
        if sources and name not in sources:  # a typo: fetching it cannot help
            raise DataMissingError(f"unknown dataset(s): {name} (known: {known})")
        raise DataMissingError(
            f"dataset '{name}' is not in {root} (known datasets: {known}): {how_to_get([name])}"
        )
    return path


# --- fetch for users -------------------------------------------------------------------------


def _downloader(download):
    """pooch's own HTTP downloader, or one from ``download(url) -> bytes`` (tests, mirrors)."""
    if download is None:
        return None

    def fetch_into(url, output_file, _pooch):
        data = download(url)
        if hasattr(output_file, "write"):
            output_file.write(data)
        else:
            Path(output_file).write_bytes(data)

    return fetch_into


def fetch_dataset(source: DatasetSource, target: Path, download=None, log=print) -> list[Path]:
    """Download every file of ``source`` into ``target`` with pooch, which checks each against its
    SHA-256 in the registry (``datasets.toml``).

    Files go to a temporary folder that replaces ``target`` only when all of them arrived and
    verified, so an interrupted or failed fetch leaves nothing half-written.
    """
    import pooch

    pooch.get_logger().setLevel("WARNING")  # not a line per file, nor the hash of unhashed licence texts
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{source.name}-", dir=target.parent))
    try:
        written = []
        for f in source.files:
            url = source.url(f)
            out = (tmp / f.dst).resolve()
            if not str(out).startswith(str(tmp.resolve()) + os.sep):
                raise DataMissingError(f"{source.name}: refusing to write outside the dataset folder: {f.dst}")
            try:
                pooch.retrieve(url, known_hash=f"sha256:{f.sha256}" if f.sha256 else None, fname=out.name,
                               path=out.parent, downloader=_downloader(download), progressbar=False)
            except ValueError as exc:  # pooch: the downloaded file's hash is not the registry's
                raise DataMissingError(f"{source.name}: {url} does not match its SHA-256 in mcmc_coord/datasets.toml "
                                       f"(the upstream file changed?): {exc}") from None
            except OSError as exc:  # requests' errors are OSErrors too
                raise DataMissingError(f"{source.name}: download of {url} failed ({exc}); check the network, "
                                       "or set $MCMC_COORD_DATA to a local copy") from None
            written.append(target / f.dst)
            log(f"  {f.dst} ({out.stat().st_size / 1e6:.2f} MB)")
        if target.exists():
            shutil.rmtree(target)
        tmp.rename(target)
        return written
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def fetch(names: list[str] | None = None, root: Path | None = None, log=print, download=None) -> Path:
    """Download the named datasets (all by default) into ``root`` (default: the project's ``data/``)."""
    sources = load_sources()
    names = names or sorted(sources)
    unknown = [n for n in names if n not in sources]
    if unknown:
        raise DataMissingError(f"unknown dataset(s): {', '.join(unknown)} (known: {', '.join(sorted(sources))})")
    root = Path(root) if root else default_fetch_root()
    for name in names:
        if (root / name).is_dir():
            log(f"{name}: already present in {root / name}")
            continue
        src = sources[name]
        log(f"{name}: {len(src.files)} files from github.com/{src.repo}@{src.ref} (license {src.license})")
        fetch_dataset(src, root / name, download=download, log=log)
    return root


# --- a configuration's files ------------------------------------------------------------


if __name__ == "__main__":  # pragma: no cover - `python -m mcmc_coord.datasets`
    print(data_root(required=False) or "no data root", file=sys.stderr)
