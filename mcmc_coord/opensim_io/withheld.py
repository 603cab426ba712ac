"""Withheld-effect test data: "measured" loads made by OpenSim's own tools on models that carry one
known effect (or two at once), so the diagnosis can be scored on a case whose answer it is not told.

Generation never uses this project's solver: OpenSim's StaticOptimization (tight IPOPT
convergence) and JointReaction run on the trial's model with the effect applied (muscle group
strengths changed in the model, or the tool's activation exponent), and the reaction-load storage
is the measurement. A two-effect case applies both: strength factors of two groups multiply where
the groups share muscles (as the diagnosis's joint fit does), an exponent goes to the tool.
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
    also: tuple[tuple[str, float], ...] = ()  # further planted (family, value): a two-effect case

    @property
    def planted(self) -> dict[str, float | None]:
        """Every planted effect's name and value ({} for a control)."""
        return {} if self.family == "none" else {self.family: self.value, **dict(self.also)}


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


def _pair(a: tuple[str, float], b: tuple[str, float]) -> WithheldCase:
    label = "+".join(f"{f.split(':', 1)[-1]}_{v:.2f}" if f.startswith("strength:") else f"{f}_{v:g}" for f, v in (a, b))
    return WithheldCase(label, a[0], a[1], also=(b,))


#: two-effect cases: strength families two by two at 0.6-0.8 (every family in two pairs, with and
#: without shared muscles), and a strength family with a changed objective (cost exponent 3)
PAIR_CASES = (
    _pair(("strength:knee_crossing", 0.70), ("strength:hip_abductors", 0.70)),
    _pair(("strength:hip_abductors", 0.75), ("strength:ankle_plantarflexors", 0.65)),
    _pair(("strength:hip_extensors", 0.65), ("strength:ankle_plantarflexors", 0.80)),
    _pair(("strength:knee_crossing", 0.80), ("strength:hip_extensors", 0.60)),
    _pair(("strength:hip_abductors", 0.70), ("cost_exponent", 3.0)),
)


def generate(case: WithheldCase, spec: PrepareSpec, files: TrialFiles, trial: PreparedTrial, out_dir: Path) -> Path:
    """OpenSim SO + JR on the trial's model carrying the case's effect; returns the reaction storage
    (made again only when it is missing from ``out_dir``)."""
    from ..effects import all_groups

    strength, exponent = {}, 2.0
    groups = all_groups(trial)
    for family, value in case.planted.items():
        if family.startswith("strength:"):
            for m in groups[family.split(":", 1)[1]]:
                strength[m] = strength.get(m, 1.0) * value
        elif family == "cost_exponent":
            exponent = value
    name = case.name.replace("+", "_and_")
    done = Path(out_dir) / f"{name.replace('.', 'p')}_jr_JointReaction_ReactionLoads.sto"
    if done.is_file():
        return done
    out = run_opensim_so(spec, files, out_dir, exponent=exponent, strength=strength or None, joints=trial.joints,
                         convergence=1e-7, max_iterations=1000, name=name)
    return out.reaction
