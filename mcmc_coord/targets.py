"""Solution statistics, and tempered Markov-chain targets built on them.

A target is a picklable callable ``(weights of the sampled muscles (B, m), trial) -> log density
(B,)``, so an executor can evaluate it next to a trial that is already on the worker.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analysis.curves import impulse, joint_for, peak
from .contact import joint_loads
from .samplers import expand_weights
from .solve import solve_window
from .trial import PreparedTrial


def solution_statistics(trial: PreparedTrial, weights: np.ndarray, report: str = "consistent") -> dict[str, np.ndarray]:
    """Peak (BW) and impulse (BW s) of the analysed knee's resultant contact force per weight vector."""
    sol = solve_window(trial, weights, report=report)
    loads = joint_loads(trial, sol.actuator_forces(report))
    knee = loads.in_body_weights()[:, :, trial.joints.index(joint_for(trial.joints, "knee", trial.leg))]
    return {"knee_peak": peak(knee), "knee_impulse": impulse(trial.time, knee)}


@dataclass(frozen=True)
class SolutionTarget:
    """log pi(w) = sign * beta * statistic(w) / statistic(all ones)."""

    statistic: str  # "knee_impulse" or "knee_peak"
    sign: float
    beta: float
    reference: float
    sampled: tuple[str, ...]

    def __call__(self, weights: np.ndarray, trial: PreparedTrial) -> np.ndarray:
        full = expand_weights(trial.muscles, self.sampled, weights)
        return self.sign * self.beta * solution_statistics(trial, full)[self.statistic] / self.reference


def make_target(name: str, beta: float, trial: PreparedTrial, sampled: tuple[str, ...]) -> SolutionTarget | None:
    if name == "uniform":
        return None
    statistic, _, direction = name.rpartition("_")
    reference = float(solution_statistics(trial, np.ones((1, trial.n_muscles)))[statistic][0])
    return SolutionTarget(statistic, 1.0 if direction == "high" else -1.0, beta, reference, sampled)
