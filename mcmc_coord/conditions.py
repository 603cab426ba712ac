"""What a run asks of the optimisation beside the weights: ``SolverConditions`` (report mode,
reserve weight, activation bounds, EMG ties, contact term, strengths). Every solve of a run (its
chunks, a tempered sampler's target solves) builds its ``SOProblem`` from one, so no solve can
leave one of them out. ``workflows.inputs.solver_conditions`` makes it from a configuration.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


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
