"""Per-frame muscle tables: moment arms and force over an activation grid.

A compliant muscle's equilibrium depends on its own activation only, so tabulating its active
capacity, passive force and tendon force over a grid of activations lets the solver reproduce
OpenSim's equilibrium for any weight vector by interpolation. The OpenSim-SO muscle model
(rigid tendon, no passive force) is constant in activation and needs the grid's two ends only.
"""
from __future__ import annotations

import numpy as np

from .model import BuiltModel


def activation_grid(n: int, low: float) -> np.ndarray:
    """Denser at low activations, where gait spends most of its time."""
    u = np.linspace(0.0, 1.0, n)
    return low + (1.0 - low) * u ** 1.6


def muscle_forces(mu, s) -> tuple[float, float, float]:
    """Active capacity (force per unit activation along the tendon), passive force along the
    tendon and tendon force of an equilibrated muscle."""
    cos_alpha = mu.getCosPennationAngle(s)
    cap = mu.getActiveForceLengthMultiplier(s) * mu.getForceVelocityMultiplier(s) * mu.getMaxIsometricForce() * cos_alpha
    return cap, max(mu.getPassiveFiberForce(s), 0.0) * cos_alpha, mu.getTendonForce(s)


def equilibrium_tables(built: BuiltModel, grid: np.ndarray, muscles: list | None = None):
    """Active capacity, passive force and tendon force of every muscle at each grid activation.

    ``muscles``: some Millard muscles only, each equilibrated on its own (a muscle's equilibrium
    depends on its own state only): the same values at a fraction of the model-wide cost.
    """
    s, model = built.state, built.model
    chosen = built.muscles if muscles is None else muscles
    out = np.zeros((3, grid.size, len(chosen)))
    for g, a in enumerate(grid):
        for mu in chosen:
            mu.setActivation(s, float(a))
            if muscles is not None:
                mu.computeInitialFiberEquilibrium(s)
        if muscles is None:
            model.equilibrateMuscles(s)
            model.realizeDynamics(s)
        else:
            model.realizeVelocity(s)
        for m, mu in enumerate(chosen):
            out[:, g, m] = muscle_forces(mu, s)
    return out[0], out[1], out[2]


def opensim_so_tables(built: BuiltModel, grid: np.ndarray):
    """OpenSim StaticOptimization's force per unit activation (rigid tendon, its pennation
    projection, no passive force), constant in activation: tabulated at the grid's two ends."""
    s = built.state
    f1 = np.array([mu.calcInextensibleTendonActiveFiberForce(s, 1.0) for mu in built.muscles])
    cap = np.tile(f1, (grid.size, 1))
    return cap, np.zeros_like(cap), grid[:, None] * cap


def moment_arms(built: BuiltModel, pairs: str) -> np.ndarray:
    """(M, C) moment arms (m) at the built model's current state: the muscle/coordinate pairs that
    can cross (``pairs = "crossing"``) or all pairs."""
    s = built.state
    cset = built.model.getCoordinateSet()
    coords = [cset.get(c) for c in built.coordinates]
    out = np.zeros(built.crossing.shape)
    mask = built.crossing if pairs == "crossing" else np.ones_like(built.crossing)
    for m, c in zip(*np.nonzero(mask)):
        out[m, c] = built.muscles[m].computeMomentArm(s, coords[c])
    return out
