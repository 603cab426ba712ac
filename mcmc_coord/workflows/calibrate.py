"""Calibration of one configured subject (the EMG-informed HJCF paper): strides cut from the
recording, prepared, calibrated on some and evaluated on the rest (``calibration`` holds the
optimiser); the calibrated configuration written back as TOML.
"""
from __future__ import annotations

from ..calibration import (
    CalibrationReport,
    CalibrationTrial,
    calibrate,
    held_out_metrics,
    strength_groups,
    held_out_statistics,
    objective_at,
)
from ..emg import ActivationDynamics


def calibrate_config(cfg, strides: int = 6, calibrate_on: int = 4, *, objective: str = "minMoments",
                     mode: str = "emg_hybrid", dynamics: bool = False, lengths: bool = False,
                     length_grid: tuple[int, int] = (7, 25), maxiter: int = 40, seed: int = 0, cache=None,
                     log=None, jcf_joint: str = "knee", write_config=None, groups: str = "none") -> CalibrationReport:
    """Cut ``strides`` consecutive stances from the configured recording, calibrate strengths
    (and, if asked, activation dynamics and fibre/tendon slack lengths) of the EMG-mapped muscles
    on the first ``calibrate_on``, and evaluate every mode before and after on the rest.
    ``groups="anatomical"``: muscles without EMG too, through the anatomical groups
    (``calibration.strength_groups``); "none": the EMG-mapped muscles only."""
    from ..errors import ConfigError
    from .inputs import emg_for, stride_configs
    from .prepare import prepare

    log = log or (lambda msg: None)
    if groups not in ("none", "anatomical"):
        raise ConfigError(f"groups must be 'none' or 'anatomical', not {groups!r}")
    if not 0 < calibrate_on < strides:
        raise ConfigError(f"calibrate_on must be between 1 and strides - 1 ({strides - 1}) so that strides are "
                          "left to evaluate on")
    import dataclasses

    from ..config import CalibratedSpec

    # calibration starts from the model: a calibrated configuration's [calibrated] factors (its
    # lengths, which prepare would apply) are not the baseline, they are what is calibrated again
    cfg = dataclasses.replace(cfg, calibrated=CalibratedSpec())
    configs = stride_configs(cfg, strides)
    table, mapping = emg_for(cfg)
    prepared = []
    for k, c in enumerate(configs):
        log(f"preparing stride {k + 1}/{len(configs)} ({c.trial.start:.2f}-{c.trial.end:.2f} s; OpenSim, unless cached)")
        prepared.append(prepare(c, cache=cache))
    trials = [t for t, _ in prepared]
    cal, held = trials[:calibrate_on], trials[calibrate_on:]
    if cfg.emg.scale == "fit":  # fitted once, on the first calibration stride: never on a stride evaluated
        from .emg_scales import first_stride_scales

        scaled = first_stride_scales(configs[0], cal[0], cache=cache, log=log)  # it logs the scales
        log("EMG scales: those fitted on calibration stride 1 (no evaluated stride takes part in the fit)")
        cfg = dataclasses.replace(cfg, emg=scaled)
        table, mapping = emg_for(cfg)
    muscles = tuple(m for ms in mapping.channels.values() for m in ms)
    grouped = strength_groups(cal[0], muscles, cfg.trial.leg) if groups == "anatomical" else None
    if grouped is not None:
        log("muscles without EMG: " + "; ".join(
            [f"{', '.join(v)} tied to {m}" for m, v in grouped.tied.items()]
            + [f"{g} ({', '.join(v)}) one factor" for g, v in grouped.free.items()]))
    tables = [None] * len(cal)
    if lengths:
        from ..opensim_io.lengths import length_tables
        from .prepare import prepare_spec, trial_files

        tables = [length_tables(prepare_spec(c), trial_files(c), t, muscles, points=length_grid, log=log, cache=folder)
                  for c, (t, folder) in zip(configs[:calibrate_on], prepared[:calibrate_on])]
    what = ["strengths"] + (["activation dynamics"] if dynamics else []) + (["lengths"] if lengths else [])
    extra = "" if grouped is None else (f" (+{sum(map(len, grouped.tied.values()))} tied, "
                                        f"+{len(grouped.free)} group factors)")
    log(f"calibrating {', '.join(what)} of {len(muscles)} EMG-mapped muscles{extra} on {len(cal)} stride(s) "
        f"({objective}, {mode}); "
        f"evaluating on {len(held)}")
    from .inputs import emg_dynamics

    e = cfg.emg
    assisted = (e.assisted_alpha, e.assisted_beta, e.assisted_gamma)
    # not calibrated: the configured [emg] dynamics (or none) hold before and after; calibrated: the
    # uncalibrated model starts from the paper's initial values (A = -0.1, C1 = C2 = -0.5)
    configured = None if dynamics else emg_dynamics(cfg)
    result = calibrate([CalibrationTrial(t, table, mapping, lengths=lt, dynamics=configured) for t, lt in zip(cal, tables)],
                       muscles, mode=mode, calibrate_dynamics=dynamics, objective=objective, jcf_joint=jcf_joint,
                       maxiter=maxiter, seed=seed, calibrate_lengths=lengths, log=log, assisted=assisted,
                       groups=grouped)
    if result.lengths:  # the search read the tables off a grid: re-tabulate the result with OpenSim
        from ..opensim_io.lengths import with_lengths
        from .prepare import prepare_spec, trial_files

        cal = [with_lengths(prepare_spec(c), trial_files(c), t, result.lengths) for c, t in zip(configs, cal)]
        held = [with_lengths(prepare_spec(c), trial_files(c), t, result.lengths)
                for c, t in zip(configs[calibrate_on:], held)]
        result.objective_after_exact = objective_at([CalibrationTrial(t, table, mapping, dynamics=configured) for t in cal],
                                                    result, mode=mode, objective=objective, jcf_joint=jcf_joint,
                                                    assisted=assisted)
        log(f"objective at the calibrated lengths: {result.objective_after:.4g} on the grid, "
            f"{result.objective_after_exact:.4g} with OpenSim's tables")
    log(f"objective {result.objective_before:.4g} -> {result.objective_after:.4g} in {result.seconds:.1f} s "
        f"({result.evaluations} evaluations)")
    before_dyn = ActivationDynamics() if dynamics else configured
    baseline = ("uncalibrated: model strengths, the paper's initial activation dynamics A = -0.1, C1 = C2 = -0.5"
                if dynamics else "uncalibrated: model strengths, " + (f"the configured [emg] dynamics {configured}"
                                                                      if configured else "EMG without activation dynamics"))
    kw = {"alpha": assisted[0], "beta": assisted[1], "gamma": assisted[2]}
    evaluation = held_out_metrics(trials[calibrate_on:], held, table, mapping, result, before_dyn, configured, kw)
    report = CalibrationReport(result, [t.name for t in cal], evaluation, objective, mode, jcf_joint,
                               held_out_statistics(evaluation, jcf_joint, cfg.trial.leg), baseline)
    if write_config:
        from ..store import write_text_atomic

        write_text_atomic(write_config, calibrated_config_text(cfg, report))
        log(f"calibrated configuration written: {write_config}")
    return report


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def _toml_key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def toml_text(raw: dict) -> str:
    """A configuration dict as TOML (top-level keys, then tables; arrays of tables as [[...]])."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in raw.items() if not isinstance(v, dict)]
    for section, table in raw.items():
        if not isinstance(table, dict):
            continue
        lines.append(f"\n[{section}]")
        arrays = {k: v for k, v in table.items() if isinstance(v, list) and v and all(isinstance(x, dict) for x in v)}
        for k, v in table.items():
            if k not in arrays:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in arrays.items():
            for item in v:
                lines.append(f"\n[[{section}.{k}]]")
                lines += [f"{_toml_key(a)} = {_toml_value(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


def calibrated_config_text(cfg, report: CalibrationReport) -> str:
    """The configuration with the calibration's results: ``[calibrated] strength`` per muscle,
    ``fibre_length`` and ``tendon_slack_length`` per muscle when lengths were calibrated, and,
    when calibrated, the activation dynamics in ``[emg]``; ``run``, ``modes`` and ``diagnose``
    read it like any configuration (``mcmc-coord calibrate --write-config``)."""
    import tomllib
    from pathlib import Path

    raw = tomllib.loads(Path(cfg.source).read_text()) if cfg.source and Path(cfg.source).is_file() else cfg.to_dict()
    raw.pop("source", None)
    r = report.calibration
    raw["name"] = f"{cfg.name}_calibrated"
    if r.dynamics:
        raw.setdefault("emg", {}).update({"activation_dynamics": True, "shape": r.dynamics["shape"],
                                          "c1": r.dynamics["c1"], "c2": r.dynamics["c2"]})
    calibrated = {"strength": {m: round(float(f), 6) for m, f in r.strength.items()}}
    if r.lengths:  # muscle -> (fibre, tendon slack) factors, as with_lengths took them
        calibrated["fibre_length"] = {m: round(float(f), 6) for m, (f, _) in r.lengths.items()}
        calibrated["tendon_slack_length"] = {m: round(float(t), 6) for m, (_, t) in r.lengths.items()}
    exact = "" if r.objective_after_exact is None else f" ({r.objective_after_exact:.4g} with OpenSim's tables)"
    grouped = "" if r.groups is None else "; muscles without EMG through anatomical groups (" + "; ".join(
        ([f"tied: {', '.join(r.groups.tied)}"] if r.groups.tied else [])
        + ([f"one factor each: {', '.join(r.groups.free)}"] if r.groups.free else [])) + ")"
    calibrated["source"] = (f"mcmc-coord calibrate: {report.objective} ({report.mode}, {report.jcf_joint}) on "
                            f"{', '.join(report.calibration_trials)}; objective {r.objective_before:.4g} -> "
                            f"{r.objective_after:.4g}{exact}{grouped}")
    raw["calibrated"] = calibrated
    head = (f"# Calibrated by `mcmc-coord calibrate` from {cfg.source or cfg.name} (the EMG-informed HJCF paper, eqs. 3-4):\n"
            "# [calibrated] strength = per-muscle factors on the maximum isometric force; fibre_length and\n"
            "# tendon_slack_length = per-muscle factors on those lengths (when calibrated); [emg] dynamics when calibrated.\n")
    return head + toml_text(raw)
