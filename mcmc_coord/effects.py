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

Anatomical groups (``ANATOMICAL``) come from the muscle names of the Rajagopal family (Rajagopal
2016 and its derivatives: Uhlrich, Kainz, GC5, Moco): a muscle belongs when its name without the
leg suffix starts with one of the group's stems (``glmed`` matches glmed1-3). They answer the
questions a clinician asks ("are the gluteal abductors weak?"), where the moment-arm groups also
pull in every other muscle with an arm about the coordinate. A group with no member in a model is
left out of that model's library.

The contact-force paper's groups (``PAPER_GROUPS``, with its reductions ``AMIRI_BULL_2022``) are
name groups too: its strength losses are reproduced on its own groups, where the moment-arm groups
would also weaken the hip flexors (iliacus, psoas) and make rectus femoris and sartorius abductors.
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

#: anatomical group -> muscle-name stems (Rajagopal-family models; name without the _l/_r suffix)
ANATOMICAL = {
    "gluteal_abductors": ("glmed", "glmin", "tfl"),
    "gluteus_maximus": ("glmax",),
    "glmax_hamstrings": ("glmax", "bflh", "semimem", "semiten"),
    "hamstrings": ("bflh", "bfsh", "semimem", "semiten"),
    "adductor_group": ("addbrev", "addlong", "addmag", "grac"),
    "iliopsoas": ("iliacus", "psoas"),
    "quadriceps": ("recfem", "vasint", "vaslat", "vasmed"),
    "vasti": ("vasint", "vaslat", "vasmed"),
    "triceps_surae": ("soleus", "gasmed", "gaslat"),
    "gastrocnemii": ("gasmed", "gaslat"),
    "soleus": ("soleus",),
    "dorsiflexor_group": ("tibant", "edl", "ehl"),
}

#: literature age-related strength losses (as collected by Amiri and Bull 2022): ankle 25 %, knee extensors and
#: flexors 25 %, hip abductors 34 %, adductors 24 %, extensors 26 %
SIMULATED_AGEING = {"ankle_crossing": 0.75, "knee_crossing": 0.75, "hip_abductors": 0.66,
                    "hip_adductors": 0.76, "hip_extensors": 0.74}


#: Amiri and Bull 2022's own muscle groups (section 2.4, FreeBody; named by muscle, Rajagopal family as
#: ``ANATOMICAL``). The paper: "ankle and knee muscles' maximum force potentials were reduced by 30 %,
#: hip adductors and extensors' ... by 25 %, and the hip abductors' ... by 50 %", the abductors being
#: the ones it names ("gluteus medius, gluteus minimus and tensor fasciae latae"). Knee muscles are
#: the knee extensors and flexors of its source (Overend et al. 1992), so rectus femoris, sartorius,
#: gracilis and the gastrocnemii are among them; the hip flexors (iliacus, psoas) and the external
#: rotator piriformis are in none of its groups and keep their strength. Kept apart from
#: ``ANATOMICAL`` (the calibration's partition and the diagnosis' library stay as they are); only
#: ``[effects] strength`` names them.
PAPER_GROUPS = {
    "ankle_muscles": ("soleus", "gasmed", "gaslat", "tibant", "tibpost", "edl", "ehl", "fdl", "fhl", "perbrev",
                      "perlong"),
    "knee_muscles": ("vasint", "vaslat", "vasmed", "recfem", "bflh", "bfsh", "semimem", "semiten", "sart", "grac",
                     "gasmed", "gaslat"),
    "hip_adductor_muscles": ("addbrev", "addlong", "addmag", "grac"),
    "hip_extensor_muscles": ("glmax", "bflh", "semimem", "semiten"),
    "hip_abductor_muscles": ("glmed", "glmin", "tfl"),
}

#: the factors on the maximum isometric force that Amiri and Bull 2022 applied (section 2.4, the
#: sentence quoted above) on ``PAPER_GROUPS``: configs/uhlrich2022_sub1_amiri_bull_2022_strength.toml
AMIRI_BULL_2022 = {"ankle_muscles": 0.70, "knee_muscles": 0.70, "hip_adductor_muscles": 0.75,
                   "hip_extensor_muscles": 0.75, "hip_abductor_muscles": 0.50}


def muscle_groups(trial: PreparedTrial, leg: str | None = None) -> dict[str, tuple[str, ...]]:
    """Every moment-arm group's muscles of one leg (default: the analysed leg)."""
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


def anatomical_groups(trial: PreparedTrial, leg: str | None = None, table: dict | None = None
                      ) -> dict[str, tuple[str, ...]]:
    """The anatomical groups (``table``: name -> stems, default ``ANATOMICAL``) with members in this
    model, for one leg (default: the analysed leg)."""
    leg = leg or trial.leg
    out = {}
    for group, stems in (ANATOMICAL if table is None else table).items():
        members = tuple(m for m in trial.muscles if m.endswith("_" + leg) and m[: -len(leg) - 1].startswith(stems))
        if members:
            out[group] = members
    return out


def all_groups(trial: PreparedTrial, leg: str | None = None) -> dict[str, tuple[str, ...]]:
    """Moment-arm groups, then anatomical groups."""
    return {**muscle_groups(trial, leg), **anatomical_groups(trial, leg)}


def strength_factors(trial: PreparedTrial, groups: dict[str, float], leg: str | None = None) -> np.ndarray:
    """Per-muscle factor; a muscle in several scaled groups takes the strongest change. Groups: the
    moment-arm and anatomical groups (``all_groups``) and the paper's (``PAPER_GROUPS``).
    ``leg``: "l", "r", "both", or None for the analysed leg."""
    if leg == "both":
        left, right = strength_factors(trial, groups, "l"), strength_factors(trial, groups, "r")
        return np.where(np.abs(np.log(left)) >= np.abs(np.log(right)), left, right)
    known = {**all_groups(trial, leg), **anatomical_groups(trial, leg, PAPER_GROUPS)}
    factors = np.ones(trial.n_muscles)
    index = {m: i for i, m in enumerate(trial.muscles)}
    for group, factor in groups.items():
        if group not in known:
            raise ConfigError(f"unknown muscle group {group!r} (known: {', '.join(known)})")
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
