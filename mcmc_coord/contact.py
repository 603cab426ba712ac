"""Joint contact forces: the prepared affine maps applied to actuator forces (pure numpy).

For fixed kinematics the joint reaction is exactly affine in the actuator forces, so
``reaction = base + map @ [muscle forces, reserve actuations]``. Components are those of the
prepared trial (on child, in child frame by default); the resultant is the norm of the force.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .trial import PreparedTrial


@dataclass
class JointLoads:
    """forces (S, F, J, 3) in N, moments (S, F, J, 3) in N.m, joints named as in the model."""

    joints: tuple[str, ...]
    forces: np.ndarray
    moments: np.ndarray
    body_weight_n: float

    @property
    def resultant(self) -> np.ndarray:
        return np.linalg.norm(self.forces, axis=-1)

    def in_body_weights(self) -> np.ndarray:
        return self.resultant / self.body_weight_n

    def joint(self, name: str) -> np.ndarray:
        return self.forces[:, :, self.joints.index(name)]


def joint_loads(trial: PreparedTrial, actuator_forces: np.ndarray) -> JointLoads:
    """actuator_forces: (S, F, M + C) muscle tendon forces then reserve actuations."""
    S, F, A = actuator_forces.shape
    J = len(trial.joints)
    if A != trial.reaction_map.shape[-1] or F != trial.n_frames:
        raise ValueError(f"actuator forces {actuator_forces.shape} do not fit the trial map {trial.reaction_map.shape}")
    out = np.empty((S, F, J, 6))
    for f in range(F):
        mapping = trial.reaction_map[f].reshape(J * 6, A)
        out[:, f] = (actuator_forces[:, f] @ mapping.T).reshape(S, J, 6) + trial.reaction_base[f]
    return JointLoads(trial.joints, out[..., 3:], out[..., :3], trial.body_weight_n)
