"""Solution statistics, and the tempered targets built on them.

A target favours high or low values of one statistic of the solution:

- a joint's contact force: ``knee_impulse_low``, ``hip_peak_high``, ... (``<joint>_<statistic>_<direction>``
  with joint ``hip | knee | ankle | patellofemoral`` of the analysed leg, statistic ``peak`` (BW)
  or ``impulse`` (BW s, trapezoid over the window));
- a weighted sum of joints' statistics, as a table: ``{terms = {knee = 1.0, hip = 0.5},
  statistic = "peak", direction = "low"}`` favours a low knee peak and penalises the hip peak
  rising with it (the value is ``sum coefficient * statistic``; a negative coefficient rewards
  that joint rising);
- the summed force of muscles: ``force:glmed+glmin_impulse_high``, or
  ``{muscles = ["glmed", "glmin"], statistic = "impulse", direction = "high"}`` (BW, BW s); a
  name matches the analysed leg's muscle of that name or, failing that, every one it begins
  (``glmed``: glmed1-3).

The table form ``{joint = "knee", statistic = "impulse", direction = "low"}`` is the same as
``knee_impulse_low``. ``parse_target`` needs no trial (configuration checks use it);
``resolve`` names the result columns on a trial. Statistics are computed from the result columns
exactly as they are stored (float32), so a resumed run recomputes them bit for bit from Parquet.

The log density is ``sign * beta * value / value(all ones)`` (``tempering.LinearTarget``). The
``mcmc`` sampler's ``SolutionTarget`` solves its proposals itself; the ``tempering`` sampler gets
the statistic back from the chunk tasks that write the results (``edge_run``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .target_spec import TargetError, TargetSpec, parse_target

# --- on a trial -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetStatistic:
    """The statistic of a spec on one trial, from result columns: picklable, so a chunk task
    computes it beside the results it writes, and the client recomputes it from Parquet."""

    spec: TargetSpec
    columns: tuple[str, ...]  # result columns (jcf_<joint>_res or force_<muscle>), N
    coefficients: tuple[float, ...]  # per column (muscles: 1, summed before the statistic)
    body_weight_n: float
    time: tuple[float, ...]

    def from_curves(self, curves: dict[str, np.ndarray]) -> np.ndarray:
        """(S,) statistic from {column: (S, F) N}."""
        from .curves import impulse, peak

        time = np.asarray(self.time)
        stat = peak if self.spec.statistic == "peak" else (lambda c: impulse(time, c))
        bw = [np.asarray(curves[c], dtype=np.float64) / self.body_weight_n for c in self.columns]
        if self.spec.muscles:
            return stat(sum(bw))
        return sum(k * stat(c) for k, c in zip(self.coefficients, bw))

    def from_table(self, table) -> np.ndarray:
        """(S,) from a sample-major result table (rows (s, f), as ``store.result_table`` writes)."""
        F = len(self.time)
        return self.from_curves({c: table.column(c).to_numpy().reshape(-1, F) for c in self.columns})


def resolve(spec: TargetSpec, trial) -> TargetStatistic:
    """The result columns of ``spec`` on ``trial`` (analysed leg); ``TargetError`` if a muscle
    name matches none."""
    from .curves import joint_for

    if spec.muscles:
        leg = trial.leg_muscles
        stems = {m: m[: -len(trial.leg) - 1] for m in leg}
        chosen = []
        for name in spec.muscles:
            exact = [m for m in leg if stems[m] == name or m == name]
            found = exact or [m for m in leg if stems[m].startswith(name)]
            if not found:
                raise TargetError(f"target muscle {name!r} matches no muscle of leg {trial.leg}")
            chosen += [m for m in found if m not in chosen]
        columns, coefficients = tuple(f"force_{m}" for m in chosen), (1.0,) * len(chosen)
    else:
        columns = tuple(f"jcf_{joint_for(trial.joints, kind, trial.leg)}_res" for kind, _ in spec.joints)
        coefficients = tuple(c for _, c in spec.joints)
    return TargetStatistic(spec, columns, coefficients, float(trial.body_weight_n), tuple(float(t) for t in trial.time))


def statistic_of_solution(stat: TargetStatistic, trial, sim) -> np.ndarray:
    """The statistic of a solved batch (``solve.Simulation``), through the stored (float32) columns."""
    from .store import stored_curves

    return stat.from_curves(stored_curves(trial, sim.solution, sim.loads, stat.columns, sim.problem.report))


@dataclass(frozen=True)
class SolutionTarget:
    """For the ``mcmc`` sampler: log pi(w) = sign * beta * statistic(w) / statistic(all ones),
    solving the proposals itself under the run's solver conditions (bounds, ties, contact term,
    strengths: the problems its results are stored from)."""

    statistic: TargetStatistic
    sign: float
    beta: float
    reference: float
    sampled: tuple[str, ...]
    conditions: Any = None  # conditions.SolverConditions; None: the plain problem

    def values(self, weights: np.ndarray, trial) -> np.ndarray:
        from .conditions import SolverConditions
        from .samplers import expand_weights
        from .solve import require_optimal, simulate

        problem = (self.conditions or SolverConditions()).problem(expand_weights(trial.muscles, self.sampled, weights))
        sim = require_optimal(simulate(trial, problem), f"target {self.statistic.spec.name}")
        return statistic_of_solution(self.statistic, trial, sim)

    def __call__(self, weights: np.ndarray, trial) -> np.ndarray:
        return self.sign * self.beta * self.values(weights, trial) / abs(self.reference)


def make_target(name, beta: float, trial, sampled: tuple[str, ...], conditions=None) -> SolutionTarget | None:
    """The ``mcmc`` sampler's target for ``run.target`` (None: uniform) under ``conditions``."""
    spec = parse_target(name)
    if spec is None:
        return None
    stat = resolve(spec, trial)
    probe = SolutionTarget(stat, spec.sign, beta, 1.0, sampled, conditions)
    reference = float(probe.values(np.ones((1, len(sampled))), trial)[0])
    return SolutionTarget(stat, spec.sign, beta, reference, sampled, conditions)
