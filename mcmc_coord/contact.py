"""Joint contact forces: the prepared affine maps applied to actuator forces (pure numpy).

For fixed kinematics the joint reaction is exactly affine in the actuator forces, so
``reaction = base + map @ [muscle forces, reserve actuations]``. Components are those of the
prepared trial (on child, in child frame by default); the resultant is the norm of the force.

Medial and lateral knee contact forces (``compartments``) come from the knee's frontal-plane
moment balance about two contact points (Winby et al. 2009, J Biomech 42:2294; contact points on
the tibial plateau as in Lerner et al. 2015, J Biomech 48:644): the reaction on the tibia at the
knee's joint centre, in the tibia's frame (x anterior, y proximal, z to the model's right, on
both legs), is carried by two compressive forces along the tibia's long axis at the medial and
lateral contact points, ``intercondylar_m`` apart on the tibia's z axis and centred on the joint
centre. Their sum is the axial compressive load -F_y; the frontal-plane (adduction) moment M_x
of muscles, external loads and inertia decides the share. With z_m, z_l the points' z::

    F_m + F_l = -F_y        z_m F_m + z_l F_l = M_x

(a force -F ŷ at (0, 0, z) has moment z F about x). The lateral point is at +z on the right leg
and at -z on the left. The shear forces and the other two moments are left to the ligaments, as
in Winby's model. Needs reactions on child in child frame (the default).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .specs import DEFAULT_INTERCONDYLAR_M
from .trial import PreparedTrial

COMPARTMENTS = ("medial", "lateral")


def is_knee(joint: str) -> bool:
    """A tibiofemoral joint of the model (``walker_knee_l``, ``knee_r``), not the patellofemoral."""
    base = joint.rsplit("_", 1)[0]
    return base.endswith("knee") and "patello" not in base


def knee_intercondylar_m(trial: PreparedTrial) -> float | None:
    """The trial's distance between the knee's contact points (m): ``[reactions]
    knee_intercondylar_m``, recorded in ``meta`` by ``workflows.prepare`` when not the default;
    None when the reactions are not on the tibia in its frame (no split). Kept out of
    ``PreparedTrial`` itself: trial.py is part of the prepare cache's code digest."""
    spec = trial.meta.get("spec", {})
    if (spec.get("reactions_on", "child"), spec.get("reactions_expressed_in", "child")) != ("child", "child"):
        return None
    return float(trial.meta.get("knee_intercondylar_m", DEFAULT_INTERCONDYLAR_M))


def compartment_forces(moment: np.ndarray, force: np.ndarray, side: str,
                       intercondylar_m: float = DEFAULT_INTERCONDYLAR_M) -> tuple[np.ndarray, np.ndarray]:
    """(medial, lateral) compressive contact forces (N, ...) from the knee reaction on the tibia,
    ``moment`` and ``force`` (..., 3) at the joint centre in the tibia's frame; ``side`` "l" or "r"
    (see the module docstring)."""
    if side not in ("l", "r"):
        raise ValueError(f"knee side must be 'l' or 'r', got {side!r}")
    if not intercondylar_m > 0:
        raise ValueError(f"intercondylar distance must be positive, got {intercondylar_m!r} m")
    z_lat = (0.5 if side == "r" else -0.5) * intercondylar_m
    z_med = -z_lat
    axial, m_x = -force[..., 1], moment[..., 0]
    medial = (m_x - z_lat * axial) / (z_med - z_lat)
    lateral = (z_med * axial - m_x) / (z_med - z_lat)
    return medial, lateral


@dataclass
class JointLoads:
    """forces (S, F, J, 3) in N, moments (S, F, J, 3) in N.m, joints named as in the model."""

    joints: tuple[str, ...]
    forces: np.ndarray
    moments: np.ndarray
    body_weight_n: float
    intercondylar_m: float | None = DEFAULT_INTERCONDYLAR_M  # of ``compartments``; None: no split

    @property
    def resultant(self) -> np.ndarray:
        """(S, F, J) N: the forces' magnitudes, summed in ``np.linalg.norm``'s order ((x² + y²) + z²,
        to the bit) without its squared copy and reduction machinery (5 -> 1.3 ms per chunk)."""
        x, y, z = (self.forces[..., k] for k in range(3))
        return np.sqrt(x * x + y * y + z * z)

    def in_body_weights(self) -> np.ndarray:
        return self.resultant / self.body_weight_n

    def joint(self, name: str) -> np.ndarray:
        return self.forces[:, :, self.joints.index(name)]

    def compartments(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{knee joint: (medial, lateral) (S, F) N} for every knee among the joints; empty when the
        reactions are not on the tibia in its frame (``intercondylar_m`` None)."""
        if self.intercondylar_m is None:
            return {}
        return {name: compartment_forces(self.moments[:, :, j], self.forces[:, :, j], name.rsplit("_", 1)[1],
                                         self.intercondylar_m)
                for j, name in enumerate(self.joints) if is_knee(name)}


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
    return JointLoads(trial.joints, out[..., 3:], out[..., :3], trial.body_weight_n,
                      knee_intercondylar_m(trial))
