"""What a configuration asks of the optimisation, as solver inputs for a prepared trial.

The condition's activation bounds (floor, EMG tolerance band), its EMG ratio and equal-activation
ties, the ``[objective]`` contact term and the ``[calibrated]`` strengths: each a function of
(configuration, trial) returning plain arrays or ``solve`` objects (None when not asked for).
``solver_conditions`` gathers them, with the report mode and reserve weight, into one
``SolverConditions``: every solve of a run (its chunks, a tempered sampler's target solves) builds
its ``SOProblem`` from it, so no solve can leave one of them out. ``check_inputs`` is the run's
checks of its input files that need no OpenSim.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from . import datasets
from .config import RunConfig
from .emg import check_emg_inputs, emg_targets_for


@dataclass(frozen=True)
class SolverConditions:
    """Everything but the weights that a run's SO problems share (picklable: chunks carry it).

    bounds: (lb, ub), each (F, M), or None for [0, 1]; ties: ``solve.Ties`` or None; contact:
    ``solve.ContactTerm`` or None; strength: (M,) factors on the max isometric force or None.
    """

    report: str = "consistent"
    reserve_weight: float = 1.0
    bounds: tuple[Any, Any] | None = None
    ties: Any = None
    contact: Any = None
    strength: Any = None

    def problem(self, weights):
        """The ``SOProblem`` of (S, M) ``weights`` under these conditions."""
        import numpy as np

        from .solve import SOProblem

        strength = None if self.strength is None else np.broadcast_to(self.strength, np.shape(weights))
        return SOProblem(weights, bounds=self.bounds, reserve_weight=self.reserve_weight, report=self.report,
                         ties=self.ties, contact=self.contact, strength=strength)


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
    from .emg import tracking_bounds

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
    from .emg import ties_for

    return ties_for(cfg, trial, data_root)


def objective_contact(cfg: RunConfig, trial):
    """The ``[objective] contact`` term on the analysed leg's joint (``solve.ContactTerm``), or None."""
    c = cfg.objective.contact
    if not c.alpha > 0:
        return None
    from .curves import joint_for
    from .solve import ContactTerm

    return ContactTerm(joint_for(trial.joints, c.joint, trial.leg), c.form, c.alpha)


def calibrated_strength(cfg: RunConfig, trial):
    """(M,) factors of ``[calibrated] strength`` (muscle -> factor), or None."""
    if not cfg.calibrated.active:
        return None
    import numpy as np

    from .errors import ConfigError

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
    from .input_checks import check_trial_files
    from .samplers import read_weight_file

    check_trial_files(cfg, data_root)
    if cfg.run.condition == "emg_constrained":
        check_emg_inputs(cfg, data_root, log=lambda msg: None)  # the run logs the warnings again
    if cfg.run.sampler == "replay":
        read_weight_file(datasets.path(cfg, cfg.run.weight_file, "run.weight_file", data_root))
