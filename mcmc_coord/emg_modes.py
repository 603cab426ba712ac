"""Neural-solution modes of the EMG-informed HJCF paper (EMG-driven, EMG-hybrid, EMG-assisted, static optimisation).

All four use the trial's muscle model (compliant tendons equilibrated at the previous frame's
activation) and the same reserves; they differ in how activations are chosen:

- ``emg_driven``: activations are the EMG-derived activations (muscles without EMG stay at 0);
  no optimisation. The moments the muscles miss are reported (and carried by the reserves).
- ``emg_hybrid``: EMG-mapped muscles fixed at their EMG, the others by static optimisation.
- ``emg_assisted`` (the EMG-informed HJCF paper, eq. 5): alpha * E_moment + beta * sum of squared activations +
  gamma * E_EMG. The moment error of each analysed-leg coordinate is a reserve (strength 1) with
  weight alpha, and gamma (a - emg)^2 = gamma a^2 - 2 gamma emg a + const is a diagonal term plus a
  linear one, so the batched fast path solves it.
- ``static_optimisation``: the weighted SO of the rest of the engine.

Metrics (the EMG-informed HJCF paper, Tables 2-3 style): ``r2`` (coefficient of determination,
1 - SS_res/SS_tot), ``r2_corr`` (squared Pearson correlation, ``metrics``) and RMSE in
N.m/kg over the whole window (``rmse_nm_per_kg``) and over stance (``rmse_stance_nm_per_kg``) of
every analysed-leg joint moment produced by the muscles against inverse dynamics, the same of the
activations against the EMG of the mapped muscles, and the contact-force peaks of stance
(``contact_peaks_bw``: peak 1 / peak 2 = maxima around the two vertical-GRF peaks of the analysed
foot's stance, ``curves.stance_peaks``, clear of the heel-strike transient;
``peak_contact_bw`` is the maximum over the whole window, swing padding and transient included).
In these static modes an excitation equals its activation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .contact import joint_loads
from .feasibility import leg_coordinates
from .solve import SOProblem, solve
from .solve.structure import frame_capacity
from .specs import ASSISTED_WEIGHTS
from .trial import PreparedTrial

MODES = ("static_optimisation", "emg_driven", "emg_hybrid", "emg_assisted")


@dataclass
class ModeResult:
    """One mode's solution for S weight vectors: activations, forces, reserves and the muscles' moments."""
    mode: str
    activations: np.ndarray  # (S, F, M)
    forces: np.ndarray  # (S, F, M)
    reserve_actuation: np.ndarray  # (S, F, C)
    muscle_moments: np.ndarray  # (S, F, C) moments the muscles produce

    def actuator_forces(self) -> np.ndarray:
        return np.concatenate([self.forces, self.reserve_actuation], axis=2)


def _moments(trial: PreparedTrial, forces: np.ndarray) -> np.ndarray:
    return np.stack([forces[:, f] @ trial.moment_arms[f] for f in range(trial.n_frames)], axis=1)


def emg_driven(trial: PreparedTrial, emg: np.ndarray, strength: np.ndarray | None = None,
               variants=None) -> ModeResult:
    """emg: (F, M) or (S, F, M) activations (NaN = no EMG: held at 0)."""
    emg = np.nan_to_num(np.asarray(emg, dtype=float))
    emg = emg[None] if emg.ndim == 2 else emg
    S, F, M = emg.shape
    strength = np.ones((S, M)) if strength is None else np.broadcast_to(strength, (S, M))
    a_prev = np.full((S, M), trial.initial_activation)
    forces = np.zeros((S, F, M))
    for f in range(F):
        cap, passive = frame_capacity(trial, f, a_prev, variants)
        forces[:, f] = (cap * emg[:, f] + passive) * strength
        a_prev = emg[:, f]
    moments = _moments(trial, forces)
    reserves = trial.id_moments[None] - moments
    return ModeResult("emg_driven", emg.copy(), forces, reserves, moments)


def _from_solution(mode: str, trial: PreparedTrial, sol) -> ModeResult:
    return ModeResult(mode, sol.activations, sol.forces, sol.reserve_actuation, _moments(trial, sol.forces))


def emg_hybrid(trial: PreparedTrial, emg: np.ndarray, weights: np.ndarray | None = None,
               strength: np.ndarray | None = None, variants=None) -> ModeResult:
    """EMG-mapped muscles fixed at their EMG, the others by static optimisation."""
    emg = np.asarray(emg, dtype=float)
    mapped = ~np.isnan(emg)
    fixed = np.clip(np.nan_to_num(emg), 0.0, 1.0)
    lb = np.where(mapped, fixed, 0.0)
    ub = np.where(mapped, fixed, 1.0)
    weights = np.ones((1 if emg.ndim == 2 else emg.shape[0], trial.n_muscles)) if weights is None else weights
    return _from_solution("emg_hybrid", trial, solve(trial, SOProblem(weights, bounds=(lb, ub), strength=strength,
                                                          variants=variants)))


def emg_assisted(trial: PreparedTrial, emg: np.ndarray, alpha: float = ASSISTED_WEIGHTS[0],
                 beta: float = ASSISTED_WEIGHTS[1], gamma: float = ASSISTED_WEIGHTS[2],
                 strength: np.ndarray | None = None, variants=None) -> ModeResult:
    """alpha x moment error + beta x squared activations + gamma x squared EMG deviation (the EMG-informed HJCF paper, eq. 5)."""
    emg = np.asarray(emg, dtype=float)
    mapped = ~np.isnan(emg)
    target = np.nan_to_num(emg)
    S = 1 if emg.ndim == 2 else emg.shape[0]
    mapped_any = mapped if emg.ndim == 2 else mapped[0]
    weights = np.broadcast_to(beta + gamma * mapped_any.any(axis=0), (S, trial.n_muscles))
    linear = np.where(mapped, -2.0 * gamma * target, 0.0)
    analysed = np.isin(np.arange(len(trial.coordinates)), leg_coordinates(trial.coordinates, trial.leg))
    reserve_weights = np.where(analysed & (trial.reserve_strength == 1.0), alpha, 1.0)
    sol = solve(trial, SOProblem(weights, linear=linear, reserve_weights=reserve_weights, strength=strength,
                       variants=variants))
    return _from_solution("emg_assisted", trial, sol)


def static_optimisation(trial: PreparedTrial, weights: np.ndarray | None = None,
                        strength: np.ndarray | None = None, variants=None, contact=None) -> ModeResult:
    """Weighted static optimisation (all weights 1 by default); ``contact``: a ``solve.ContactTerm``
    (the FreeBody objective of Amiri and Bull 2022)."""
    weights = np.ones((1, trial.n_muscles)) if weights is None else weights
    return _from_solution("static_optimisation", trial, solve(trial, SOProblem(weights, strength=strength,
                                                                     variants=variants, contact=contact)))


def run_mode(mode: str, trial: PreparedTrial, emg: np.ndarray | None, **kw) -> ModeResult:
    """Run ``mode`` (one of ``MODES``) on ``trial`` with EMG ``emg`` (F, M; NaN = unmapped)."""
    if mode == "static_optimisation":
        return static_optimisation(trial, kw.get("weights"), kw.get("strength"), kw.get("variants"), kw.get("contact"))
    if emg is None:
        raise ValueError(f"mode {mode} needs EMG")
    if mode == "emg_driven":
        return emg_driven(trial, emg, kw.get("strength"), kw.get("variants"))
    if mode == "emg_hybrid":
        return emg_hybrid(trial, emg, kw.get("weights"), kw.get("strength"), kw.get("variants"))
    if mode == "emg_assisted":
        alpha, beta, gamma = (kw.get(k, d) for k, d in zip(("alpha", "beta", "gamma"), ASSISTED_WEIGHTS))
        return emg_assisted(trial, emg, alpha, beta, gamma, kw.get("strength"),
                            kw.get("variants"))
    raise ValueError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")


def mode_metrics(trial: PreparedTrial, result: ModeResult, emg: np.ndarray | None, sample: int = 0) -> dict:
    """Moment R^2 and RMSE (N.m/kg) of the analysed leg, EMG R^2/RMSE, peak contact forces (BW), max reserve (N.m)."""
    mass = trial.body_weight_n / 9.80665
    coords = [k for k in leg_coordinates(trial.coordinates, trial.leg) if trial.reserve_strength[k] == 1.0]
    measured, predicted = trial.id_moments[:, coords], result.muscle_moments[sample][:, coords]
    from .curves import PEAK_WINDOW, STANCE_THRESHOLD_N, stance_frames, stance_peaks
    from .metrics import r2_correlation, r2_determination

    grf = trial.grf_vertical[:, 0 if trial.leg == "l" else 1]
    stance = stance_frames(grf)
    out = {"mode": result.mode, "moments": {}, "definitions": {
        "r2": "1 - SS_res/SS_tot over the window", "r2_corr": "squared Pearson correlation over the window",
        "rmse_nm_per_kg": "over every frame of the window", "rmse_stance_nm_per_kg": "over the stance frames",
        "contact_peaks_bw": f"maxima within +-{PEAK_WINDOW:.0%} of stance around the two vertical-GRF peaks (stance: GRF > {STANCE_THRESHOLD_N:g} N; "
                            "curves.stance_peaks), BW",
        "peak_contact_bw": "maximum over the whole window (swing padding included), BW"}}
    r2 = r2_determination(measured, predicted, axis=0)
    r2c = r2_correlation(measured, predicted, axis=0)
    rmse = np.sqrt(((measured - predicted) ** 2).mean(axis=0)) / mass
    rmse_st = np.sqrt(((measured[stance] - predicted[stance]) ** 2).mean(axis=0)) / mass
    for j, k in enumerate(coords):
        out["moments"][trial.coordinates[k]] = {"r2": float(r2[j]), "r2_corr": float(r2c[j]),
                                                "rmse_nm_per_kg": float(rmse[j]),
                                                "rmse_stance_nm_per_kg": float(rmse_st[j])}
    if emg is not None:
        e = emg if emg.ndim == 2 else emg[sample]
        mapped = np.nonzero(~np.isnan(e[0]))[0]
        act = result.activations[sample][:, mapped]
        target = e[:, mapped]
        r2e = r2_determination(target, act, axis=0)
        r2ec = r2_correlation(target, act, axis=0)
        rmsee = np.sqrt(((target - act) ** 2).mean(axis=0))
        out["excitations"] = {trial.muscles[m]: {"r2": float(r2e[j]), "r2_corr": float(r2ec[j]), "rmse": float(rmsee[j])}
                              for j, m in enumerate(mapped)}
    loads = joint_loads(trial, result.actuator_forces()[sample:sample + 1])
    bw = loads.in_body_weights()[0]
    out["peak_contact_bw"] = {j: float(bw[:, k].max()) for k, j in enumerate(trial.joints) if j.endswith("_" + trial.leg)}
    out["contact_peaks_bw"] = {}
    for k, j in enumerate(trial.joints):
        if j.endswith("_" + trial.leg):
            pk = stance_peaks(bw[:, k], grf)
            out["contact_peaks_bw"][j] = {"peak1": float(pk["peak1"]), "peak2": float(pk["peak2"]),
                                          "time1_s": float(trial.time[pk["frame1"]]),
                                          "time2_s": float(trial.time[pk["frame2"]])}
    out["max_reserve_nm"] = float(np.abs(result.reserve_actuation[sample][:, coords]).max())
    return out


@dataclass
class ModesReport:
    """``mcmc-coord modes``: the metrics of every mode on one configured trial."""

    trial: str
    metrics: dict[str, dict]  # mode -> mode_metrics(...)
    #: the curves behind the excitation metrics (``excitation_curves``), for figures; not in ``to_dict``
    curves: dict | None = None

    def to_dict(self) -> dict:
        return {"trial": self.trial, "modes": self.metrics}


def excitation_curves(trial: PreparedTrial, results: dict[str, ModeResult], emg: np.ndarray, sample: int = 0) -> dict:
    """Measured EMG and every mode's activation of the EMG-mapped muscles over the window:
    ``time_s`` (F,), ``muscles`` (k names), ``emg`` (F, k) and ``activation`` {mode: (F, k)}
    (dimensionless), the arrays ``mode_metrics``' excitation R^2/RMSE are computed from."""
    e = emg if emg.ndim == 2 else emg[sample]
    mapped = np.nonzero(~np.isnan(e[0]))[0]
    return {"time_s": np.asarray(trial.time, float).copy(), "muscles": [trial.muscles[m] for m in mapped],
            "emg": e[:, mapped].copy(), "activation": {mode: r.activations[sample][:, mapped].copy()
                                                       for mode, r in results.items()}}
