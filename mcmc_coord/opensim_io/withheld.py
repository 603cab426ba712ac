"""Withheld-effect test data: "measured" loads made by OpenSim's own tools on models that carry one
known effect, so the diagnosis can be scored on a case whose answer it is not told.

Generation never uses this project's solver: OpenSim's StaticOptimization (tight IPOPT
convergence) and JointReaction run on the trial's model with the effect applied (muscle group
strengths changed in the model, or the tool's activation exponent), and the reaction-load storage
is the measurement.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..config import RunConfig
from ..trial import PreparedTrial
from .reference_tools import run_opensim_so


@dataclass(frozen=True)
class WithheldCase:
    name: str
    family: str  # the effect name the diagnosis should report ("none" for a control)
    value: float | None = None  # scale for strength effects, p for the cost exponent
    groups: dict = field(default_factory=dict)


#: the shipped confusion-matrix cases
CASES = (
    WithheldCase("control", "none"),
    WithheldCase("knee_extensors_0.70", "strength:knee_extensors", 0.70),
    WithheldCase("hip_abductors_1.30", "strength:hip_abductors", 1.30),
    WithheldCase("ankle_plantarflexors_0.70", "strength:ankle_plantarflexors", 0.70),
    WithheldCase("hip_extensors_0.75", "strength:hip_extensors", 0.75),
    WithheldCase("cost_exponent_3", "cost_exponent", 3.0),
)


def generate(case: WithheldCase, cfg: RunConfig, trial: PreparedTrial, out_dir: Path) -> Path:
    """OpenSim SO + JR on the trial's model carrying the case's effect; returns the reaction storage."""
    from ..effects import muscle_groups

    strength, exponent = None, 2.0
    if case.family.startswith("strength:"):
        members = muscle_groups(trial)[case.family.split(":", 1)[1]]
        strength = {m: case.value for m in members}
    elif case.family == "cost_exponent":
        exponent = case.value
    out = run_opensim_so(cfg, out_dir, exponent=exponent, strength=strength, joints=trial.joints,
                         convergence=1e-7, max_iterations=1000, name=f"{case.name}")
    return out["reaction"]
