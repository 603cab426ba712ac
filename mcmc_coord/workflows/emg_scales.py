"""A configuration's EMG amplitude scales for a run: fitted once on held-out stances of the
subject (``emg_scale.fit_scales``) and kept in ``RUN/emg/<trial>-scales.json``, so a resume reads
them back and the scales never change within a run folder; a table or ``"none"`` is used as given.
"""
from __future__ import annotations

import numpy as np

from ..emg_scale import CalibrationFrames, ScaleSettings, fit_scales, leg_reserve_max
from .paths import config_path


def calibration_windows(cfg, data_root=None, n: int = 2) -> tuple[list[tuple[float, float]], bool]:
    """Up to ``n`` stance windows of the recording that do not overlap the analysed window,
    nearest to it first; (windows, held_out). When the recording holds no other complete
    stance, the analysed window itself (held_out False: the fit is in-sample)."""
    from .inputs import stance_windows

    t = cfg.trial
    try:
        stances = stance_windows(cfg, data_root)
    except Exception:  # a recording without a GRF stance detection (no complete stance)
        stances = []
    others = [w for w in stances if w[1] <= t.start or w[0] >= t.end]
    others.sort(key=lambda w: abs(w[0] - t.start))
    if not others:
        return [(t.start, t.end)], False
    return sorted(others[:n]), True


def _window_config(cfg, window):
    import dataclasses

    start, end = window
    if (start, end) == (cfg.trial.start, cfg.trial.end):
        return cfg
    trial = dataclasses.replace(cfg.trial, start=start, end=end, name=f"{cfg.trial.name}@{start:.2f}")
    return dataclasses.replace(cfg, trial=trial)


def _unscaled(cfg):
    import dataclasses

    return dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, scale="none"))


def reference_reserves(cfg, trial, data_root=None) -> float:
    """The analysed leg's largest reserve of the EMG-constrained reference solution (all weights 1)
    under ``cfg``'s scales."""
    import dataclasses

    from ..solve import simulate
    from .inputs import solver_conditions

    c = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, condition="emg_constrained"))
    cond = solver_conditions(c, trial, data_root, log=lambda msg: None)
    return leg_reserve_max(trial, simulate(trial, cond.problem(np.ones((1, trial.n_muscles)))).solution)


def fit_config_scales(cfg, trial, cache=None, data_root=None, log=print) -> dict:
    """Fit ``cfg``'s channel scales (``[emg] scale = "fit"``) on its calibration windows; returns
    the record the run keeps (scales, bounds, windows, whether held out, reserves before/after on
    the analysed trial)."""
    import dataclasses

    from ..effects import apply_effects
    from ..emg import channel_targets
    from ..solve import solve
    from .inputs import emg_dynamics, emg_for, solver_conditions
    from .prepare import prepare

    e = cfg.emg
    if e.scale_calibration == "analysed":
        windows, held_out = [(cfg.trial.start, cfg.trial.end)], False
    else:
        windows, held_out = calibration_windows(cfg, data_root, e.calibration_strides)
    table, mapping = emg_for(_unscaled(cfg), data_root)
    frames, starts = [], []
    for w in windows:
        wc = _window_config(cfg, w)
        tr = trial if wc is cfg else apply_effects(prepare(wc, cache=cache, data_root=data_root)[0], cfg.effects)
        emg, _ = channel_targets(table, mapping, tr.time, emg_dynamics(cfg))
        index = {m: i for i, m in enumerate(tr.muscles)}
        muscles = tuple(np.array([index[m] for m in mapping.channels[c]]) for c in mapping.channels)
        frames.append(CalibrationFrames(tr, emg, muscles))
        free = dataclasses.replace(wc, run=dataclasses.replace(wc.run, condition="unconstrained"))
        starts.append(solve(tr, solver_conditions(free, tr, data_root, log=lambda msg: None)
                            .problem(np.ones((1, tr.n_muscles)))).activations[0])
    lo, hi = e.scale_bounds
    unmapped = max(cfg.run.levels) if e.scale_unmapped_weight == "max_level" else float(e.scale_unmapped_weight)
    settings = ScaleSettings(lo, hi, e.scale_reserve_weight, e.scale_gamma, e.tolerance, unmapped_weight=unmapped)
    fit = fit_scales(tuple(mapping.channels), frames, settings, start=starts)
    fitted = dataclasses.replace(cfg, emg=dataclasses.replace(e, scale=fit.as_dict()))
    before, after = reference_reserves(_unscaled(cfg), trial, data_root), reference_reserves(fitted, trial, data_root)
    record = {"source": "fit", "scales": fit.as_dict(), "bounds": [lo, hi],
              "upper_used": {c: float(u) for c, u in zip(fit.channels, fit.upper)}, "at_bound": list(fit.at_bound),
              "calibration_windows": [list(w) for w in windows], "held_out": held_out, "frames": fit.frames,
              # what was done ("analysed" when held-out stances were asked for but the recording holds
              # none) beside what the configuration asked
              "calibration": "held_out" if held_out else "analysed", "calibration_configured": e.scale_calibration,
              "reserve_weight": e.scale_reserve_weight, "gamma": e.scale_gamma, "tolerance": e.tolerance,
              "unmapped_weight": unmapped, "reference_leg_reserve_nm": {"unscaled": before, "scaled": after}}
    where = ("held-out stance(s)" if held_out else "analysed stance (in-sample, as configured)"
             if e.scale_calibration == "analysed" else "analysed stance (in-sample: no other stance)")
    log(f"EMG scales fitted on {len(windows)} {where} "
        f"({fit.frames} frames): " + ", ".join(f"{c} {s:.3f}" for c, s in fit.as_dict().items())
        + f"; reference solution's largest {trial.leg}-leg reserve {before:.2f} -> {after:.2f} N.m")
    return record


def scales_path(run_folder, trial_name: str):
    """Where a run folder keeps a trial's fitted scales."""
    from ..store import RunLayout

    return RunLayout(run_folder).emg_scales(trial_name)


def resolve_scales(cfg, trial, run_folder=None, cache=None, data_root=None, log=print):
    """(configuration with fixed scales, record) for a run: ``"fit"`` is fitted once and kept in
    ``RUN/emg/<trial>-scales.json`` (a resume reads it back, so the scales never change within a
    run folder); a table or ``"none"`` is used as given."""
    import dataclasses
    import json

    e = cfg.emg
    if e.scale != "fit":
        scales = dict(e.scale) if isinstance(e.scale, dict) else {}
        return cfg, {"source": "configured" if scales else "none", "scales": scales}
    path = None if run_folder is None else scales_path(run_folder, trial.name)
    from ..digests import file_sha256

    # the trial's cache key covers only what OpenSim extraction reads: the EMG files and the solve
    # settings the fit depends on are keyed here
    emg_files = [config_path(cfg, f, "emg.file", data_root) for f in (e.file or cfg.trial.emg, *e.normalise_over) if f]
    key = {"trial_cache_key": trial.cache_key,
           "emg_sha256": [file_sha256(f) if f.is_file() else None for f in emg_files],  # a missing one: emg_for says so
           "run_reserve_weight": cfg.reserves.weight, "activation_floor": cfg.model.activation_floor,
           "channels": {c: list(m) for c, m in e.channels.items()},
           "bounds": list(e.scale_bounds), "strides": e.calibration_strides,
           "calibration": e.scale_calibration, "tolerance": e.tolerance,
           "reserve_weight": e.scale_reserve_weight, "gamma": e.scale_gamma, "processing": e.processing,
           "unmapped_weight": e.scale_unmapped_weight, "levels": list(cfg.run.levels),
           "dynamics": [e.activation_dynamics, e.c1, e.c2, e.shape, e.delay_s]}
    record = None
    if path is not None and path.is_file():
        stored = json.loads(path.read_text())
        if stored.get("key") == key:
            record = stored
            log(f"EMG scales read from {path}: " + ", ".join(f"{c} {s:.3f}" for c, s in record["scales"].items()))
    if record is None:
        record = {**fit_config_scales(cfg, trial, cache, data_root, log), "key": key}
        if path is not None:
            from ..store import write_json_atomic

            path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, record)
    return dataclasses.replace(cfg, emg=dataclasses.replace(e, scale=dict(record["scales"]))), record


def first_stride_scales(first_cfg, first_trial, cache=None, log=print):
    """The ``[emg]`` section with the scales fitted on one stride itself (in-sample), for work
    over several strides of a recording (``calibrate``, ``modes --strides``): the first stride
    stands for them all, so no held-out stance is left to fit on."""
    import dataclasses

    fit_on = dataclasses.replace(first_cfg, emg=dataclasses.replace(first_cfg.emg, scale_calibration="analysed"))
    return resolve_scales(fit_on, first_trial, cache=cache, log=log)[0].emg

