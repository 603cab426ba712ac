"""Joint reaction loads as an affine map of the actuator forces, per frame.

With every actuator's force overridden and the kinematics fixed, OpenSim's joint reaction is
exactly affine in those forces; ``ReactionProbe.affine_map`` evaluates it once at zero force (the
base: gravity, inertia, external loads) and once per actuator at one newton. Shapes: base
(J, 6), map (J, 6, M + C); the six components are moment (N·m) then force (N).
"""
from __future__ import annotations

import numpy as np
import opensim as osim

from ..errors import PrepareError
from .model import BuiltModel

DEFAULT_JOINTS = ("hip", "walker_knee", "knee", "patellofemoral", "ankle")


def reaction_joints(model: osim.Model, wanted: tuple[str, ...]) -> tuple[str, ...]:
    """``wanted`` (``reactions.joints``), checked against the model; empty: the default joints of both legs."""
    names = [j.getName() for j in model.getJointSet()]
    if wanted:
        unknown = [j for j in wanted if j not in names]
        if unknown:
            raise PrepareError(f"reactions.joints names unknown joint(s): {', '.join(unknown)} "
                               f"(model joints: {', '.join(names)})")
        return tuple(wanted)
    return tuple(f"{base}_{side}" for side in ("l", "r") for base in DEFAULT_JOINTS if f"{base}_{side}" in names)


def _rotation(frame, state) -> np.ndarray:
    m = frame.getTransformInGround(state).R().asMat33()
    return np.array([[m.get(i, j) for j in range(3)] for i in range(3)])


class ReactionProbe:
    """Joint reactions with every actuator's force overridden."""

    def __init__(self, built: BuiltModel, joint_names, on: str, expressed_in: str):
        self.built = built
        model = built.model
        self.actuators = [osim.ScalarActuator.safeDownCast(a) for a in built.muscles + built.reserves]
        self.joints = [model.getJointSet().get(j) for j in joint_names]
        self.on_child = on == "child"
        self.expressed_in = expressed_in

    def _frames(self, joint):
        if self.expressed_in == "ground":
            return None
        frame = joint.getChildFrame() if self.expressed_in == "child" else joint.getParentFrame()
        return frame.findBaseFrame()

    def override(self, enabled: bool) -> None:
        for act in self.actuators:
            act.overrideActuation(self.built.state, enabled)

    def reactions(self, forces: np.ndarray) -> np.ndarray:
        s = self.built.state
        for act, f in zip(self.actuators, forces):
            act.setOverrideActuation(s, float(f))
        self.built.model.realizeAcceleration(s)
        out = np.zeros((len(self.joints), 6))
        for i, joint in enumerate(self.joints):
            sv = joint.calcReactionOnChildExpressedInGround(s) if self.on_child else joint.calcReactionOnParentExpressedInGround(s)
            moment, force = sv.get(0).to_numpy(), sv.get(1).to_numpy()
            frame = self._frames(joint)
            if frame is not None:
                R = _rotation(frame, s)
                moment, force = R.T @ moment, R.T @ force
            out[i, :3], out[i, 3:] = moment, force
        return out

    def affine_map(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.actuators)
        base = self.reactions(np.zeros(n))
        columns = np.zeros(base.shape + (n,))
        unit = np.zeros(n)
        for a in range(n):
            unit[a] = 1.0
            columns[..., a] = self.reactions(unit) - base
            unit[a] = 0.0
        return base, columns
