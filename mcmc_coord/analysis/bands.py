"""Solution bands of a Monte Carlo run and the metrics of the Monte Carlo paper (the Monte Carlo knee paper).

Everything here is a pure function of arrays. ``load_bands`` (reading only the Parquet columns it
needs) builds the arrays; the rest computes, per joint of the analysed leg, the band over the
stance phase normalised to 101 points and the paper's tables and figures' numbers:

- Table 2: knee band width (and the band's min and max) at the two characteristic peaks of the
  vertical GRF;
- Table 3: mean +- SD over stance of the band width of hip, knee and ankle, for all solutions
  and for the 10th-90th percentile band;
- Fig. 5: hip and ankle impulse of the solutions with the smallest / largest knee impulse,
  relative to the smallest / largest impulse of the band;
- Fig. 6: knee force of those solutions minus the reference (all weights 1) at the two peaks;
- Figs. 7-8: percent change of the impulse of the ten main knee muscles vs the reference;
- Fig. 9: the weight vectors of those two strategies.

Units: contact forces in body weights (BW); impulses are areas under the time-normalised curve
(BW x % stance), so they compare across subjects of different stance durations.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RunError
from ..curves import STANCE_THRESHOLD_N, grf_peaks, joint_for, stance_window

POINTS = 101
#: the ten primary knee muscles of the Monte Carlo knee paper (VL, VM, RF, BFL, SART, TFL, SM, ST, LG, MG)
KNEE_MUSCLES = ("vaslat", "vasmed", "recfem", "bflh", "sart", "tfl", "semimem", "semiten", "gaslat", "gasmed")
JOINT_KINDS = ("hip", "knee", "ankle")


@dataclass
class Bands:
    """Time-normalised curves of one (trial, condition) of a run.

    curves[kind]: (S, 101) resultant contact force in BW; grf: (101,) vertical GRF of the analysed
    foot in BW; samples: (S,) sample numbers (row 0 is sample 0, the all-ones reference);
    muscle_impulse[muscle]: (S,) area under its force over normalised stance (N x % stance).
    """

    trial: str
    condition: str
    leg: str
    body_weight_n: float
    stance_s: tuple[float, float]
    joints: dict[str, str]
    samples: np.ndarray
    curves: dict[str, np.ndarray]
    grf: np.ndarray
    weights: np.ndarray
    weight_names: tuple[str, ...]
    muscle_impulse: dict[str, np.ndarray] = field(default_factory=dict)
    #: (S, 101) max |reserve actuation| (N.m) over the analysed leg's coordinates, over stance
    reserve: np.ndarray | None = None

    @property
    def pct(self) -> np.ndarray:
        return np.linspace(0.0, 100.0, POINTS)

    @property
    def peaks(self) -> tuple[int, int]:
        return grf_peaks(self.grf)

    @property
    def reference(self) -> int:
        return int(np.nonzero(self.samples == 0)[0][0])


# --- pure functions --------------------------------------------------------------------------


def normalise(time: np.ndarray, curves: np.ndarray, window: tuple[float, float], points: int = POINTS) -> np.ndarray:
    """Curves (..., F) sampled at ``time`` -> (..., points) evenly over ``window`` (linear)."""
    t = np.linspace(window[0], window[1], points)
    hi = np.clip(np.searchsorted(time, t, side="right"), 1, time.size - 1)
    lo = hi - 1
    frac = np.clip((t - time[lo]) / (time[hi] - time[lo]), 0.0, 1.0)
    return curves[..., lo] * (1.0 - frac) + curves[..., hi] * frac


def band(curves: np.ndarray, reference: int = 0) -> dict[str, np.ndarray]:
    """Band of (S, P) curves: min, max, 10th/90th percentile, median and the reference solution."""
    p10, median, p90 = np.percentile(curves, [10, 50, 90], axis=0)
    return {"min": curves.min(axis=0), "max": curves.max(axis=0), "p10": p10, "p90": p90,
            "median": median, "reference": curves[reference]}


def bandwidth(curves: np.ndarray, percentiles: tuple[float, float] | None = None) -> np.ndarray:
    """Width of the band at every point: max - min, or between two percentiles."""
    if percentiles is None:
        return curves.max(axis=0) - curves.min(axis=0)
    lo, hi = np.percentile(curves, percentiles, axis=0)
    return hi - lo


def area(curves: np.ndarray, pct: np.ndarray | None = None, between: tuple[int, int] | None = None) -> np.ndarray:
    """Area under each curve over % stance, optionally between two point indices (inclusive)."""
    pct = np.linspace(0.0, 100.0, curves.shape[-1]) if pct is None else pct
    if between is not None:
        a, b = between
        curves, pct = curves[..., a:b + 1], pct[a:b + 1]
    return np.trapezoid(curves, pct, axis=-1)


def relative_area_difference(unconstrained: np.ndarray, constrained: np.ndarray, between: tuple[int, int]) -> np.ndarray:
    """RAD per weight vector (%): (area constrained - area unconstrained) / area unconstrained x 100,
    between the two GRF peaks (the Monte Carlo knee paper). Rows of both arrays must be the same weight vectors."""
    a_u, a_c = area(unconstrained, between=between), area(constrained, between=between)
    return (a_c - a_u) / a_u * 100.0


def extremes(knee: np.ndarray) -> tuple[int, int]:
    """Rows of the solutions with the smallest and the largest knee impulse."""
    imp = area(knee)
    return int(np.argmin(imp)), int(np.argmax(imp))


# --- the paper's numbers for one run ----------------------------------------------------------


def summarise(b: Bands) -> dict:
    """All per-subject numbers of the Monte Carlo knee paper for one (trial, condition); JSON-able."""
    i1, i2 = b.peaks
    ref = b.reference
    knee = b.curves["knee"]
    lo, hi = extremes(knee)
    out = {"trial": b.trial, "condition": b.condition, "samples": int(b.samples.size),
           "stance_s": list(b.stance_s), "peaks_pct": [i1, i2], "joints": b.joints}
    out["table2_knee_peaks"] = {
        name: {"bandwidth": float(knee[:, i].max() - knee[:, i].min()), "min": float(knee[:, i].min()),
               "max": float(knee[:, i].max()), "bandwidth_10_90": float(bandwidth(knee[:, i:i + 1], (10, 90))[0])}
        for name, i in (("peak1", i1), ("peak2", i2))}
    out["table3_stance"] = {}
    for kind, curves in b.curves.items():
        full, inner = bandwidth(curves), bandwidth(curves, (10, 90))
        out["table3_stance"][kind] = {"mean": float(full.mean()), "sd": float(full.std(ddof=1)),
                                      "mean_10_90": float(inner.mean()), "sd_10_90": float(inner.std(ddof=1))}
    auc = {kind: area(c) for kind, c in b.curves.items()}
    out["fig5_cross_joint_pct"] = {
        kind: {"min_knee_vs_band_min": float((auc[kind][lo] - auc[kind].min()) / auc[kind].min() * 100),
               "max_knee_vs_band_max": float((auc[kind].max() - auc[kind][hi]) / auc[kind].max() * 100)}
        for kind in ("hip", "ankle") if kind in auc}
    out["fig6_peak_differences_bw"] = {
        "max_minus_ref": [float(knee[hi, i] - knee[ref, i]) for i in (i1, i2)],
        "min_minus_ref": [float(knee[lo, i] - knee[ref, i]) for i in (i1, i2)]}
    out["fig78_knee_muscle_impulse_pct"] = {
        "min_knee": {m: _pct_change(v[lo], v[ref]) for m, v in b.muscle_impulse.items()},
        "max_knee": {m: _pct_change(v[hi], v[ref]) for m, v in b.muscle_impulse.items()}}
    out["fig9_weights"] = {"names": list(b.weight_names), "min_knee": b.weights[lo].tolist(),
                           "max_knee": b.weights[hi].tolist(),
                           "min_knee_sample": int(b.samples[lo]), "max_knee_sample": int(b.samples[hi])}
    out["reference_knee_peaks_bw"] = [float(knee[ref, i1]), float(knee[ref, i2])]
    out["impulse_bw_pct_stance"] = {kind: {"min": float(v.min()), "max": float(v.max()), "reference": float(v[ref])}
                                    for kind, v in auc.items()}
    out["definitions"] = DEFINITIONS
    return out


def _pct_change(value: float, reference: float) -> float:
    return float((value - reference) / reference * 100.0) if reference > 1e-9 else float("nan")


# --- reading a run ----------------------------------------------------------------------------


def trial_info(run: Path, trial: str) -> dict:
    """What a run recorded of a trial besides the results (``RUN/trials/<trial>.json``), verified
    against the manifest (``store.read_trial_info``)."""
    from ..store import read_trial_info

    return read_trial_info(run, trial)


def run_trials(run: Path) -> list[str]:
    """The trials a run folder holds (its manifest's plans)."""
    from ..store import read_manifest, split_plan_key

    return sorted({split_plan_key(key)[0] for key in (read_manifest(run) or {}).get("plans", {})})


def band_columns(leg: str, joints_all, muscles, coordinates) -> list[str]:
    """The result columns ``load_bands`` reads of a trial (its leg and names, as ``trial_info``
    records them): the analysed leg's hip, knee and ankle contact forces, its knee muscles' forces
    and its coordinates' reserves, after ``sample`` and ``frame``."""
    from ..feasibility import leg_coordinates  # the leg's joints (not arm_*_r)

    joints = [joint_for(joints_all, kind, leg) for kind in JOINT_KINDS]
    knee_muscles = [f"{m}_{leg}" for m in KNEE_MUSCLES if f"{m}_{leg}" in muscles]
    leg_coords = [coordinates[i] for i in leg_coordinates(coordinates, leg)]
    return (["sample", "frame"] + [f"jcf_{j}_res" for j in joints] + [f"force_{m}" for m in knee_muscles]
            + [f"reserve_{c}" for c in leg_coords])


def load_bands(run: Path, trial: str | None = None, condition: str = "unconstrained",
               columns: dict | None = None) -> Bands:
    """Read the columns the band analysis needs from a run folder. ``columns``: those result
    columns (``band_columns``; name -> numpy values over every sample, in chunk order, as the
    files give them) as the run's chunks handed them back, instead of reading the results."""
    from ..feasibility import leg_coordinates
    from ..store import read_results, read_weights

    run = Path(run)
    if trial is None:
        trials = run_trials(run)
        if len(trials) != 1:
            raise RunError(f"{run} holds trials {trials}; name one")
        trial = trials[0]
    info = trial_info(run, trial)
    leg, joints_all = info["leg"], info["joints"]
    joints = {kind: joint_for(joints_all, kind, leg) for kind in JOINT_KINDS}
    muscles = [f"{m}_{leg}" for m in KNEE_MUSCLES if f"{m}_{leg}" in info["muscles"]]
    leg_coords = [info["coordinates"][i] for i in leg_coordinates(info["coordinates"], leg)]
    if columns is None:
        table = read_results(run, columns=band_columns(leg, joints_all, info["muscles"], info["coordinates"]),
                             trial=trial, condition=condition)
        columns = {name: table[name].to_numpy() for name in table.column_names}
    samples_col, frames = columns["sample"], columns["frame"]
    samples, row = np.unique(samples_col, return_inverse=True)
    F = len(info["time"])
    if samples_col.size != samples.size * F:
        raise RunError(f"{run}: {samples_col.size} rows for {samples.size} samples x {F} frames; is the run complete?")

    def grid(name):
        out = np.zeros((samples.size, F))
        out[row, frames] = columns[name]
        return out

    time = np.asarray(info["time"])
    grf_leg = np.asarray(info["grf_vertical"])[:, 0 if leg == "l" else 1]
    window = stance_window(time, grf_leg)
    bw = info["body_weight_n"]
    curves = {kind: normalise(time, grid(f"jcf_{j}_res") / bw, window) for kind, j in joints.items()}
    impulses = {m: area(normalise(time, grid(f"force_{m}"), window)) for m in muscles}
    reserve = None
    if leg_coords:  # the largest reserve over the analysed leg's coordinates, on the stance points
        reserve = normalise(time, np.max([np.abs(grid(f"reserve_{c}")) for c in leg_coords], axis=0), window)
    wt = read_weights(run, trial)
    w_samples = wt["sample"].to_numpy()
    sampled = [f"w_{m}" for m in info["muscles"] if m.endswith("_" + leg)]
    order = np.searchsorted(w_samples, samples) if np.all(np.diff(w_samples) > 0) else None
    if order is None or not np.array_equal(w_samples[order], samples):
        raise RunError(f"{run}: weights and results of {trial} do not hold the same samples")
    weights = np.column_stack([wt[c].to_numpy()[order] for c in sampled])
    return Bands(trial, condition, leg, bw, window, joints, samples, curves,
                 normalise(time, grf_leg / bw, window), weights, tuple(c[2:] for c in sampled), impulses, reserve)


# --- reserves inside the bands ------------------------------------------------------------------

#: what every number of ``summarise`` / ``compare_conditions`` is, for the JSON outputs
DEFINITIONS = {
    "curves": "resultant joint contact force on the child body / body weight (BW), stance (vertical GRF of the "
              f"analysed foot > {STANCE_THRESHOLD_N:g} N) normalised to 101 points",
    "bandwidth": "max - min over the solutions at each stance point (BW); 'mean'/'sd' are over the 101 points",
    "bandwidth_10_90": "90th - 10th percentile over the solutions at each stance point (BW)",
    "impulse_bw_pct_stance": "area under the normalised curve, BW x % stance (diagnostics.json's knee_impulse is "
                             "BW x s over the raw window frames: a different quantity)",
    "peaks": "GRF peaks (curves.grf_peaks): maxima of the vertical GRF in the first and second half of stance "
             "(stance point index); Table 2 and Fig. 6 read the band at these instants, as the Monte Carlo paper",
    "rad_pct": "(area EMG-constrained - area unconstrained) / area unconstrained x 100 between the GRF peaks, "
               "per weight vector",
    "reserve_nm": "max |reserve actuation| over the analysed leg's coordinates (N.m), per stance point",
}


def reserve_flags(b: Bands, threshold: float) -> dict[str, np.ndarray]:
    """Samples and stance points whose analysed-leg reserves exceed ``threshold`` (N.m):
    ``samples`` (S,) bool, ``points`` (101,) count of flagged samples per point. The reference
    (sample 0) is flagged like any other."""
    if b.reserve is None:
        raise ValueError(f"{b.trial}/{b.condition}: no reserve columns were read")
    over = b.reserve > threshold
    return {"samples": over.any(axis=1), "points": over.sum(axis=0)}


def filter_reserves(b: Bands, threshold: float) -> Bands:
    """The band without the solutions whose analysed-leg reserves exceed ``threshold`` (N.m) at any
    stance point. The reference (sample 0) is kept (it anchors the figures) even when flagged;
    ``reserve_dependence`` says whether it was."""
    import dataclasses

    keep = ~reserve_flags(b, threshold)["samples"]
    keep[b.reference] = True
    if keep.sum() < 2:
        raise ValueError(f"{b.trial}/{b.condition}: fewer than two solutions keep reserves <= {threshold} N.m")
    return dataclasses.replace(
        b, samples=b.samples[keep], curves={k: v[keep] for k, v in b.curves.items()}, weights=b.weights[keep],
        muscle_impulse={k: v[keep] for k, v in b.muscle_impulse.items()}, reserve=b.reserve[keep])


def reserve_dependence(b: Bands, threshold: float) -> dict:
    """How much of the band depends on solutions whose reserves exceed ``threshold`` (N.m): the
    flagged samples and stance points, and the mean band width (BW) per joint with and without them."""
    flags = reserve_flags(b, threshold)
    out = {"threshold_nm": float(threshold), "samples": int(b.samples.size),
           "flagged_samples": int(flags["samples"].sum()),
           "flagged_fraction": float(flags["samples"].mean()),
           "reference_flagged": bool(flags["samples"][b.reference]),
           "points_with_flagged_samples": int((flags["points"] > 0).sum()),
           "max_reserve_nm": float(b.reserve.max()), "bandwidth_mean_bw": {}}
    kept = None
    try:
        kept = filter_reserves(b, threshold)
    except ValueError:
        pass
    for kind, curves in b.curves.items():
        full = float(bandwidth(curves).mean())
        without = float(bandwidth(kept.curves[kind]).mean()) if kept is not None else float("nan")
        out["bandwidth_mean_bw"][kind] = {"all": full, "without_flagged": without,
                                          "share_from_flagged_pct": (full - without) / full * 100 if full else 0.0}
    return out
