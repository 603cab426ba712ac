"""The four neural-solution modes (``emg_modes``) on a configured trial, or on the first N stances
of its recording, for one configuration or several side by side (uncalibrated, minMoments,
minHJCF, ...); ``ModesStudy.report`` writes the page (``report.modes``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from ..emg_modes import MODES, ModesReport, excitation_curves, mode_metrics, run_mode


def modes_for_config(cfg, cache=None, log=None) -> ModesReport:
    """Prepare the configured trial (OpenSim, unless cached), map its EMG (scaled as a run would:
    ``[emg] scale = "fit"`` fits the channel scales once, as ``workflows.emg_scales.resolve_scales``), run every
    mode with the configuration's ``[emg]`` assisted weights and dynamics, and return their metrics."""
    (cfg, trial), = stride_trials(cfg, None, cache, log or (lambda msg: None))[0]
    return modes_on_trial(cfg, trial)


def stride_trials(cfg, strides: int | None, cache=None, log=print) -> tuple[list[tuple], str | None]:
    """([(configuration, prepared trial)], note): the configured trial, or with ``strides`` N the
    recording's first N stances, each with its effects applied and the EMG scales fixed: for
    ``[emg] scale = "fit"`` fitted once, as a run would for the configured trial, and on stride 1
    (in-sample) for all strides. The note says so when stride 1 stands for them."""
    from .emg_scales import first_stride_scales, resolve_scales
    from .inputs import stride_configs

    windows = [cfg] if strides is None else stride_configs(cfg, strides)
    prepared = [_prepared(c, cache, log) for c in windows]
    if cfg.emg.scale != "fit":
        return prepared, None
    first_cfg, first = prepared[0]
    if strides is None:
        return [(resolve_scales(first_cfg, first, cache=cache, log=log)[0], first)], None  # it logs the scales
    scaled = first_stride_scales(first_cfg, first, cache=cache, log=log)
    note = (f"EMG scales fitted once, on stride 1 ({first.name}; in-sample for that stride), and used for every "
            "stride")
    return [(dataclasses.replace(c, emg=scaled), t) for c, t in prepared], note


def _prepared(cfg, cache, log):
    from ..effects import apply_effects
    from .inputs import emg_for
    from .prepare import prepare

    emg_for(cfg)  # before OpenSim: a configuration without EMG fails at once
    log(f"preparing {cfg.trial.name} ({cfg.trial.start:.2f}-{cfg.trial.end:.2f} s; OpenSim, unless cached)")
    trial, _ = prepare(cfg, cache=cache)
    return cfg, apply_effects(trial, cfg.effects)


def modes_on_trial(cfg, trial) -> ModesReport:
    """Every mode on a prepared trial with ``cfg``'s EMG (its scales as given: a table or none),
    assisted weights, dynamics and calibrated strengths; metrics and excitation curves."""
    from .inputs import calibrated_strength, emg_targets_for, objective_contact

    targets = emg_targets_for(cfg, trial).values
    e = cfg.emg
    strength = calibrated_strength(cfg, trial)
    kw = {"alpha": e.assisted_alpha, "beta": e.assisted_beta, "gamma": e.assisted_gamma,
          "strength": None if strength is None else strength[None]}
    results = {mode: run_mode(mode, trial, targets, **kw) for mode in MODES}
    metrics = {mode: mode_metrics(trial, res, targets) for mode, res in results.items()}
    contact = objective_contact(cfg, trial)
    if contact is not None:  # the [objective] contact term: SO with it, beside plain SO
        c = cfg.objective.contact
        name = f"static_optimisation+contact_{c.joint}_{c.form}"
        res = run_mode("static_optimisation", trial, targets, **kw, contact=contact)
        res.mode = name
        metrics[name] = mode_metrics(trial, res, targets)
        results[name] = res
    return ModesReport(trial.name, metrics, excitation_curves(trial, results, targets))


@dataclass
class ModesStudy:
    """``mcmc-coord modes``: every mode on each configuration's trial (or strides), by label.

    ``runs[label]`` lists one ``ModesReport`` per stride (one for the configured trial without
    strides); ``configs[label]`` the configurations they were computed with (EMG scales resolved)."""

    runs: dict[str, list[ModesReport]]
    configs: dict[str, list] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def trial(self) -> str:
        return self._first.trial

    @property
    def metrics(self) -> dict[str, dict]:
        """The first configuration's first trial (the configured one without strides)."""
        return self._first.metrics

    @property
    def _first(self) -> ModesReport:
        return next(iter(self.runs.values()))[0]

    def to_dict(self) -> dict:
        return {"trial": self.trial, "modes": self.metrics,
                "configurations": {label: [r.to_dict() for r in reports] for label, reports in self.runs.items()}}

    def report(self, out) -> Path:
        """Write the page ``OUT/modes.html`` (numbers in ``OUT/modes.json``, figures in
        ``OUT/figures/*.svg|pdf``); returns the page's path."""
        from ..report.modes import build_modes_page

        return build_modes_page(self.runs, Path(out), self.notes)


def modes_study(configs, strides: int | None = None, cache=None, log=None) -> ModesStudy:
    """Every mode on each configuration (``configs``: label -> RunConfig); with ``strides`` N, on
    the recording's first N stances from the configured start (``inputs.stride_configs``), the EMG
    scales of ``[emg] scale = "fit"`` fitted once per configuration, on its first stride, and used
    for all of them (as ``calibrate`` does)."""
    log = log or (lambda msg: None)
    runs, used, notes = {}, {}, []
    for label, cfg in configs.items():
        if strides is None:
            runs[label] = [modes_for_config(cfg, cache=cache, log=log)]
            used[label] = [cfg]
            continue
        prepared, note = stride_trials(cfg, strides, cache, log)
        if note:
            notes.append(f"{label}: {note}")
        runs[label] = [modes_on_trial(c, t) for c, t in prepared]
        used[label] = [c for c, _ in prepared]
    return ModesStudy(runs, used, notes)


def config_labels(configs) -> dict:
    """label -> configuration: each one's file name without ``.toml`` (else its name), made unique."""
    out = {}
    for cfg in configs:
        base = Path(cfg.source).stem if cfg.source else cfg.name
        label, k = base, 2
        while label in out:
            label, k = f"{base} ({k})", k + 1
        out[label] = cfg
    return out
