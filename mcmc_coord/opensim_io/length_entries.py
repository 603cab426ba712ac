"""Prepared trials re-tabulated at calibrated lengths, as cache entries of their own.

A configuration's ``[calibrated] fibre_length`` / ``tendon_slack_length`` change what the
calibrated muscles' tables hold, nothing else; ``with_lengths`` re-tabulates those muscles of the
prepared (base) trial with OpenSim. The result is kept beside the base entry under a key made of
the base key, the factors and this file's code, so:

- the base extraction stays shared with uncalibrated runs, and its key (and every uncalibrated
  run's record of it) does not change; this module is deliberately not among the extraction files
  of ``cache.code_digest``, it enters only the keys it makes;
- a second prepare reads the entry instead of calling OpenSim;
- a worker that loads the run's trial from the cache (``runner.TrialRef``) loads these tables.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

from ..digests import stable_hash
from ..specs import PrepareSpec, TrialFiles
from ..trial import PreparedTrial
from . import cache as trial_cache
from .lengths import with_lengths


def lengths_key(base_key: str, lengths: dict[str, tuple[float, float]]) -> str:
    """The cache key of a prepared trial re-tabulated at ``lengths``: the base extraction's key
    (inputs, settings, extraction code, library versions), the factors and this module's code."""
    code = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16]
    return stable_hash({"base": base_key, "code": code,
                        "lengths": {m: [float(f), float(t)] for m, (f, t) in sorted(lengths.items())}})


def prepared_with_lengths(spec: PrepareSpec, files: TrialFiles, trial: PreparedTrial, folder: Path,
                          lengths: dict[str, tuple[float, float]], log=None) -> tuple[PreparedTrial, Path]:
    """``with_lengths`` of the prepared ``trial`` (the base entry in ``folder``), from its own
    cache entry when it is there, else made by OpenSim and stored. Returns ``(trial, folder)``."""
    log = log or (lambda msg: None)
    key = lengths_key(trial.cache_key, lengths)
    entry = trial_cache.entry(spec, key, Path(folder).parent.parent)
    cached = trial_cache.load(entry, log)
    if cached is not None and cached.cache_key == key:
        return cached, entry
    t0 = time.perf_counter()
    out = with_lengths(spec, files, trial, lengths)
    out.meta.update(cache_key=key, base_cache_key=trial.cache_key)
    trial_cache.store(out, spec, files, entry)
    log(f"prepare {spec.trial}: {len(lengths)} muscle(s) re-tabulated by OpenSim at the calibrated lengths "
        f"({time.perf_counter() - t0:.1f} s)")
    return out, entry
