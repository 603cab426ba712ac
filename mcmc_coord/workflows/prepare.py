"""Prepare a configured trial: the configuration's files and settings become the adapter's values.

``trial_files`` resolves the dataset-relative paths of the files the OpenSim extraction reads into
checked absolute paths (inside the dataset folder, under ``data_root`` when given);
``prepare_spec`` copies the settings it reads; ``prepare`` hands both to
``opensim_io.prepare.extract``, whose cache key is made from them alone. So settings only a solve
reads (reserve weight, EMG, sampler, objective, effects) never cause a new extraction.
"""
from __future__ import annotations

from pathlib import Path

from ..config import RunConfig
from ..errors import PrepareError
from ..formats import read_external_loads
from ..specs import DEFAULT_INTERCONDYLAR_M, PrepareSpec, TrialFiles
from .paths import config_path


def _need(cfg: RunConfig, rel: str, key: str, what: str, data_root: Path | None) -> Path:
    path = config_path(cfg, rel, key, data_root)
    if not path.is_file():
        raise PrepareError(f"{what} file not found: {path} ({key} = {rel!r})")
    return path


def trial_files(cfg: RunConfig, data_root: Path | None = None) -> TrialFiles:
    """Every file the extraction reads, checked to exist inside the dataset folder (under
    ``data_root`` when given, else the data root). The GRF file defaults to the ExternalLoads
    XML's data file."""
    t = cfg.trial
    ext = _need(cfg, t.external_loads, "trial.external_loads", "external_loads", data_root) if t.external_loads else None
    grf_rel = t.grf
    if not grf_rel and ext is not None:
        grf_rel = str(Path(t.external_loads).parent / read_external_loads(ext)[1])
    actuators = cfg.reserves.actuators
    return TrialFiles(
        model=_need(cfg, t.model, "trial.model", "model", data_root),
        coordinates=_need(cfg, t.coordinates, "trial.coordinates", "coordinates", data_root),
        grf=_need(cfg, grf_rel, "trial.grf", "grf", data_root),
        external_loads=ext,
        inverse_dynamics=(None if t.inverse_dynamics == "compute"
                          else _need(cfg, t.inverse_dynamics, "trial.inverse_dynamics", "inverse_dynamics", data_root)),
        actuators=_need(cfg, actuators, "reserves.actuators", "actuator", data_root) if actuators else None,
    )


def prepare_spec(cfg: RunConfig) -> PrepareSpec:
    """The settings of ``cfg`` the extraction reads (and nothing a solve reads only)."""
    t, m, r, x = cfg.trial, cfg.model, cfg.reserves, cfg.reactions
    return PrepareSpec(
        dataset=t.dataset, trial=t.name, leg=t.leg, start=t.start, end=t.end, frame_stride=t.frame_stride,
        ik_lowpass_hz=t.ik_lowpass_hz, body_mass_kg=t.body_mass_kg, external_forces=tuple(t.external_forces),
        tendon=m.tendon, contralateral=m.contralateral, skip_coordinates=tuple(m.skip_coordinates),
        initial_activation=m.initial_activation, activation_grid=m.activation_grid, moment_arms=m.moment_arms,
        muscle_model=m.muscle_model, kinematics=m.kinematics, coupled=m.coupled,
        ipsilateral_strength=r.ipsilateral_strength, contralateral_strength=r.contralateral_strength,
        residual_strength=r.residual_strength, actuators_missing=r.actuators_missing,
        reaction_joints=tuple(x.joints), reactions_on=x.on, reactions_expressed_in=x.expressed_in,
    )


def prepare(cfg: RunConfig, cache: Path | None = None, force: bool = False, log=None,
            data_root: Path | None = None):
    """The prepared trial for ``cfg`` and its cache folder: from the cache when the extraction's
    settings and the contents of the files it reads are unchanged, else extracted by OpenSim
    (``force`` extracts anyway). With ``[calibrated]`` fibre or tendon slack lengths, the trial
    with those muscles' tables re-tabulated by OpenSim at them (a cache entry of its own, see
    ``prepared_with_lengths``); a calibrated configuration's trial records
    the calibration (``calibration_record``). Returns ``(PreparedTrial, Path)``."""
    from ..opensim_io.prepare import extract
    from .paths import check_trial_files

    files = trial_files(cfg, data_root)
    if cfg.trial.emg:  # not read here, but a run would fail on it after the minute of extraction
        _need(cfg, cfg.trial.emg, "trial.emg", "emg", data_root)
    spec = prepare_spec(cfg)
    # on a miss, a bad model, time axis or window is named before OpenSim reads it
    trial, folder = extract(spec, files, cache=cache, force=force, log=log,
                            before_extraction=lambda: check_trial_files(cfg, data_root))
    lengths = cfg.calibrated.lengths
    if lengths:
        _check_muscles(cfg, trial)
        trial, folder = prepared_with_lengths(spec, files, trial, folder, lengths, log=log)
    if cfg.calibrated.active:
        trial.meta["calibrated"] = calibration_record(cfg)
    if cfg.reactions.knee_intercondylar_m != DEFAULT_INTERCONDYLAR_M:  # the default leaves meta as it was
        trial.meta["knee_intercondylar_m"] = cfg.reactions.knee_intercondylar_m
    return trial, folder


def lengths_key(base_key: str, lengths: dict[str, tuple[float, float]]) -> str:
    """The cache key of a prepared trial re-tabulated at ``lengths``: the base extraction's key
    (inputs, settings, the extraction code with ``opensim_io.lengths``, library versions) and the
    factors."""
    from ..digests import stable_hash

    return stable_hash({"base": base_key, "lengths": {m: [float(f), float(t)] for m, (f, t) in sorted(lengths.items())}})


def prepared_with_lengths(spec: PrepareSpec, files: TrialFiles, trial, folder: Path,
                          lengths: dict[str, tuple[float, float]], log=None):
    """``opensim_io.lengths.with_lengths`` of the prepared ``trial`` (the base entry ``folder``):
    the calibrated muscles' tables made by OpenSim at the factors, nothing else changed. Kept as a
    cache entry of its own beside the base one (not a PrepareSpec setting: the base extraction
    stays shared with uncalibrated runs, its key and their records unchanged, and only the
    calibrated muscles are re-tabulated, seconds instead of a new extraction). So a second prepare
    reads it instead of calling OpenSim, and a worker that loads the run's trial from the cache
    (``runner.TrialRef``) loads these tables. Returns ``(trial, folder)``."""
    import time

    from ..opensim_io import cache as trial_cache
    from ..opensim_io.lengths import with_lengths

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


def _check_muscles(cfg: RunConfig, trial) -> None:
    from ..errors import ConfigError

    c = cfg.calibrated
    for key, names in (("fibre_length", c.fibre_length), ("tendon_slack_length", c.tendon_slack_length)):
        unknown = sorted(set(names) - set(trial.muscles))
        if unknown:
            raise ConfigError(f"calibrated.{key} names muscle(s) not in the model: {', '.join(unknown)}")


def calibration_record(cfg: RunConfig) -> dict:
    """What a calibrated run's trial info and plan say of the calibration: the configuration file
    that holds it and its SHA-256 (empty when the configuration is not a file), what produced it,
    and the calibrated muscles."""
    from ..digests import file_sha256

    c = cfg.calibrated
    path = Path(cfg.source) if cfg.source else None
    is_file = path is not None and path.is_file()
    return {"file": str(path.resolve()) if is_file else "", "sha256": file_sha256(path) if is_file else "",
            "source": c.source, "strength": sorted(c.strength), "lengths": sorted(c.lengths)}
