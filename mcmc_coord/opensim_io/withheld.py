"""Withheld-effect test data: "measured" loads made by OpenSim's own tools on models that carry one
known effect, so the diagnosis can be scored on a case whose answer it is not told.

Generation never uses this project's solver: OpenSim's StaticOptimization (tight IPOPT
convergence) and JointReaction run on the trial's model with the effect applied (muscle group
strengths changed in the model, or the tool's activation exponent), and the reaction-load storage
is the measurement.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..specs import PrepareSpec, TrialFiles
from ..trial import PreparedTrial
from .reference_tools import run_opensim_so


@dataclass(frozen=True)
class WithheldCase:
    name: str
    family: str  # the effect name the diagnosis should report ("none" for a control)
    value: float | None = None  # scale for strength effects, p for the cost exponent


#: strength families (moment-arm groups) and magnitudes of the confusion matrix
FAMILIES = ("knee_crossing", "hip_abductors", "hip_extensors", "ankle_plantarflexors")
MAGNITUDES = (0.8, 0.65, 0.5)

#: the shipped confusion-matrix cases. A passive-force case is not made: OpenSim's
#: StaticOptimization tool ignores passive fibre force (it uses the rigid-tendon active force per
#: activation), so a model with scaled passive force gives the tool's output unchanged and the
#: case would be a second control.
CASES = (
    WithheldCase("control", "none"),
    *(WithheldCase(f"{g}_{m:.2f}", f"strength:{g}", m) for g in FAMILIES for m in MAGNITUDES),
    WithheldCase("cost_exponent_3", "cost_exponent", 3.0),
)


def generate(case: WithheldCase, spec: PrepareSpec, files: TrialFiles, trial: PreparedTrial, out_dir: Path) -> Path:
    """OpenSim SO + JR on the trial's model carrying the case's effect; returns the reaction storage
    (made again only when it is missing from ``out_dir``)."""
    from ..effects import all_groups

    strength, exponent = None, 2.0
    if case.family.startswith("strength:"):
        members = all_groups(trial)[case.family.split(":", 1)[1]]
        strength = {m: case.value for m in members}
    elif case.family == "cost_exponent":
        exponent = case.value
    done = Path(out_dir) / f"{case.name.replace('.', 'p')}_jr_JointReaction_ReactionLoads.sto"
    if done.is_file():
        return done
    out = run_opensim_so(spec, files, out_dir, exponent=exponent, strength=strength, joints=trial.joints,
                         convergence=1e-7, max_iterations=1000, name=f"{case.name}")
    return out.reaction
