"""The prepared-trial cache key depends on what the OpenSim extraction reads, and on nothing else.

Settings only a solve reads (``reserves.weight``, the EMG file and ``[emg]`` settings) must reuse
the cached extraction; a changed model file or extraction setting must make one new extraction.
OpenSim itself is replaced by a counting stand-in (the real extraction is covered against OpenSim
in test_prepare_opensim.py), so the real key, cache folders and storage are exercised in seconds.
"""
import dataclasses
import shutil
import tomllib
from pathlib import Path

import pytest

from mcmc_coord.config import config_from_dict

from conftest import CONFIGS
from synthetic import synthetic_trial

FILES = ("Rajagopal_scaled_Sub1_gasAvoid.osim", "results_ik.sto", "results_id.sto", "walking_baseline1_forces.mot",
         "EMG_allMuscles.sto")


@pytest.fixture
def world(tmp_path, data_dir, monkeypatch):
    """A writable copy of the Uhlrich trial's files, its configuration, and a counter of extractions."""
    import mcmc_coord.opensim_io.prepare as adapter

    root = tmp_path / "data"
    (root / "uhlrich2022_sub1").mkdir(parents=True)
    for name in FILES:  # copyfile: the shared data is read-only, the copies must not be
        shutil.copyfile(data_dir / "uhlrich2022_sub1" / name, root / "uhlrich2022_sub1" / name)
    raw = tomllib.loads((CONFIGS / "uhlrich2022_sub1.toml").read_text())
    calls = []

    def counting_extraction(spec, files, log=None):
        calls.append(spec)
        return synthetic_trial()

    monkeypatch.setattr(adapter, "extract_trial", counting_extraction)
    return root, raw, calls


def _prepare(raw, root, cache):
    from mcmc_coord.workflows.prepare import prepare

    return prepare(config_from_dict(raw, "cache-key-test"), cache=cache, data_root=root)


def _entries(cache):
    return sorted(p.name for p in (cache / "prepared").iterdir())


def test_solve_settings_and_emg_reuse_the_extraction_and_the_model_does_not(world, tmp_path):
    root, raw, calls = world
    cache = tmp_path / "cache"
    _, first = _prepare(raw, root, cache)
    assert len(calls) == 1 and _entries(cache) == [first.name]

    raw["reserves"]["weight"] = 7.5  # solve-time only
    assert _prepare(raw, root, cache)[1] == first
    emg = root / "uhlrich2022_sub1" / "EMG_allMuscles.sto"
    emg.write_text(emg.read_text().replace("0.030772", "0.530772"))  # the measured EMG changed
    assert _prepare(raw, root, cache)[1] == first
    shutil.copyfile(emg, emg.with_name("EMG_other.sto"))
    raw["trial"]["emg"] = "EMG_other.sto"  # another EMG file
    raw["emg"]["tolerance"], raw["emg"]["lowpass_hz"] = 0.05, 4.0  # and [emg] settings
    raw["run"]["samples"], raw["run"]["sampler"] = 100, "mcmc"
    assert _prepare(raw, root, cache)[1] == first
    assert len(calls) == 1 and _entries(cache) == [first.name]

    model = root / "uhlrich2022_sub1" / "Rajagopal_scaled_Sub1_gasAvoid.osim"
    text = model.read_text()
    i = text.index("<max_isometric_force>") + len("<max_isometric_force>")
    j = text.index("<", i)
    model.write_text(text[:i] + str(float(text[i:j]) * 0.9) + text[j:])  # one muscle 10 % weaker
    _, second = _prepare(raw, root, cache)
    assert len(calls) == 2 and second != first and _entries(cache) == sorted([first.name, second.name])
    assert _prepare(raw, root, cache)[1] == second and len(calls) == 2  # and that one is cached in turn


@pytest.mark.parametrize("section, key, value", [("model", "activation_grid", 24), ("reserves", "ipsilateral_strength", 2.0),
                                                 ("reactions", "expressed_in", "ground"), ("trial", "ik_lowpass_hz", 8.0)])
def test_every_extraction_setting_is_in_the_key(world, tmp_path, section, key, value):
    root, raw, calls = world
    cache = tmp_path / "cache"
    _, first = _prepare(raw, root, cache)
    raw.setdefault(section, {})[key] = value
    _, second = _prepare(raw, root, cache)
    assert second != first and len(calls) == 2


def test_prepare_spec_holds_no_solve_setting():
    """The spec's fields, each a setting extraction reads; the solve-only ones are absent."""
    from mcmc_coord.config import load_config
    from mcmc_coord.specs import PrepareSpec
    from mcmc_coord.workflows.prepare import prepare_spec

    names = {f.name for f in dataclasses.fields(PrepareSpec)}
    assert not names & {"weight", "emg", "activation_floor", "samples", "sampler", "tolerance", "condition"}
    cfg = load_config(CONFIGS / "uhlrich2022_sub1.toml")
    spec = prepare_spec(cfg)
    heavier = dataclasses.replace(cfg, reserves=dataclasses.replace(cfg.reserves, weight=3.0),
                                  model=dataclasses.replace(cfg.model, activation_floor="min_activation"))
    assert prepare_spec(heavier) == spec and prepare_spec(heavier).key() == spec.key()


def test_fitted_emg_scales_are_refitted_when_the_emg_or_the_reserve_weight_changes(world, tmp_path, monkeypatch):
    """The trial's cache key no longer covers the EMG file or solve settings, so the run folder's
    fitted-scale record must key them itself (planted: "emg_sha256" left out of that key)."""
    import mcmc_coord.workflows.emg_scales as emg_scale

    root, raw, _ = world
    fits = []
    monkeypatch.setattr(emg_scale, "fit_config_scales",
                        lambda cfg, trial, cache, data_root, log: fits.append(1) or {"source": "fit", "scales": {}})

    def scales():
        emg_scale.resolve_scales(config_from_dict(raw, "scales"), synthetic_trial(), run_folder=tmp_path / "run",
                                 data_root=root, log=lambda msg: None)
        return len(fits)

    assert raw["emg"]["scale"] == "fit" and scales() == 1 and scales() == 1  # kept in the run folder
    emg = root / "uhlrich2022_sub1" / "EMG_allMuscles.sto"
    emg.write_text(emg.read_text().replace("0.030772", "0.530772"))
    assert scales() == 2
    raw["reserves"]["weight"] = 7.5
    assert scales() == 3 and scales() == 3


def test_a_cache_hit_imports_no_opensim(world, tmp_path):
    """Importing OpenSim is about 2 s of a run's start; a trial read from the prepare cache needs
    none of it, the entry point's quiet log included (``opensim_io.quiet_opensim`` defers it).
    Planted bugs: ``import opensim`` back at the top of ``opensim_io/cache.py``; ``prepare.py``
    importing ``positioned`` (or OpenSim) at its top; ``quiet_opensim`` importing ``opensim_io.model``."""
    import json
    import subprocess
    import sys

    root, raw, calls = world
    cache = tmp_path / "cache"
    _, folder = _prepare(raw, root, cache)  # the entry, made by the stand-in extraction
    code = ("import json, sys\n"
            "from mcmc_coord.config import config_from_dict\n"
            "from mcmc_coord.opensim_io import quiet_opensim\n"
            "from mcmc_coord.workflows.prepare import prepare\n"
            "quiet_opensim()\n"
            f"trial, folder = prepare(config_from_dict(json.loads({json.dumps(json.dumps(raw))}), 'hit'), "
            f"cache={str(cache)!r}, data_root={str(root)!r})\n"
            "print(folder)\n"
            "assert 'opensim' not in sys.modules, 'a cache hit imported OpenSim'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert out.stdout.strip() == str(folder) and len(calls) == 1  # a hit: the same entry, no extraction


def test_the_key_follows_the_opensim_build(world, tmp_path, monkeypatch):
    """The key reads OpenSim's version from its installed-file record, not from OpenSim: another
    build (another record) of the same version is a new entry, the same record the same entry,
    and so is a record that differs only in the console scripts pip writes into each environment's
    ``bin`` (their shebang names its interpreter); without a record OpenSim's own ``GetVersion()``
    is used. Planted bugs: ``opensim_version`` returning the package version alone (a rebuilt
    OpenSim 4.6 would then reuse entries extracted by the old one); the whole record hashed (a
    new venv prepares every trial again)."""
    import types
    from importlib import metadata

    import mcmc_coord.opensim_io.cache as trial_cache

    root, raw, calls = world
    cache = tmp_path / "cache"
    real = metadata.distribution("opensim")
    assert trial_cache.opensim_version().startswith(f"{real.version}+record.")

    class Build:  # an installed OpenSim with a given file record
        def __init__(self, record):
            self.version, self.record = real.version, record

        def read_text(self, name):
            return self.record if name == "RECORD" else real.read_text(name)

    def installed(record):
        monkeypatch.setattr(metadata, "distribution", lambda name: Build(record) if name == "opensim" else real)

    installed("opensim/libosimCommon.so,sha256=AAAA,100\n")
    _, first = _prepare(raw, root, cache)
    assert _prepare(raw, root, cache)[1] == first and len(calls) == 1
    # another environment: pip's console script names its interpreter, the library is the same
    installed("opensim/libosimCommon.so,sha256=AAAA,100\n../../../bin/opensim-cmd,sha256=CCCC,229\n")
    assert _prepare(raw, root, cache)[1] == first and len(calls) == 1
    installed("opensim/libosimCommon.so,sha256=BBBB,100\n")  # rebuilt: same version, other library
    _, second = _prepare(raw, root, cache)
    assert second != first and len(calls) == 2

    def not_installed(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "distribution", not_installed)  # conda, a source build: no record
    monkeypatch.setitem(__import__("sys").modules, "opensim", types.SimpleNamespace(GetVersion=lambda: "4.6-build-x"))
    assert trial_cache.opensim_version() == "4.6-build-x"
    _, third = _prepare(raw, root, cache)
    assert third not in (first, second) and len(calls) == 3


def test_the_record_is_of_the_opensim_that_is_imported():
    """The key's OpenSim is the package Python imports: its version, and the digest of the record
    that lists the imported ``opensim/__init__.py``; OpenSim's build string starts with that
    version. Planted bug: reading another distribution's record (``distribution("numpy")``)."""
    import hashlib
    from importlib import metadata

    import opensim

    import mcmc_coord.opensim_io.cache as trial_cache

    dist = metadata.distribution("opensim")
    assert Path(dist.locate_file("opensim/__init__.py")).resolve() == Path(opensim.__file__).resolve()
    assert "opensim/__init__.py" in {str(f) for f in dist.files}
    own = "\n".join(line for line in dist.read_text("RECORD").splitlines() if not line.startswith("../"))
    digest = hashlib.sha256(own.encode()).hexdigest()[:16]
    assert trial_cache.opensim_version() == f"{opensim.__version__}+record.{digest}"
    assert opensim.GetVersion().startswith(opensim.__version__)


def test_the_quiet_log_waits_for_opensim():
    """``opensim_io.quiet_opensim`` (the entry points') imports no OpenSim, and OpenSim's log is
    at "error" once a module that uses OpenSim is loaded; without the call it is left alone.
    Planted bug: the deferred call removed from ``opensim_io/model.py``."""
    import subprocess
    import sys

    code = ("import sys; import mcmc_coord.opensim_io as io; io.quiet_opensim(); "
            "assert 'opensim' not in sys.modules; import mcmc_coord.opensim_io.model; import opensim as o; "
            "assert o.Logger.getLevelString() == 'Error', o.Logger.getLevelString()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
