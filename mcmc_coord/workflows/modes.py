"""The four neural-solution modes on one configured trial (``emg_modes``), with its EMG and scales."""
from __future__ import annotations

from ..emg_modes import MODES, ModesReport, mode_metrics, run_mode


def modes_for_config(cfg, cache=None, log=None) -> ModesReport:
    """Prepare the configured trial (OpenSim, unless cached), map its EMG (scaled as a run would:
    ``[emg] scale = "fit"`` fits the channel scales once, as ``workflows.emg_scales.resolve_scales``), run every
    mode with the configuration's ``[emg]`` assisted weights and dynamics, and return their metrics."""
    from ..effects import apply_effects
    from .inputs import calibrated_strength, emg_for, emg_targets_for, objective_contact
    from .prepare import prepare

    log = log or (lambda msg: None)
    emg_for(cfg)  # before OpenSim: a configuration without EMG fails at once
    log(f"preparing {cfg.trial.name} (OpenSim, unless cached)")
    trial, _ = prepare(cfg, cache=cache)
    trial = apply_effects(trial, cfg.effects)
    if cfg.emg.scale == "fit":  # the scales a run of this configuration fits (emg_scale), fitted once here
        from .emg_scales import resolve_scales

        cfg, _ = resolve_scales(cfg, trial, cache=cache, log=log)  # it logs the scales
    targets = emg_targets_for(cfg, trial).values
    e = cfg.emg
    strength = calibrated_strength(cfg, trial)
    kw = {"alpha": e.assisted_alpha, "beta": e.assisted_beta, "gamma": e.assisted_gamma,
          "strength": None if strength is None else strength[None]}
    metrics = {mode: mode_metrics(trial, run_mode(mode, trial, targets, **kw), targets) for mode in MODES}
    contact = objective_contact(cfg, trial)
    if contact is not None:  # the [objective] contact term: SO with it, beside plain SO
        c = cfg.objective.contact
        name = f"static_optimisation+contact_{c.joint}_{c.form}"
        res = run_mode("static_optimisation", trial, targets, **kw, contact=contact)
        res.mode = name
        metrics[name] = mode_metrics(trial, res, targets)
    return ModesReport(trial.name, metrics)
