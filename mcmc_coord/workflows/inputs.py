"""A configuration's inputs, resolved once for the layers below: the EMG it names (table, channel
mapping, activation dynamics, processing route), the stances of its recording, and its solver
conditions (activation bounds with the EMG tolerance band, EMG pair ties, the contact term, the
calibrated strengths) as one ``SolverConditions``; plus the run's input checks that need no
OpenSim (``check_inputs``: bad EMG or a missing weight file fails in a second, not after prepare).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..conditions import SolverConditions
from ..curves import STANCE_THRESHOLD_N, contact_blocks
from ..config import RunConfig
from ..emg import ActivationDynamics, EMGMapping, channel_targets, emg_targets, pair_ties, read_emg
from ..errors import ConfigError
from ..formats import Table
from .paths import config_path


def _emg_table(cfg: RunConfig, data_root=None) -> tuple[Table, dict]:
    """The configuration's EMG as the solver reads it, and the route it took: the file's
    envelopes as they are (``processed``), or the seed's chain over the raw signal (``raw``)."""
    e = cfg.emg
    if not (e.file or cfg.trial.emg):
        raise ConfigError(f"{cfg.name}: no EMG file in the configuration (trial.emg or emg.file)")
    table = read_emg(config_path(cfg, e.file or cfg.trial.emg, "emg.file" if e.file else "trial.emg", data_root))
    if e.processing != "raw":
        return table, {"route": "processed", "note": "the file's normalised envelopes are used as they are"}
    from ..emg_processing import EnvelopeSpec, processed_table

    others = [read_emg(config_path(cfg, f, "emg.normalise_over", data_root)) for f in e.normalise_over]
    spec = EnvelopeSpec(tuple(e.bandpass_hz), e.lowpass_hz, 2, e.electromechanical_delay_s)
    return processed_table(table, list(e.channels), others, spec)


def emg_for(cfg: RunConfig, data_root=None) -> tuple[Table, EMGMapping]:
    """The configuration's EMG table and channel mapping."""
    e = cfg.emg
    if not e.channels:
        raise ConfigError(f"{cfg.name}: no [emg.channels] in the configuration")
    table = _emg_table(cfg, data_root)[0]
    scale = dict(e.scale) if isinstance(e.scale, dict) else {}
    return table, EMGMapping({c: tuple(ms) for c, ms in e.channels.items()}, scale)


def emg_route(cfg: RunConfig, data_root=None) -> dict:
    """Which processing route the configuration's EMG takes, for the run's info: ``processed``
    (the file's envelopes as they are) or ``raw`` (the seed's chain, with its settings)."""
    return _emg_table(cfg, data_root)[1]


def emg_dynamics(cfg: RunConfig):
    """The configured activation dynamics, or None."""
    e = cfg.emg
    return ActivationDynamics(e.c1, e.c2, e.shape, e.delay_s) if e.activation_dynamics else None


def window_frame_times(cfg: RunConfig, data_root=None):
    """The frame times prepare will analyse, from the coordinates file alone (``strides.window_rows``);
    None when the window is not in the file (prepare reports that)."""
    from ..errors import PrepareError
    from ..formats import read_storage
    from ..strides import window_rows

    t = cfg.trial
    time = read_storage(config_path(cfg, t.coordinates, "trial.coordinates", data_root)).time
    if time.size < 2:
        return None
    try:
        return time[window_rows(time, t.start, t.end, "", t.frame_stride)]
    except PrepareError:
        return None


def check_emg_inputs(cfg: RunConfig, data_root=None, log=print) -> None:
    """Every EMG check that needs no model, before OpenSim: channels in the file, EMG covering the
    window, no NaN in it (nor, with activation dynamics, too close before it), no channel zero
    throughout. Mapped muscle names are checked after prepare (they need the model)."""
    table, mapping = emg_for(cfg, data_root)
    frames = window_frame_times(cfg, data_root)
    if frames is None:
        return
    for w in channel_targets(table, mapping, frames, emg_dynamics(cfg))[1]:
        log(f"warning: {w}")


def emg_targets_for(cfg: RunConfig, trial, data_root=None):
    """The configuration's EMG on the trial's frames and muscles, with its activation dynamics
    when configured (``emg.EMGTargets``)."""
    table, mapping = emg_for(cfg, data_root)
    return emg_targets(table, mapping, trial.muscles, trial.time, emg_dynamics(cfg))


def ties_for(cfg: RunConfig, trial, data_root=None):
    """The configuration's pair constraints on the trial's frames (None without pairs)."""
    e = cfg.emg
    if not (e.ratio_pairs or e.equal_pairs):
        return None
    values = None
    if any(p[2] == "emg" for p in e.ratio_pairs):
        values = emg_targets_for(cfg, trial, data_root).values
    ties = pair_ties(e.ratio_pairs, e.equal_pairs, trial.muscles, values, e.ratio_threshold)
    if ties.ratio.shape[0] != trial.n_frames:  # fixed ratios only: one row for every frame
        from dataclasses import replace

        ties = replace(ties, ratio=np.broadcast_to(ties.ratio[:1], (trial.n_frames, ties.ratio.shape[1])).copy())
    return ties


def stance_windows(cfg: RunConfig, data_root=None, threshold: float = STANCE_THRESHOLD_N, pre: float = 0.02,
                   post: float = 0.10) -> list[tuple[float, float]]:
    """Every complete stance of the analysed foot in the recording, as (start, end) windows padded
    like the reference run (20 ms before heel strike, 100 ms after toe-off), kept inside the
    coordinates' time range."""
    from ..formats import read_external_loads, read_storage

    t = cfg.trial
    specs = t.external_forces or read_external_loads(config_path(cfg, t.external_loads, "trial.external_loads",
                                                                   data_root))[0]
    grf = read_storage(config_path(cfg, t.grf, "trial.grf", data_root))
    kin = read_storage(config_path(cfg, t.coordinates, "trial.coordinates", data_root))
    fy = sum(grf.column(s.force_identifier + "y") for s in specs if s.applied_to_body.endswith("_" + cfg.trial.leg))
    windows = []
    for first, stop in contact_blocks(np.asarray(fy), threshold):
        if first == 0 or stop == len(grf.time):  # cut by the recording: no heel strike or no toe-off
            continue
        start, end = grf.time[first] - pre, grf.time[stop - 1] + post
        if start >= kin.time[0] and end <= kin.time[-1]:
            windows.append((round(float(start), 4), round(float(end), 4)))
    return windows


def stride_configs(cfg: RunConfig, n: int, data_root=None) -> list[RunConfig]:
    """``n`` consecutive stance windows starting with the configured one (or the next)."""
    windows = [w for w in stance_windows(cfg, data_root) if w[1] > cfg.trial.start]
    if len(windows) < n:
        raise ConfigError(f"the recording holds {len(windows)} complete stances after {cfg.trial.start} s; asked for {n}")
    out = []
    for start, end in windows[:n]:
        trial = dataclasses.replace(cfg.trial, start=start, end=end, name=f"{cfg.trial.name}@{start:.2f}")
        out.append(dataclasses.replace(cfg, trial=trial))
    return out


def solver_conditions(cfg: RunConfig, trial, data_root=None, log=print) -> SolverConditions:
    """The run's ``SolverConditions``: bounds, ties, contact term and strengths the configuration asks for."""
    return SolverConditions(cfg.run.report, cfg.reserves.weight, condition_bounds(cfg, trial, data_root, log),
                            condition_ties(cfg, trial, data_root), objective_contact(cfg, trial),
                            calibrated_strength(cfg, trial))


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
    from ..emg import tracking_bounds

    targets = emg_targets_for(cfg, trial, data_root)
    for w in targets.warnings:
        log(f"warning: {w}")
    lb, ub = tracking_bounds(targets, cfg.emg.tolerance)
    if floor is not None:
        lb = np.maximum(lb, floor[0])
        ub = np.maximum(ub, lb)
    return lb, ub


def condition_ties(cfg: RunConfig, trial, data_root=None):
    """The EMG ratio and equal-activation pairs of the emg_constrained condition (``[emg]
    ratio_pairs``, ``equal_pairs``) as ``solve.Ties``; None otherwise."""
    if cfg.run.condition != "emg_constrained":
        return None
    return ties_for(cfg, trial, data_root)


def objective_contact(cfg: RunConfig, trial):
    """The ``[objective] contact`` term on the analysed leg's joint (``solve.ContactTerm``), or None."""
    c = cfg.objective.contact
    if not c.alpha > 0:
        return None
    from ..curves import joint_for
    from ..solve import ContactTerm

    return ContactTerm(joint_for(trial.joints, c.joint, trial.leg), c.form, c.alpha)


def calibrated_strength(cfg: RunConfig, trial):
    """(M,) factors of ``[calibrated] strength`` (muscle -> factor), or None."""
    if not cfg.calibrated.strength:  # the lengths are prepare's (workflows.prepare.prepare)
        return None
    import numpy as np

    from ..errors import ConfigError

    unknown = sorted(set(cfg.calibrated.strength) - set(trial.muscles))
    if unknown:
        raise ConfigError(f"calibrated.strength names muscle(s) not in the model: {', '.join(unknown)}")
    factors = np.ones(trial.n_muscles)
    for m, f in cfg.calibrated.strength.items():
        factors[trial.muscles.index(m)] = f
    return factors


def check_inputs(cfg: RunConfig, data_root=None, log=print) -> None:
    """The run's input checks that need no OpenSim; ``run_config`` calls it before prepare, so bad
    EMG or a missing weight file fails in a second, not after the trial is prepared."""
    from ..samplers import read_weight_file
    from .paths import check_trial_files

    check_trial_files(cfg, data_root)
    if cfg.run.condition == "emg_constrained":
        check_emg_inputs(cfg, data_root, log=lambda msg: None)  # the run logs the warnings again
    if cfg.run.sampler == "replay":
        read_weight_file(config_path(cfg, cfg.run.weight_file, "run.weight_file", data_root))
