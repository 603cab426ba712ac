"""EMG-assisted weights (alpha, beta, gamma) chosen by a documented sweep (issue 26).

    python bench/assisted_weights.py uhlrich [--strides 3]   # configs/uhlrich2022_sub1.toml
    python bench/assisted_weights.py moco                    # configs/rajagopal2016_moco.toml (configured trial)
    python bench/assisted_weights.py moco --unscaled         # the same with [emg] scale = "none" (raw EMG)
    python bench/assisted_weights.py all

The EMG-informed HJCF paper (eq. 5) minimises alpha E_moment + beta E_sumEXC + gamma E_EMG and
says: "With alpha set to 1, beta and gamma weightings were optimised to balance between joint
moment error and muscle excitation errors" (Sartori et al. 2014). It states neither the values nor
the rule. So the sweep keeps alpha = 1, as the paper does, and runs ``emg_modes.emg_assisted``
over a grid of beta and gamma on the subject's strides, prepared and EMG-scaled as ``mcmc-coord
modes --strides N`` does: scales fitted once, on stride 1, and used for every stride.

Per grid point and stride it records what ``emg_modes.mode_metrics`` computes: the moment R^2 and
RMSE (N.m/kg, whole window) of the analysed leg's coordinates, the R^2 and RMSE of the EMG-mapped
muscles' activations against their EMG, the largest analysed-leg reserve (N.m) and the hip and knee
contact peaks (BW, the larger of stance peak 1 and peak 2). Static optimisation is run beside
it as the reference.

The rule (``pick``), fixed before the sweep ran: among the points whose mean moment RMSE stays
within ``MOMENT_TOLERANCE_NM_PER_KG`` of static optimisation's, the one with the smallest mean EMG
RMSE (ties: the smaller moment RMSE, then the grid order). If no point qualifies, the one with
the smallest moment RMSE. Contact forces are recorded but never used to choose: they are
the quantity under study.

Results go to ``bench/results/assisted_weights.json`` (each part replaces its own key).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "assisted_weights.json"

#: alpha fixed at 1 (the paper); beta and gamma on a log grid around the shipped defaults (1, 1, 100)
GRID = {"alpha": (1.0,), "beta": (0.1, 1.0, 10.0), "gamma": (1.0, 10.0, 100.0, 1000.0, 10000.0)}
#: how much worse than static optimisation's mean moment RMSE a chosen point may be (N.m/kg)
MOMENT_TOLERANCE_NM_PER_KG = 0.05
METRICS = ("moment_r2", "moment_rmse_nm_per_kg", "emg_r2", "emg_rmse", "max_reserve_nm", "hip_peak_bw",
           "knee_peak_bw", "hip_window_max_bw", "knee_window_max_bw")
CONFIGS = {"uhlrich": "configs/uhlrich2022_sub1.toml", "moco": "configs/rajagopal2016_moco.toml"}


def _cache() -> Path | None:
    c = os.environ.get("MCMC_COORD_TEST_CACHE")
    return Path(c) if c else None


def summarise(trial, metrics: dict) -> dict:
    """The sweep's numbers from one ``mode_metrics`` result: means over the analysed leg's
    coordinates and over the EMG-mapped muscles, the largest reserve, the hip and knee peaks."""
    from mcmc_coord.curves import joint_for

    moments = list(metrics["moments"].values())
    exc = list(metrics.get("excitations", {}).values())
    peaks = metrics["contact_peaks_bw"]
    out = {"moment_r2": float(np.mean([m["r2"] for m in moments])),
           "moment_rmse_nm_per_kg": float(np.mean([m["rmse_nm_per_kg"] for m in moments])),
           "emg_r2": float(np.mean([e["r2"] for e in exc])) if exc else float("nan"),
           "emg_rmse": float(np.mean([e["rmse"] for e in exc])) if exc else float("nan"),
           "max_reserve_nm": metrics["max_reserve_nm"]}
    for kind in ("hip", "knee"):
        p = peaks[joint_for(list(peaks), kind, trial.leg)]
        out[f"{kind}_peak_bw"] = max(p["peak1"], p["peak2"])
        out[f"{kind}_window_max_bw"] = metrics["peak_contact_bw"][joint_for(list(peaks), kind, trial.leg)]
    return out


def point_metrics(trial, targets, alpha: float, beta: float, gamma: float, strength=None) -> dict:
    """One grid point on one stride: ``summarise`` of ``mode_metrics`` of ``emg_assisted``."""
    from mcmc_coord.emg_modes import emg_assisted, mode_metrics

    res = emg_assisted(trial, targets, alpha, beta, gamma, strength=strength)
    return summarise(trial, mode_metrics(trial, res, targets))


def pick(points: list[dict], so: dict, tolerance: float = MOMENT_TOLERANCE_NM_PER_KG) -> dict:
    """The documented rule: the smallest mean EMG RMSE among points whose mean moment RMSE is at
    most static optimisation's + ``tolerance`` (N.m/kg); none: the smallest moment RMSE.
    ``points``: dicts with ``alpha``, ``beta``, ``gamma``, ``moment_rmse_nm_per_kg``, ``emg_rmse``."""
    limit = so["moment_rmse_nm_per_kg"] + tolerance
    eligible = [p for p in points if p["moment_rmse_nm_per_kg"] <= limit]
    order = range(len(points))
    if eligible:
        best = min(zip(eligible, order), key=lambda po: (po[0]["emg_rmse"], po[0]["moment_rmse_nm_per_kg"], po[1]))[0]
        why = f"smallest EMG RMSE with moment RMSE <= SO's {so['moment_rmse_nm_per_kg']:.4f} + {tolerance} N.m/kg"
    else:
        best = min(zip(points, order), key=lambda po: (po[0]["moment_rmse_nm_per_kg"], po[1]))[0]
        why = f"no point within SO's moment RMSE + {tolerance} N.m/kg: the smallest moment RMSE"
    return {"alpha": best["alpha"], "beta": best["beta"], "gamma": best["gamma"], "why": why, "limit_nm_per_kg": limit}


def _prepared_windows(cfg, strides: int | None, log):
    """(configuration, trial) per stride, prepared and EMG-scaled as ``modes --strides`` does
    (``workflows.modes.stride_trials``)."""
    from mcmc_coord.workflows.modes import stride_trials

    return stride_trials(cfg, strides, _cache(), log)[0]


def sweep(config: str, strides: int | None, unscaled: bool = False, log=print) -> dict:
    import itertools

    import mcmc_coord as mc
    from mcmc_coord.emg_modes import mode_metrics, static_optimisation
    from mcmc_coord.workflows.inputs import calibrated_strength, emg_targets_for

    t0 = time.perf_counter()
    cfg = mc.load_config(ROOT / config)
    if unscaled:  # the raw EMG: a mapped muscle's EMG may then be infeasible, and the weights trade off
        cfg = dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, scale="none"))
    inputs = []
    for c, trial in _prepared_windows(cfg, strides, log):
        strength = calibrated_strength(c, trial)
        inputs.append((trial, emg_targets_for(c, trial).values, None if strength is None else strength[None]))
    log(f"{len(inputs)} strides prepared in {time.perf_counter() - t0:.0f} s")
    so_rows = [summarise(t, mode_metrics(t, static_optimisation(t, strength=s), e)) for t, e, s in inputs]
    so = {k: float(np.mean([r[k] for r in so_rows])) for k in METRICS}
    points = []
    for alpha, beta, gamma in itertools.product(GRID["alpha"], GRID["beta"], GRID["gamma"]):
        rows = [point_metrics(t, e, alpha, beta, gamma, s) for t, e, s in inputs]
        mean = {k: float(np.mean([r[k] for r in rows])) for k in METRICS}
        points.append({"alpha": alpha, "beta": beta, "gamma": gamma, **mean, "per_stride": rows})
        log(f"alpha {alpha:g} beta {beta:g} gamma {gamma:g}: moment RMSE {mean['moment_rmse_nm_per_kg']:.3f} N.m/kg, "
            f"EMG RMSE {mean['emg_rmse']:.3f}, reserve {mean['max_reserve_nm']:.1f} N.m, "
            f"hip {mean['hip_peak_bw']:.2f} BW, knee {mean['knee_peak_bw']:.2f} BW")
    chosen = pick(points, so)
    # a choice on the grid's edge (most EMG weight the grid allows) is a bound, not a balance
    chosen["at_grid_edge"] = (chosen["gamma"] / chosen["beta"] == max(GRID["gamma"]) / min(GRID["beta"])
                              or chosen["gamma"] / chosen["beta"] == min(GRID["gamma"]) / max(GRID["beta"]))
    default = next(p for p in points if (p["alpha"], p["beta"], p["gamma"]) == (1.0, 1.0, 100.0))
    best = next(p for p in points if (p["alpha"], p["beta"], p["gamma"]) == (chosen["alpha"], chosen["beta"], chosen["gamma"]))
    return {"config": config, "emg_scale": "none" if unscaled else cfg.emg.scale, "strides": [t.name for t, _, _ in inputs], "grid": GRID,
            "rule": {"moment_tolerance_nm_per_kg": MOMENT_TOLERANCE_NM_PER_KG, "text": pick.__doc__.split("``points``")[0].strip()},
            "definitions": {"moment_r2": "mean over the analysed leg's coordinates of mode_metrics' r2 (1 - SS_res/SS_tot)",
                            "moment_rmse_nm_per_kg": "mean over those coordinates of the whole-window RMSE, N.m/kg",
                            "emg_r2": "mean over the EMG-mapped muscles of activation-vs-EMG r2",
                            "emg_rmse": "mean over the EMG-mapped muscles of activation-vs-EMG RMSE (dimensionless)",
                            "max_reserve_nm": "largest analysed-leg reserve over the window, N.m",
                            "hip_peak_bw/knee_peak_bw": "larger of stance peak 1 and peak 2 (curves.stance_peaks), BW",
                            "hip_window_max_bw/knee_window_max_bw": "maximum over the whole window (mode_metrics' peak_contact_bw), BW",
                            "means": "over strides; per_stride holds each"},
            "static_optimisation": {**so, "per_stride": so_rows}, "points": points,
            "chosen": chosen, "chosen_metrics": {k: best[k] for k in METRICS},
            "default_metrics": {k: default[k] for k in METRICS},
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=["uhlrich", "moco", "all"])
    ap.add_argument("--strides", type=int, default=3, help="Uhlrich strides (the Moco recording holds one stance)")
    ap.add_argument("--unscaled", action="store_true", help='[emg] scale = "none" (key <part>_unscaled)')
    args = ap.parse_args(argv)
    out = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    for part in (["uhlrich", "moco"] if args.part == "all" else [args.part]):
        key = part + ("_unscaled" if args.unscaled else "")
        out[key] = sweep(CONFIGS[part], args.strides if part == "uhlrich" else None, args.unscaled)
        out[key]["command"] = (f"python bench/assisted_weights.py {part}" + (f" --strides {args.strides}" if part == "uhlrich" else "")
                               + (" --unscaled" if args.unscaled else ""))
        RESULTS.write_text(json.dumps(out, indent=1, default=float) + "\n")
        print(f"{key}: chosen {out[key]['chosen']} in {out[key]['wall_s']} s -> {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
