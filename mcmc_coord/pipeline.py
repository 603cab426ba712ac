"""One configured run end to end: prepare -> effects -> weights -> chunks on an executor -> diagnostics.

The CLI and the cohort runner call ``run_config``; everything it does is a call into the
library with plain data, in the order of the data flow.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from .config import RunConfig
from .errors import ConfigError
from .diagnostics import run_diagnostics
from .effects import apply_effects
from .lock import RunLock
from .runner import TrialRef, execute, write_draws
from .samplers import MetropolisSampler, expand_weights


@dataclass
class RunSummary:
    out: Path
    trial: str
    condition: str
    samples: int
    chunks: int
    seconds: float
    diagnostics: dict


def make_sampler(cfg: RunConfig, trial, map_fn=None, data_root=None):
    """The configured sampler over the analysed leg's muscles, and those muscles' names."""
    from .samplers import IIDSampler, ReplaySampler, leg_muscles, read_weight_file
    from .targets import make_target

    sampled = leg_muscles(trial.muscles, trial.leg)
    run = cfg.run
    if run.sampler == "iid":
        return IIDSampler(len(sampled), run.levels, run.seed), sampled
    if run.sampler == "replay":
        rows, names = read_weight_file(weight_file_path(cfg, data_root))
        return ReplaySampler(rows, names, sampled, run.levels), sampled
    target = make_target(run.target, run.beta, trial, sampled)
    return MetropolisSampler(len(sampled), run.levels, run.seed, run.chains, run.burn_in, run.thin,
                             run.proposal_size, target, map_fn, batches=2), sampled


def condition_bounds(cfg: RunConfig, trial, data_root=None, log=print):
    """Activation bounds of the run: the configured floor, intersected with the EMG tolerance band
    in the emg_constrained condition; None when they are the plain [0, 1]."""
    import numpy as np

    floor = None
    if cfg.model.activation_floor == "min_activation":
        lb = np.broadcast_to(trial.min_activation, (trial.n_frames, trial.n_muscles)).copy()
        floor = (lb, np.ones_like(lb))
    if cfg.run.condition == "unconstrained":
        return floor
    from .emg import tracking_bounds

    targets = emg_targets_for(cfg, trial, data_root)
    for w in targets.warnings:
        log(f"warning: {w}")
    lb, ub = tracking_bounds(targets, cfg.emg.tolerance)
    if floor is not None:
        lb = np.maximum(lb, floor[0])
        ub = np.maximum(ub, lb)
    return lb, ub


def sampler_info(cfg: RunConfig, sampled, draws) -> dict:
    run = cfg.run
    info = {"name": run.sampler, "seed": run.seed, "levels": list(run.levels), "sampled_muscles": list(sampled)}
    if run.sampler == "replay":
        info["weight_file"] = run.weight_file
    if run.sampler == "mcmc":
        info.update({"chains": run.chains, "burn_in": run.burn_in, "thin": run.thin,
                     "proposal_size": run.proposal_size, "target": run.target, "beta": run.beta,
                     "acceptance": [round(float(a), 4) for a in draws.acceptance]})
    return info


def run_config(cfg: RunConfig, out: Path, executor, cache: Path | None = None, log=print, progress=None,
               verbose: bool = False) -> RunSummary:
    """Run (or resume) one configured (trial, condition) into the run folder ``out``."""
    from .opensim_io.prepare import prepare

    t0 = time.perf_counter()
    # workers may run in other working directories (PBS starts jobs in $HOME): every path they
    # are given is absolute (lexically; symlinks are kept, they may be how nodes share a disk)
    out = Path(os.path.abspath(out))
    cache = Path(os.path.abspath(cache)) if cache is not None else None
    check_inputs(cfg, log=log)  # EMG, weight file: fail before OpenSim, not after it
    trial, folder = prepare(cfg, cache=cache, log=log if verbose else None)
    trial = apply_effects(trial, cfg.effects)
    # a worker without the scattered trial reads it from the cache and applies the same effects
    ref = TrialRef(os.path.abspath(folder), trial.meta.get("cache_key", ""), trial.name,
                   cfg.effects if cfg.effects.active else None)
    log(f"trial {trial.name}: {trial.n_frames} frames x {trial.n_muscles} muscles "
        f"({time.perf_counter() - t0:.1f} s; cache {folder})")
    map_fn = executor.bind(trial, ref)
    sampler, sampled = make_sampler(cfg, trial, map_fn)
    draws = sampler.run(cfg.run.samples) if isinstance(sampler, MetropolisSampler) else None
    leg = draws.weights if draws is not None else sampler.draw(cfg.run.samples)
    weights = expand_weights(trial.muscles, sampled, leg)
    bounds = condition_bounds(cfg, trial, log=log)
    with RunLock(out):
        log(f"running {weights.shape[0]} samples in chunks of {cfg.run.chunk_size} -> {out}")
        extra = {"versions": trial.meta.get("versions", {}), "input_sha256": trial.meta.get("input_sha256", {})}
        manifest = execute(cfg, trial, weights, out, condition=cfg.run.condition,
                           sampler_info=sampler_info(cfg, sampled, draws), map_fn=map_fn, progress=progress,
                           extra_manifest=extra, bounds=bounds)
        if draws is not None:
            write_draws(out, trial.name, draws)
        diag = run_diagnostics(out, trial, cfg.run.condition, draws)
    chunks = sum(1 for r in manifest["chunks"].values()
                 if r["trial"] == trial.name and r["condition"] == cfg.run.condition)
    return RunSummary(Path(out), trial.name, cfg.run.condition, int(weights.shape[0]), chunks,
                      time.perf_counter() - t0, diag)


def trial_label(cfg: RunConfig) -> str:
    """The trial name a configuration's results carry (with its effects label)."""
    return f"{cfg.trial.name}+{cfg.effects.label}" if cfg.effects.active else cfg.trial.name


def run_complete(out: Path, cfg: RunConfig) -> bool:
    from .store import read_manifest

    manifest = read_manifest(out) or {}
    key = f"{trial_label(cfg)}/{cfg.run.condition}"
    return bool(manifest.get("complete", {}).get(key)) and manifest["plans"][key]["samples"] == cfg.run.samples


def run_cohort(cohort, config_dir: Path, out_dir: Path, executor=None, run_missing: bool = False,
               samples: int | None = None, cache: Path | None = None, log=print) -> Path:
    """Tables and figures of a cohort; runs the missing members first when asked."""
    from .analysis.bands import load_bands, summarise
    from .analysis.cohorts import cohort_tables
    from .config import load_config
    from .errors import RunError
    from .report import build_cohort

    bands, summaries = {}, {}
    for names in cohort.groups.values():
        for name in names:
            cfg = load_config(Path(config_dir) / f"{name}.toml")
            if samples:
                cfg = cfg.with_run(samples=samples)
            folder = cohort.run_folder(name)
            if not run_complete(folder, cfg):
                if not run_missing or executor is None:
                    raise RunError(f"{folder} holds no complete {cfg.run.samples}-sample run of {name}; "
                                   f"run `mcmc-coord run configs/{name}.toml --out {folder}` or pass --run-missing")
                log(f"cohort {cohort.name}: running {name}")
                run_config(cfg, folder, executor, cache=cache, log=log)
            bands[name] = load_bands(folder, trial_label(cfg), cfg.run.condition)
            summaries[name] = summarise(bands[name])
    tables = cohort_tables(cohort, summaries)
    return build_cohort(cohort, bands, summaries, tables, out_dir)


def stance_windows(cfg: RunConfig, data_root=None, threshold: float = 20.0, pre: float = 0.02,
                   post: float = 0.10) -> list[tuple[float, float]]:
    """Every complete stance of the analysed foot in the recording, as (start, end) windows padded
    like the reference run (20 ms before heel strike, 100 ms after toe-off), kept inside the
    coordinates' time range."""
    import numpy as np

    from .datasets import data_path
    from .formats import read_storage
    from .opensim_io.model import read_external_loads

    base = dataset_base(cfg, data_root)
    specs = cfg.trial.external_forces or read_external_loads(data_path(base, cfg.trial.external_loads))[0]
    grf = read_storage(data_path(base, cfg.trial.grf, "trial.grf"))
    kin = read_storage(data_path(base, cfg.trial.coordinates, "trial.coordinates"))
    fy = sum(grf.column(s.force_identifier + "y") for s in specs if s.applied_to_body.endswith("_" + cfg.trial.leg))
    contact = np.asarray(fy) > threshold
    edges = np.diff(contact.astype(int))
    on, off = np.nonzero(edges == 1)[0] + 1, np.nonzero(edges == -1)[0] + 1
    windows = []
    for s in on:
        later = off[off > s]
        if not later.size:
            break
        start, end = grf.time[s] - pre, grf.time[later[0] - 1] + post
        if start >= kin.time[0] and end <= kin.time[-1]:
            windows.append((round(float(start), 4), round(float(end), 4)))
    return windows


def stride_configs(cfg: RunConfig, n: int, data_root=None) -> list[RunConfig]:
    """``n`` consecutive stance windows starting with the configured one (or the next)."""
    import dataclasses

    windows = [w for w in stance_windows(cfg, data_root) if w[1] > cfg.trial.start]
    if len(windows) < n:
        raise ConfigError(f"the recording holds {len(windows)} complete stances after {cfg.trial.start} s; asked for {n}")
    out = []
    for start, end in windows[:n]:
        trial = dataclasses.replace(cfg.trial, start=start, end=end, name=f"{cfg.trial.name}@{start:.2f}")
        out.append(dataclasses.replace(cfg, trial=trial))
    return out


def dataset_base(cfg: RunConfig, data_root=None) -> Path:
    """The configuration's dataset folder (under ``data_root`` when given)."""
    from .datasets import dataset_dir, ensure_inside

    if data_root is None:
        return dataset_dir(cfg.trial.dataset)
    return ensure_inside(Path(data_root), Path(data_root) / cfg.trial.dataset, "trial.dataset")


def weight_file_path(cfg: RunConfig, data_root=None) -> Path:
    from .datasets import data_path

    return data_path(dataset_base(cfg, data_root), cfg.run.weight_file, "run.weight_file")


def emg_for(cfg: RunConfig, data_root=None):
    """The configuration's EMG table and channel mapping."""
    from .datasets import data_path
    from .emg import EMGMapping, read_emg

    e = cfg.emg
    if not e.channels:
        raise ConfigError(f"{cfg.name}: no [emg.channels] in the configuration")
    if not (e.file or cfg.trial.emg):
        raise ConfigError(f"{cfg.name}: no EMG file in the configuration (trial.emg or emg.file)")
    key = "emg.file" if e.file else "trial.emg"
    path = data_path(dataset_base(cfg, data_root), e.file or cfg.trial.emg, key)
    return read_emg(path), EMGMapping({c: tuple(ms) for c, ms in e.channels.items()}, dict(e.scale))


def emg_dynamics(cfg: RunConfig):
    """The configured activation dynamics, or None."""
    from .emg import ActivationDynamics

    e = cfg.emg
    return ActivationDynamics(e.c1, e.c2, e.shape, e.delay_s) if e.activation_dynamics else None


def window_frame_times(cfg: RunConfig, data_root=None):
    """The frame times prepare will analyse, from the coordinates file alone (its rows nearest to
    start and end, every frame_stride-th between, as ``prepare.window_rows``); None when the window
    is not in the file (prepare reports that)."""
    import numpy as np

    from .datasets import data_path
    from .formats import read_storage

    t = cfg.trial
    time = read_storage(data_path(dataset_base(cfg, data_root), t.coordinates, "trial.coordinates")).time
    if time.size < 2:
        return None
    first, last = int(np.argmin(np.abs(time - t.start))), int(np.argmin(np.abs(time - t.end)))
    return time[first: last + 1: t.frame_stride] if last > first else None


def check_emg_inputs(cfg: RunConfig, data_root=None, log=print) -> None:
    """Every EMG check that needs no model, before OpenSim: channels in the file, EMG covering the
    window, no NaN in it (nor, with activation dynamics, too close before it), no channel zero
    throughout. Mapped muscle names are checked after prepare (they need the model)."""
    from .emg import channel_targets

    table, mapping = emg_for(cfg, data_root)
    frames = window_frame_times(cfg, data_root)
    if frames is None:
        return
    for w in channel_targets(table, mapping, frames, emg_dynamics(cfg))[1]:
        log(f"warning: {w}")


def check_inputs(cfg: RunConfig, data_root=None, log=print) -> None:
    """The run's input checks that need no OpenSim; ``run_config`` calls it before prepare, so bad
    EMG or a missing weight file fails in a second, not after the trial is prepared."""
    from .samplers import read_weight_file

    if cfg.run.condition == "emg_constrained":
        check_emg_inputs(cfg, data_root, log=lambda msg: None)  # the run logs the warnings again
    if cfg.run.sampler == "replay":
        read_weight_file(weight_file_path(cfg, data_root))


def _prepare_logged(cfg: RunConfig, cache, log, what: str = ""):
    from .opensim_io.prepare import prepare

    log(f"preparing {cfg.trial.name}{f' ({what})' if what else ''}: OpenSim, unless cached")
    return prepare(cfg, cache=cache)[0]


def emg_targets_for(cfg: RunConfig, trial, data_root=None):
    """The configuration's EMG on the trial's frames and muscles, with its activation dynamics
    when configured (``emg.EMGTargets``)."""
    from .emg import emg_targets

    table, mapping = emg_for(cfg, data_root)
    return emg_targets(table, mapping, trial.muscles, trial.time, emg_dynamics(cfg))


def find_configs(dataset: str, trial: str, config_dir: Path) -> list[RunConfig]:
    """The shipped configuration(s) of a dataset's trial (``all``: every trial of the dataset).
    Variants (simulated effects, the reference report) are left out."""
    from .config import load_config

    found = {}
    for path in sorted(Path(config_dir).glob("*.toml")):
        if path.name == "datasets.toml":
            continue
        cfg = load_config(path)
        if cfg.trial.dataset != dataset or cfg.effects.active or cfg.run.report != "consistent":
            continue
        if trial in ("all", cfg.trial.name):
            found.setdefault(cfg.trial.name, cfg)
    if not found:
        raise ConfigError(f"no configuration of dataset {dataset!r} has trial {trial!r} (configs in {config_dir})")
    return list(found.values())


def measured_spec(source: str, cfg: RunConfig):
    """A ``--measured`` argument for one configuration: ``{trial}`` replaced by its trial name, a
    relative path that does not exist from here taken inside the dataset folder."""
    import dataclasses

    from .datasets import data_path, dataset_dir
    from .diagnose.measured import MeasuredSpec

    spec = MeasuredSpec.parse(source.replace("{trial}", cfg.trial.name))
    if spec.path.is_absolute() or spec.path.exists():
        return spec
    return dataclasses.replace(spec, path=data_path(dataset_dir(cfg.trial.dataset), str(spec.path), "--measured"))


def diagnosis_targets(cfgs: list[RunConfig], measured: list[str] | str, preset: str | None = None,
                      mc_samples: int = 200, seed: int = 0, cache: Path | None = None, log=print):
    """Prepared trials, their measurements aligned to the frames, and the Monte Carlo bands."""
    import dataclasses

    import numpy as np

    from .analysis.bands import stance_window
    from .config import apply_preset
    from .diagnose.effects import TrialContext
    from .diagnose.engine import TrialTarget
    from .diagnose.measured import check_measured, read_measured
    from .opensim_io.prepare import prepare
    from .samplers import IIDSampler, expand_weights, leg_muscles

    cfgs = [apply_preset(cfg, preset) for cfg in cfgs]
    sources = [measured[k] if isinstance(measured, list) else measured for k in range(len(cfgs))]
    for cfg, source in zip(cfgs, sources):  # before OpenSim: bad EMG or measured files fail at once
        if source == "emg" and not cfg.emg.channels:
            raise ConfigError(f"{cfg.name}: --measured emg needs [emg.channels] in the configuration")
        if cfg.emg.channels:
            check_emg_inputs(cfg, log=lambda msg: None)
        if source != "emg":
            check_measured(measured_spec(source, cfg), cfg.trial.name)
    targets, bands = [], []
    for k, cfg in enumerate(cfgs):
        log(f"diagnose: preparing {cfg.trial.name} ({k + 1}/{len(cfgs)}; OpenSim, unless cached)")
        trial, _ = prepare(cfg, cache=cache)
        rigid = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, tendon="rigid"))
        sampled = leg_muscles(trial.muscles, trial.leg)
        mc = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), cfg.run.levels, seed).draw(mc_samples))
        ctx = TrialContext(trial, condition_bounds(cfg, trial, log=log),
                           {"rigid": lambda rigid=rigid: _prepare_logged(rigid, cache, log, "rigid tendons")}, mc)
        grf = trial.grf_vertical[:, 0 if trial.leg == "l" else 1]
        on, off = stance_window(trial.time, grf)
        scored = (trial.time >= on) & (trial.time <= off)
        span = trial.meta.get("coordinates_span_s", [trial.time[0], trial.time[-1]])
        pct_cycle = (trial.time - span[0]) / (span[1] - span[0]) * 100.0
        pct_stance = np.clip((trial.time - on) / (off - on) * 100.0, 0, 100)
        source = sources[k]
        if cfg.emg.channels:
            ctx.emg = emg_targets_for(cfg, trial).values
        if source == "emg":
            targets.append(TrialTarget(ctx, emg=ctx.emg, scored=scored, pct_cycle=pct_cycle, pct_stance=pct_stance))
            bands.append(None)
            continue
        spec = measured_spec(source, cfg)
        path = spec.path
        loads = read_measured(spec, trial.name, ctx.joints).at_frames(trial.time, tuple(span))
        targets.append(TrialTarget(ctx, loads=loads, scored=scored, pct_cycle=pct_cycle, pct_stance=pct_stance))
        from .diagnose.effects import Coordination

        sim = Coordination("coordination", "sample", 0, mc_samples - 1, 0).simulate(ctx, np.arange(mc_samples))
        bands.append({kind: (sim.loads[kind].min(axis=0), sim.loads[kind].max(axis=0)) for kind in sim.loads})
        log(f"{trial.name}: measured {', '.join(loads)} from {path.name}; {int(scored.sum())} scored frames")
    return targets, (bands if all(b is not None for b in bands) else None)


def run_diagnosis(cfgs: list[RunConfig], measured, preset: str | None = None, mc_samples: int = 200,
                  effects=None, cache: Path | None = None, log=print) -> dict:
    from .diagnose.effects import library
    from .diagnose.engine import diagnose

    targets, bands = diagnosis_targets(cfgs, measured, preset, mc_samples, cache=cache, log=log)
    if effects is None:
        all_rigid = all(t.ctx.trial.tendon == "rigid" or all(t.ctx.trial.meta.get("muscle_tendon_rigid", [False]))
                        for t in targets)
        emg = "target" if targets[0].emg is not None else ("available" if all(t.ctx.emg is not None for t in targets) else "")
        effects = library(mc_samples, with_tendon=not all_rigid, emg=emg)
    result = diagnose(targets, effects, bands=bands, log=log)
    if bands:
        fractions = [w["value"] for w in result["where"] if w["metric"] == "inside_band_fraction" and w["phase_pct"] == "all"]
        result["band_contains_measurement"] = float(sum(fractions) / len(fractions))
    result["preset"] = preset or "none"
    result["effects"] = [e.name for e in effects]
    return result
