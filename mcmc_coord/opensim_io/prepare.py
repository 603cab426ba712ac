"""``extract``: a trial's prepared arrays, from the prepared-trial cache (``cache``) or, on a miss,
extracted by OpenSim (``extraction.extract_trial``).

It takes the extraction's settings (``specs.PrepareSpec``) and resolved files
(``specs.TrialFiles``) only; ``workflows.prepare.prepare`` makes both from a configuration.
A cache hit does not import OpenSim (about 2 s of a run's start): the key reads OpenSim's
version from its package record (``cache.opensim_version``), and the extraction module, which
imports OpenSim, is imported only when an extraction runs.
"""
from __future__ import annotations

from pathlib import Path

from ..specs import PrepareSpec, TrialFiles
from ..trial import PreparedTrial
from . import cache as trial_cache


def extract(spec: PrepareSpec, files: TrialFiles, cache: Path | None = None, force: bool = False, log=None,
            before_extraction=None) -> tuple[PreparedTrial, Path]:
    """The prepared trial and its cache folder: from the cache when the settings and the files'
    contents are unchanged, else extracted by OpenSim (``force`` extracts anyway).

    ``before_extraction()``: called on a miss before OpenSim reads anything (the workflow's input
    checks, which name a bad file faster and better than OpenSim would).
    """
    log = log or (lambda msg: None)
    key = trial_cache.cache_key(spec, files)
    folder = trial_cache.entry(spec, key, cache)
    trial = None if force else trial_cache.load(folder, log)
    if trial is not None:
        return trial, folder
    if before_extraction is not None:
        before_extraction()
    from .extraction import extract_trial  # OpenSim: imported only when it runs

    trial = extract_trial(spec, files, log)
    trial.meta["cache_key"] = key
    trial_cache.store(trial, spec, files, folder)
    return trial, folder
