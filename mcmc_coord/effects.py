"""Parameterised model changes ("effects") applied to a prepared trial, without OpenSim.

Strength: Millard muscles scale exactly with their maximum isometric force. Active and passive
fibre force and tendon force are all F_max times a dimensionless curve, so the equilibrium fibre
length does not depend on F_max, and every tabulated force (capacity, passive, tendon) scales by
the same factor (checked against OpenSim in ``tests/test_effects.py``).

Muscle groups come from the trial's moment arms (mean over the window, analysed leg), not from
names: a muscle belongs to ``knee_crossing`` when its knee moment arm exceeds 2 mm somewhere, to
``hip_abductors`` when its mean arm about hip adduction is below -2 mm, and so on. The threshold
keeps out the sub-millimetre arms OpenSim's wrapping solver reports for the gastrocnemii about the
hip. Sign conventions are those of the Rajagopal models: positive hip_flexion, hip_adduction,
knee_angle (flexion) and ankle_angle (dorsiflexion).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .errors import ConfigError
from .trial import PreparedTrial

THRESHOLD_M = 0.002

#: group -> (coordinate stem, rule); rule "cross": |arm| > threshold somewhere; +1/-1: mean arm sign
GROUPS = {
    "hip_crossing": (("hip_flexion", "hip_adduction", "hip_rotation"), "cross"),
    "knee_crossing": (("knee_angle",), "cross"),
    "ankle_crossing": (("ankle_angle", "subtalar_angle"), "cross"),
    "hip_flexors": (("hip_flexion",), +1),
    "hip_extensors": (("hip_flexion",), -1),
    "hip_adductors": (("hip_adduction",), +1),
    "hip_abductors": (("hip_adduction",), -1),
    "knee_flexors": (("knee_angle",), +1),
    "knee_extensors": (("knee_angle",), -1),
    "ankle_dorsiflexors": (("ankle_angle",), +1),
    "ankle_plantarflexors": (("ankle_angle",), -1),
}

#: literature age-related strength losses (as collected in seed 002): ankle 25 %, knee extensors and
#: flexors 25 %, hip abductors 34 %, adductors 24 %, extensors 26 %
SIMULATED_AGEING = {"ankle_crossing": 0.75, "knee_crossing": 0.75, "hip_abductors": 0.66,
                    "hip_adductors": 0.76, "hip_extensors": 0.74}


def muscle_groups(trial: PreparedTrial, leg: str | None = None) -> dict[str, tuple[str, ...]]:
    """Every group's muscles of one leg (default: the analysed leg), from the moment arms."""
    leg = leg or trial.leg
    out = {}
    for group, (stems, rule) in GROUPS.items():
        cols = [k for k, c in enumerate(trial.coordinates) if c in {f"{s}_{leg}" for s in stems}]
        if not cols:
            out[group] = ()
            continue
        arms = trial.moment_arms[:, :, cols]  # (F, M, k)
        if rule == "cross":
            member = (np.abs(arms) > THRESHOLD_M).any(axis=(0, 2))
        else:
            member = rule * arms.mean(axis=0)[:, 0] > THRESHOLD_M
        out[group] = tuple(m for i, m in enumerate(trial.muscles) if member[i] and m.endswith("_" + leg))
    return out


def strength_factors(trial: PreparedTrial, groups: dict[str, float], leg: str | None = None) -> np.ndarray:
    """Per-muscle factor; a muscle in several scaled groups takes the strongest change.
    ``leg``: "l", "r", "both", or None for the analysed leg."""
    if leg == "both":
        left, right = strength_factors(trial, groups, "l"), strength_factors(trial, groups, "r")
        return np.where(np.abs(np.log(left)) >= np.abs(np.log(right)), left, right)
    known = muscle_groups(trial, leg)
    factors = np.ones(trial.n_muscles)
    index = {m: i for i, m in enumerate(trial.muscles)}
    for group, factor in groups.items():
        if group not in known:
            raise ConfigError(f"unknown muscle group {group!r} (known: {', '.join(GROUPS)})")
        if not factor > 0:
            raise ConfigError(f"strength factor of {group} must be positive")
        for m in known[group]:
            i = index[m]
            factors[i] = factor if abs(np.log(factor)) > abs(np.log(factors[i])) else factors[i]
    return factors


def scale_strength(trial: PreparedTrial, factors: np.ndarray, label: str | None = None) -> PreparedTrial:
    """A copy of ``trial`` whose muscles' maximum isometric forces are multiplied by ``factors``."""
    factors = np.asarray(factors, dtype=float)
    if factors.shape != (trial.n_muscles,) or np.any(factors <= 0):
        raise ConfigError("strength factors must be one positive number per muscle")
    meta = {**trial.meta, "effects": [*trial.meta.get("effects", []),
                                      {"strength": {m: float(f) for m, f in zip(trial.muscles, factors) if f != 1.0}}]}
    return dataclasses.replace(
        trial, name=f"{trial.name}+{label}" if label else trial.name,
        active_capacity=trial.active_capacity * factors, passive_force=trial.passive_force * factors,
        tendon_force=trial.tendon_force * factors, max_isometric_force=trial.max_isometric_force * factors, meta=meta)


def apply_effects(trial: PreparedTrial, spec) -> PreparedTrial:
    """The configured ``[effects]`` of a run applied to its prepared trial."""
    if not spec.active:
        return trial
    factors = strength_factors(trial, dict(spec.strength), spec.strength_leg or None)
    return scale_strength(trial, factors, spec.label)
