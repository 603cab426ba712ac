"""Calibration of muscle strength and activation dynamics on calibration trials (the EMG-informed HJCF paper, eqs. 3-4).

Parameters: the maximum isometric force of chosen muscles (factor 0.5-2.5; the EMG-informed HJCF paper, Table 1:
50-250 %), and optionally the activation-dynamics shape factor A (-3, 0) and recursive
coefficients C1, C2 (-0.95, -0.05). Objective ``minMoments`` (eq. 3): sum over trials and
degrees of freedom (hip flexion, hip adduction, knee, ankle of the analysed leg) of the squared
error between the moments the muscles produce in the chosen mode and the inverse-dynamics
moments, normalised by the variance of those moments. ``minJCF`` (eq. 4) adds ``w`` times the peak
contact force of a joint (default: the knee), with ``w`` chosen so both terms start at the same
size.

Strength changes are exact for every candidate (they scale the muscles' tabulated forces, exact
for Millard muscles, ``effects``), and activation dynamics are recomputed from the raw EMG. With
``calibrate_lengths`` the optimal fibre and tendon slack lengths of the same muscles are searched
too (factors 0.85-1.15, the EMG-informed HJCF paper, Table 1). They move the muscle equilibrium non-linearly, so the
search reads each candidate's tables off a grid OpenSim made beforehand (``solve.variants``,
interpolation error about 0.2 % of the maximum isometric force at the 95th percentile for the
default 7 x 25 grid); the caller then tabulates the calibrated lengths exactly with OpenSim and
reports the objective again (``objective_at``): the numbers reported are exact.

Muscles without EMG (``groups="anatomical"``, ``strength_groups``): the anatomical groups of
``effects.ANATOMICAL`` taken as a partition (in that order, a group overlapping one already taken
is left out). A group with EMG-mapped muscles ties its muscles without EMG to the factor of its
first EMG-mapped muscle (the paper groups muscles without EMG with those it has EMG for); a group
without any EMG-mapped muscle gets one strength factor of its own (same bounds, 50-250 %).

The optimiser is scipy's ``differential_evolution`` (global, population based) with a
vectorised objective: a whole population is one batched solve.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import differential_evolution

from .curves import joint_for, stance_peaks
from .contact import joint_loads
from .effects import ANATOMICAL, anatomical_groups
from .emg import ActivationDynamics, EMGMapping, emg_targets
from .formats import Table
from .emg_modes import emg_assisted, emg_driven, emg_hybrid
from .solve.variants import LengthTables
from .specs import ACTIVATION_C_SEARCH, ACTIVATION_SHAPE_RANGE, ASSISTED_WEIGHTS, LENGTH_BOUNDS
from .trial import PreparedTrial

DOFS = ("hip_flexion", "hip_adduction", "knee_angle", "ankle_angle")
STRENGTH_BOUNDS = (0.5, 2.5)
SHAPE_BOUNDS = ACTIVATION_SHAPE_RANGE
C_BOUNDS = ACTIVATION_C_SEARCH


@dataclass(frozen=True)
class StrengthGroups:
    """How muscles without EMG are calibrated: ``tied`` (EMG-mapped muscle -> muscles without EMG that
    take its factor) and ``free`` (anatomical group -> muscles without EMG sharing one factor of their own)."""
    tied: dict[str, tuple[str, ...]] = field(default_factory=dict)
    free: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def members(self, muscle: str) -> tuple[str, ...]:
        """The EMG-mapped ``muscle`` and the muscles tied to it."""
        return (muscle, *self.tied.get(muscle, ()))


def strength_groups(trial: PreparedTrial, emg_muscles: tuple[str, ...], leg: str | None = None) -> StrengthGroups:
    """The anatomical groups (``effects.ANATOMICAL``) of the analysed leg as a partition, in their
    order (a group sharing a muscle with one taken before is left out: glmax_hamstrings after
    gluteus_maximus, vasti after quadriceps, ...); per group, muscles without EMG are tied to the
    group's first EMG-mapped muscle, or, in a group without EMG, share one factor of their own."""
    present = anatomical_groups(trial, leg)
    taken: set[str] = set()
    tied: dict[str, list[str]] = {}
    free: dict[str, tuple[str, ...]] = {}
    for group in ANATOMICAL:
        members = present.get(group, ())
        if not members or taken.intersection(members):
            continue
        taken.update(members)
        with_emg = [m for m in emg_muscles if m in members]
        without = tuple(m for m in members if m not in emg_muscles)
        if not without:
            continue
        if with_emg:
            tied.setdefault(with_emg[0], []).extend(without)
        else:
            free[group] = without
    return StrengthGroups({m: tuple(v) for m, v in tied.items()}, free)


@dataclass
class CalibrationTrial:
    """One calibration stride: its prepared trial and EMG (raw, with its mapping, or fixed activations)."""
    trial: PreparedTrial
    emg: Table | None = None  # raw EMG (None: ``fixed_emg`` is used as is)
    mapping: EMGMapping | None = None
    fixed_emg: np.ndarray | None = None  # (F, M) activations when no dynamics are calibrated
    lengths: LengthTables | None = None  # needed to calibrate fibre and tendon slack lengths
    dynamics: ActivationDynamics | None = None  # the configured [emg] dynamics, when they are not calibrated


@dataclass
class CalibrationResult:
    """Calibrated strength factors (and dynamics, lengths), objective before and after, cost of the search."""
    muscles: tuple[str, ...]
    strength: dict[str, float]
    dynamics: dict[str, float] | None
    objective_before: float
    objective_after: float
    evaluations: int
    seconds: float
    history: list[float] = field(default_factory=list)
    lengths: dict[str, tuple[float, float]] | None = None  # muscle -> (fibre, tendon) factors
    jcf_weight: float | None = None
    objective_after_exact: float | None = None  # with OpenSim's tables at the calibrated lengths
    groups: StrengthGroups | None = None  # muscles without EMG calibrated through groups
    group_strength: dict[str, float] = field(default_factory=dict)  # free anatomical group -> its factor

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("muscles", "strength", "dynamics", "lengths", "objective_before",
                                             "objective_after", "objective_after_exact", "evaluations",
                                             "seconds")}
        if self.groups is not None:
            out["groups"] = {"tied": {m: list(v) for m, v in self.groups.tied.items()},
                             "free": {g: list(v) for g, v in self.groups.free.items()},
                             "group_strength": self.group_strength}
        return out


def _activations(ct: CalibrationTrial, dyn: list[ActivationDynamics] | None) -> np.ndarray:
    """(P, F, M) EMG-derived activations for P candidate dynamics (or the fixed ones)."""
    if dyn is None or ct.emg is None:
        base = ct.fixed_emg if ct.fixed_emg is not None else emg_targets(ct.emg, ct.mapping, ct.trial.muscles,
                                                                         ct.trial.time, ct.dynamics).values
        return base[None]
    return np.stack([emg_targets(ct.emg, ct.mapping, ct.trial.muscles, ct.trial.time, d).values for d in dyn])


def moment_error(trial: PreparedTrial, muscle_moments: np.ndarray) -> np.ndarray:
    """Eq. 3 terms summed over the DOFs: (P,) for (P, F, C) predicted moments."""
    cols = [trial.coordinates.index(f"{d}_{trial.leg}") for d in DOFS if f"{d}_{trial.leg}" in trial.coordinates]
    measured = trial.id_moments[:, cols]
    var = measured.var(axis=0)
    return (((muscle_moments[:, :, cols] - measured[None]) ** 2).sum(axis=1) / (var * trial.n_frames)).sum(axis=1)


class Objective:
    """Vectorised eq. 3 / eq. 4 over candidate parameter columns."""

    def __init__(self, trials: list[CalibrationTrial], muscles: tuple[str, ...], mode: str = "emg_hybrid",
                 calibrate_dynamics: bool = False, objective: str = "minMoments", jcf_joint: str = "knee",
                 jcf_weight: float | None = None, calibrate_lengths: bool = False,
                 assisted: tuple[float, float, float] = ASSISTED_WEIGHTS, groups: StrengthGroups | None = None):
        if calibrate_lengths and any(ct.lengths is None or ct.lengths.muscles != tuple(muscles) for ct in trials):
            raise ValueError("length calibration needs every trial's LengthTables of exactly the calibrated muscles")
        self.trials, self.muscles, self.mode = trials, muscles, mode
        self.calibrate_lengths = calibrate_lengths
        self.calibrate_dynamics, self.objective, self.jcf_joint = calibrate_dynamics, objective, jcf_joint
        self.jcf_weight = jcf_weight
        self.assisted = assisted
        self.index = [trials[0].trial.muscles.index(m) for m in muscles]
        self.groups = groups
        names = trials[0].trial.muscles
        # every strength parameter's muscle columns: the EMG-mapped muscles (with those tied to
        # them), then one per free anatomical group
        self.columns = None if groups is None else (
            [[names.index(x) for x in groups.members(m)] for m in muscles]
            + [[names.index(x) for x in ms] for ms in groups.free.values()])
        self.evaluations = 0

    @property
    def n_strength(self) -> int:
        return len(self.muscles) + (len(self.groups.free) if self.groups is not None else 0)

    @property
    def bounds(self) -> list[tuple[float, float]]:
        b = [STRENGTH_BOUNDS] * self.n_strength
        if self.calibrate_dynamics:
            b += [SHAPE_BOUNDS, C_BOUNDS, C_BOUNDS]
        if self.calibrate_lengths:  # within the tables' grids too: the surrogate does not extrapolate
            for axis in ("fibre_factors", "tendon_factors"):
                lo = max([LENGTH_BOUNDS[0]] + [float(getattr(ct.lengths, axis)[0]) for ct in self.trials])
                hi = min([LENGTH_BOUNDS[1]] + [float(getattr(ct.lengths, axis)[-1]) for ct in self.trials])
                b += [(lo, hi)] * len(self.muscles)
        return b

    def start(self) -> np.ndarray:
        """The uncalibrated model: factors 1, and the default activation dynamics."""
        return np.array([1.0] * self.n_strength + ([-0.1, -0.5, -0.5] if self.calibrate_dynamics else [])
                        + [1.0] * (2 * len(self.muscles) if self.calibrate_lengths else 0))

    def unpack(self, x: np.ndarray):
        """x: (N, P) -> strength (P, M), dynamics per candidate (or None), (fibre, tendon) factors
        (P, k) each (or None)."""
        x = np.atleast_2d(x.T).T if x.ndim == 1 else x
        P = x.shape[1]
        M = self.trials[0].trial.n_muscles
        strength = np.ones((P, M))
        if self.columns is None:
            strength[:, self.index] = x[: len(self.muscles)].T
        else:
            for j, cols in enumerate(self.columns):
                strength[:, cols] = x[j][:, None]
        k, s = len(self.muscles), self.n_strength
        dyn = lengths = None
        if self.calibrate_dynamics:
            A, c1, c2 = x[s:s + 3]
            dyn = [ActivationDynamics(c1=float(c1[p]), c2=float(c2[p]), shape=float(A[p])) for p in range(P)]
        if self.calibrate_lengths:
            rest = x[s + (3 if self.calibrate_dynamics else 0):]
            lengths = (rest[:k].T, rest[k:].T)
        return strength, dyn, lengths

    def parts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        strength, dyn, lengths = self.unpack(np.asarray(x, dtype=float).reshape(len(self.bounds), -1))
        P = strength.shape[0]
        err, peak = np.zeros(P), np.zeros(P)
        for ct in self.trials:
            emg = np.broadcast_to(_activations(ct, dyn), (P, ct.trial.n_frames, ct.trial.n_muscles))
            variants = None if lengths is None else ct.lengths.variants(ct.trial.muscles, *lengths)
            if self.mode == "emg_driven":
                res = emg_driven(ct.trial, emg, strength, variants)
            elif self.mode == "emg_hybrid":
                res = emg_hybrid(ct.trial, emg, np.ones((P, ct.trial.n_muscles)), strength, variants)
            elif self.mode == "emg_assisted":
                a_, b_, g_ = self.assisted
                res = emg_assisted(ct.trial, emg, a_, b_, g_, strength=strength, variants=variants)
            else:
                raise ValueError(f"calibration mode must be emg_driven, emg_hybrid or emg_assisted, not {self.mode!r}")
            err += moment_error(ct.trial, res.muscle_moments)
            if self.objective == "minJCF":
                joint = joint_for(ct.trial.joints, self.jcf_joint, ct.trial.leg)
                loads = joint_loads(ct.trial, res.actuator_forces())
                # eq. 4's peak: the larger of peak 1 and peak 2 of stance, never a swing frame nor
                # the heel-strike transient (the package's one peak finder)
                pk = stance_peaks(loads.resultant[:, :, ct.trial.joints.index(joint)],
                                  ct.trial.grf_vertical[:, 0 if ct.trial.leg == "l" else 1])
                peak += np.maximum(pk["peak1"], pk["peak2"])
        self.evaluations += P
        return err, peak

    def __call__(self, x: np.ndarray) -> np.ndarray:
        err, peak = self.parts(x)
        if self.objective == "minJCF":
            return err + self.jcf_weight * peak
        return err


def calibrate(trials: list[CalibrationTrial], muscles: tuple[str, ...], *, mode: str = "emg_hybrid",
              calibrate_dynamics: bool = False, objective: str = "minMoments", jcf_joint: str = "knee",
              maxiter: int = 60, popsize: int = 10, seed: int = 0, calibrate_lengths: bool = False,
              log=None, assisted: tuple[float, float, float] = ASSISTED_WEIGHTS,
              groups: StrengthGroups | None = None) -> CalibrationResult:
    """Differential evolution over strength factors (and activation dynamics, lengths) of ``muscles`` on ``trials``;
    with ``groups``, muscles without EMG too (tied to an EMG-mapped muscle, or one factor per free group)."""
    if objective not in ("minMoments", "minJCF"):
        raise ValueError("objective must be minMoments or minJCF")
    t0 = time.perf_counter()
    obj = Objective(trials, muscles, mode, calibrate_dynamics, objective, jcf_joint,
                    calibrate_lengths=calibrate_lengths, assisted=assisted, groups=groups)
    start = obj.start()[:, None]
    if objective == "minJCF":
        err0, peak0 = obj.parts(start)
        obj.jcf_weight = float(err0[0] / max(peak0[0], 1e-9))
    before = float(obj(start)[0])
    history = []

    def callback(xk, convergence=None):
        history.append(float(obj(np.asarray(xk)[:, None])[0]))
        if log:
            log(f"calibration generation {len(history)}: objective {history[-1]:.4g}")

    res = differential_evolution(obj, obj.bounds, vectorized=True, updating="deferred", maxiter=maxiter,
                                 popsize=popsize, seed=seed, tol=1e-6, polish=False, callback=callback,
                                 x0=start[:, 0])
    strength, dyn, lengths = obj.unpack(res.x[:, None])
    dynamics = None
    if calibrate_dynamics:
        d = dyn[0]
        dynamics = {"shape": d.shape, "c1": d.c1, "c2": d.c2}
    fitted = None if lengths is None else {m: (float(lengths[0][0, k]), float(lengths[1][0, k]))
                                           for k, m in enumerate(muscles)}
    names = trials[0].trial.muscles
    factors = {m: float(strength[0, obj.index[k]]) for k, m in enumerate(muscles)}
    group_strength = {}
    if groups is not None:  # every muscle the calibration changed is named
        for m in muscles:
            factors.update({x: factors[m] for x in groups.tied.get(m, ())})
        for g, ms in groups.free.items():
            group_strength[g] = float(strength[0, names.index(ms[0])])
            factors.update({x: group_strength[g] for x in ms})
    return CalibrationResult(tuple(muscles), factors, dynamics, before, float(res.fun), obj.evaluations,
                             time.perf_counter() - t0, history, fitted, obj.jcf_weight, groups=groups,
                             group_strength=group_strength)


def objective_at(trials: list[CalibrationTrial], result: CalibrationResult, *, mode: str = "emg_hybrid",
                 objective: str = "minMoments", jcf_joint: str = "knee",
                 assisted: tuple[float, float, float] = ASSISTED_WEIGHTS) -> float:
    """The objective of a calibration result's strengths and dynamics on ``trials`` whose tables
    already hold the calibrated lengths (made by OpenSim): the exact value of the surrogate's optimum."""
    obj = Objective(trials, result.muscles, mode, result.dynamics is not None, objective, jcf_joint,
                    jcf_weight=result.jcf_weight, assisted=assisted, groups=result.groups)
    x = [result.strength[m] for m in result.muscles]
    if result.groups is not None:
        x += [result.group_strength[g] for g in result.groups.free]
    if result.dynamics is not None:
        x += [result.dynamics["shape"], result.dynamics["c1"], result.dynamics["c2"]]
    return float(obj(np.array(x)[:, None])[0])


# --- the calibration workflow: strides of a configured trial, calibrate, evaluate held out -----


@dataclass
class CalibrationReport:
    """``mcmc-coord calibrate``: the calibration, the strides it used and every mode's metrics
    before and after on the held-out strides."""

    calibration: CalibrationResult
    calibration_trials: list[str]
    held_out: dict[str, dict]  # trial -> mode -> {"before": metrics, "after": metrics}
    objective: str
    mode: str
    jcf_joint: str = "knee"
    statistics: dict = field(default_factory=dict)  # RM-ANOVA + Bonferroni over the held-out strides
    baseline: str = ""  # what "before" means (dynamics of the uncalibrated model)

    def to_dict(self) -> dict:
        return {"calibration": self.calibration.to_dict(), "calibration_trials": self.calibration_trials,
                "held_out": self.held_out, "objective": self.objective, "mode": self.mode,
                "jcf_joint": self.jcf_joint, "baseline": self.baseline, "statistics": self.statistics}


def held_out_metrics(before: list[PreparedTrial], after: list[PreparedTrial], table, mapping,
                      result: CalibrationResult, before_dyn: ActivationDynamics | None = None,
                      configured: ActivationDynamics | None = None, kw: dict | None = None) -> dict:
    """Every mode on each held-out stride, with the initial and the calibrated parameters."""
    from .emg_modes import MODES, mode_metrics, run_mode

    kw = kw or {}
    factors = np.ones(before[0].n_muscles)
    for m, f in result.strength.items():
        factors[before[0].muscles.index(m)] = f
    dyn = ActivationDynamics(**result.dynamics) if result.dynamics else configured
    out = {}
    for t, t_after in zip(before, after):
        before_emg = emg_targets(table, mapping, t.muscles, t.time, before_dyn).values
        after_emg = emg_targets(table, mapping, t.muscles, t.time, dyn).values
        out[t.name] = {mode: {"before": mode_metrics(t, run_mode(mode, t, before_emg, **kw), before_emg),
                              "after": mode_metrics(t_after, run_mode(mode, t_after, after_emg, strength=factors[None], **kw),
                                                    after_emg)}
                       for mode in MODES}
    return out


def held_out_statistics(held_out: dict, jcf_joint: str, leg: str) -> dict:
    """The EMG-informed HJCF paper's statistics on the held-out strides (repeated measures): per
    calibration (before / after) a one-way RM-ANOVA across the modes, and per mode across the
    calibrations, of the hip flexion moment R^2 (1 - SS_res/SS_tot) and the contact-force peaks 1
    and 2 (BW) of the analysed ``jcf_joint``; Bonferroni post-hoc tests where p < 0.05. The units
    are strides of one person: the tests are about that person's strides, and ``stats``
    refuses them below 5 strides and flags differences within the numerical noise."""
    from .stats import MIN_UNITS, rm_anova_with_posthoc
    from .emg_modes import MODES

    strides = list(held_out)
    first = held_out[strides[0]][MODES[0]]["before"]
    joint = joint_for(list(first["contact_peaks_bw"]), jcf_joint, leg)
    hip = f"hip_flexion_{leg}"
    metrics = {"hip_flexion_r2": lambda m: m["moments"][hip]["r2"],
               f"{joint}_peak1_bw": lambda m: m["contact_peaks_bw"][joint]["peak1"],
               f"{joint}_peak2_bw": lambda m: m["contact_peaks_bw"][joint]["peak2"]}
    units = "strides of one subject"
    out = {"units": f"{len(strides)} held-out strides of one subject (repeated measures)", "across_modes": {},
           "across_calibrations": {}}
    if len(strides) < MIN_UNITS:
        out["note"] = (f"{len(strides)} held-out strides: every test is refused (at least {MIN_UNITS} are needed); "
                       "the per-stride metrics are in held_out")
    for name, get in metrics.items():
        out["across_modes"][name] = {cal: rm_anova_with_posthoc(
            [[get(held_out[s][m][cal]) for m in MODES] for s in strides], MODES, units=units)
            for cal in ("before", "after")}
        out["across_calibrations"][name] = {m: rm_anova_with_posthoc(
            [[get(held_out[s][m][cal]) for cal in ("before", "after")] for s in strides], ("uncalibrated", "calibrated"),
            units=units) for m in MODES}
    return out
