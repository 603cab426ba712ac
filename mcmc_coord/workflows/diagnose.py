"""The diagnosis workflow: shipped configurations of a dataset's trials, their measurements,
prepared trials, Monte Carlo bands, then the attribution engine (``engine.diagnose``).

``run_diagnosis`` is what ``mcmc-coord diagnose`` and ``mcmc_coord.diagnose`` call.
"""
from __future__ import annotations

from pathlib import Path

from ..config import RunConfig
from ..errors import ConfigError
from .inputs import check_emg_inputs, emg_targets_for


def _prepare_logged(cfg: RunConfig, cache, log, what: str = ""):
    from ..workflows.prepare import prepare

    log(f"preparing {cfg.trial.name}{f' ({what})' if what else ''}: OpenSim, unless cached")
    return calibrated_trial(cfg, prepare(cfg, cache=cache)[0])


def calibrated_trial(cfg: RunConfig, trial):
    """The trial with the configuration's ``[calibrated] strength`` applied (exact: a Millard
    muscle's tables scale with its max isometric force): the diagnosis starts from that model."""
    from ..effects import scale_strength
    from .inputs import calibrated_strength

    factors = calibrated_strength(cfg, trial)
    return trial if factors is None else scale_strength(trial, factors)


def find_configs(dataset: str, trial: str, config_dir: Path) -> list[RunConfig]:
    """The shipped configuration(s) of a dataset's trial (``all``: every trial of the dataset).
    Variants (simulated effects, the reference report) are left out."""
    from ..config import load_config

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

    from ..datasets import data_path, dataset_dir
    from ..diagnosis.measured import MeasuredSpec

    spec = MeasuredSpec.parse(source.replace("{trial}", cfg.trial.name))
    if spec.path.is_absolute() or spec.path.exists():
        return spec
    return dataclasses.replace(spec, path=data_path(dataset_dir(cfg.trial.dataset), str(spec.path), "--measured"))


def diagnosis_targets(cfgs: list[RunConfig], measured: list[str] | str, preset: str | None = None,
                      mc_samples: int = 200, seed: int = 0, cache: Path | None = None, log=print):
    """Prepared trials, their measurements aligned to the frames, and the Monte Carlo bands."""
    import dataclasses

    import numpy as np

    from ..config import apply_preset
    from ..diagnosis.effects import TrialContext
    from ..diagnosis.engine import TrialTarget
    from ..diagnosis.measured import check_measured, read_measured
    from ..samplers import IIDSampler, expand_weights, leg_muscles
    from .inputs import condition_bounds
    from .prepare import prepare

    cfgs = [apply_preset(cfg, preset) for cfg in cfgs]
    sources = [measured[k] if isinstance(measured, list) else measured for k in range(len(cfgs))]
    for cfg, source in zip(cfgs, sources):  # before OpenSim: bad EMG or measured files fail at once
        if cfg.objective.active:  # the contact term is a candidate the diagnosis fits (jcf_penalty)
            raise ConfigError(f"{cfg.name}: diagnose ranks the contact-force term itself (jcf_penalty); "
                              "remove [objective] contact from the configuration to diagnose it")
        if source == "emg" and not cfg.emg.channels:
            raise ConfigError(f"{cfg.name}: --measured emg needs [emg.channels] in the configuration")
        if cfg.emg.channels:
            check_emg_inputs(cfg, log=lambda msg: None)
        if source != "emg":
            check_measured(measured_spec(source, cfg), cfg.trial.name)
    targets, bands = [], []
    for k, cfg in enumerate(cfgs):
        log(f"diagnose: preparing {cfg.trial.name} ({k + 1}/{len(cfgs)}; OpenSim, unless cached)")
        trial = calibrated_trial(cfg, prepare(cfg, cache=cache)[0])
        rigid = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, tendon="rigid"))
        sampled = leg_muscles(trial.muscles, trial.leg)
        mc = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), cfg.run.levels, seed).draw(mc_samples))
        ctx = TrialContext(trial, condition_bounds(cfg, trial, log=log),
                           {"rigid": lambda rigid=rigid: _prepare_logged(rigid, cache, log, "rigid tendons")}, mc)
        grf, scored, pct_cycle, pct_stance = scored_frames(trial)
        source = sources[k]
        if cfg.emg.channels:
            ctx.emg = emg_targets_for(cfg, trial).values
        if source == "emg":
            targets.append(TrialTarget(ctx, emg=ctx.emg, scored=scored, pct_cycle=pct_cycle, pct_stance=pct_stance))
            bands.append(None)
            continue
        spec = measured_spec(source, cfg)
        path = spec.path
        loads = read_measured(spec, trial.name, ctx.joints).at_frames(trial.time, tuple(trial.coordinates_span))
        targets.append(TrialTarget(ctx, loads=loads, scored=scored, pct_cycle=pct_cycle, pct_stance=pct_stance))
        from ..diagnosis.effects import Coordination

        sim = Coordination("coordination", "sample", 0, mc_samples - 1, 0).simulate(ctx, np.arange(mc_samples))
        bands.append({kind: (sim.loads[kind].min(axis=0), sim.loads[kind].max(axis=0)) for kind in sim.loads})
        log(f"{trial.name}: measured {', '.join(loads)} from {path.name}; {int(scored.sum())} scored frames")
    return targets, (bands if all(b is not None for b in bands) else None)


def scored_frames(trial):
    """The analysed foot's vertical GRF, the frames inside its stance (scored), and every frame's
    % of the cycle and (clipped) % of stance: where a measurement is compared with the model."""
    import numpy as np

    from ..curves import stance_window

    grf = trial.grf_vertical[:, 0 if trial.leg == "l" else 1]
    on, off = stance_window(trial.time, grf)
    scored = (trial.time >= on) & (trial.time <= off)
    span = trial.coordinates_span
    pct_cycle = (trial.time - span[0]) / (span[1] - span[0]) * 100.0
    pct_stance = np.clip((trial.time - on) / (off - on) * 100.0, 0, 100)
    return grf, scored, pct_cycle, pct_stance


def run_diagnosis(cfgs: list[RunConfig], measured, preset: str | None = None, mc_samples: int = 200,
                  effects=None, cache: Path | None = None, log=print, sparse: bool = True) -> dict:
    """``effects``: the library to rank (default: every effect, strength groups of both kinds present
    in all trials); ``sparse``: also the greedy per-muscle strength fit (load measurements only)."""
    from ..diagnosis.effects import common_groups, library
    from ..diagnosis.engine import diagnose

    targets, bands = diagnosis_targets(cfgs, measured, preset, mc_samples, cache=cache, log=log)
    if effects is None:
        all_rigid = all(t.ctx.trial.all_tendons_rigid for t in targets)
        emg = "target" if targets[0].emg is not None else ("available" if all(t.ctx.emg is not None for t in targets) else "")
        effects = library(mc_samples, with_tendon=not all_rigid, emg=emg,
                          groups=common_groups([t.ctx.trial for t in targets]))
    result = diagnose(targets, effects, bands=bands, log=log, sparse=sparse)
    if bands:
        fractions = [w["value"] for w in result["where"] if w["metric"] == "inside_band_fraction" and w["phase_pct"] == "all"]
        result["band_contains_measurement"] = float(sum(fractions) / len(fractions))
    result["preset"] = preset or "none"
    result["effects"] = [e.name for e in effects]
    return result
