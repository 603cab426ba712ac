"""Static optimisation with a contact-force term in the objective (Amiri and Bull 2022, the jcf_penalty effect).

    minimise  sum_i w_i a_i^2 + w_r sum_c r_c^2 + alpha * |F_joint(x)|^2 / BW^2

F_joint is the joint's reaction force, affine in the actuator forces (the prepared map), so the
term is a quadratic of rank 3 and the problem stays a QP (Amiri and Bull 2022 used alpha |F| / BW; its
square keeps the problem smooth and convex). The Hessian is no longer diagonal, so this runs
through the general qpsolvers path, frame by frame with the same tendon procedure as the rest.
"""
from __future__ import annotations

import numpy as np

from ..trial import PreparedTrial
from .qp import solve_frame
from .structure import frame_capacity


def solve_penalised(trial: PreparedTrial, alpha: float, joint: str, weights: np.ndarray | None = None,
                    bounds=None, reserve_weight: float = 1.0, solver: str = "osqp") -> dict[str, np.ndarray]:
    """One weight vector: activations (F, M), forces (F, M), reserve actuation (F, C)."""
    F, M, C = trial.n_frames, trial.n_muscles, len(trial.coordinates)
    w = np.ones(M) if weights is None else np.asarray(weights, dtype=float).reshape(M)
    j = trial.joints.index(joint)
    s = trial.reserve_strength
    lb_all, ub_all = (np.zeros((F, M)), np.ones((F, M))) if bounds is None else bounds
    a_prev = np.full((1, M), trial.initial_activation)
    acts, forces, reserves = np.zeros((F, M)), np.zeros((F, M)), np.zeros((F, C))
    scale = 2.0 * alpha / trial.body_weight_n ** 2
    for f in range(F):
        cap, passive = frame_capacity(trial, f, a_prev)
        G = trial.reaction_map[f, j, 3:]  # (3, M + C): newtons per actuator unit force
        Gx = np.hstack([G[:, :M] * cap[0], G[:, M:] * s])  # per activation / per reserve control
        g0 = trial.reaction_base[f, j, 3:] + G[:, :M] @ passive[0]
        res = solve_frame(trial.moment_arms[f], cap, passive, trial.id_moments[f], 2.0 * w[None],
                          np.full(C, 2.0 * reserve_weight), s, lb_all[f][None], ub_all[f][None], solver=solver,
                          extra=(scale * Gx.T @ Gx, scale * Gx.T @ g0))
        acts[f], reserves[f] = res.a[0], res.r[0] * s
        forces[f] = cap[0] * res.a[0] + passive[0]
        a_prev = res.a
    return {"activations": acts, "forces": forces, "reserve_actuation": reserves}
