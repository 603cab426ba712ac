"""EMG-constrained results that are mechanically sound (issue 20): the numbers the docs quote.

    python bench/emg_feasibility.py moco                 # Moco reference solution, EMG-constrained
    python bench/emg_feasibility.py uhlrich [--samples 1000] [--out runs/emg_feasibility]
    python bench/emg_feasibility.py pushoff              # why the unscaled band needs ankle reserve
    python bench/emg_feasibility.py all

``uhlrich`` runs the shipped configuration twice into one folder (unconstrained, then
EMG-constrained with the fitted scales; same seed, so the weight vectors pair), and once more
EMG-constrained with ``emg.scale = "none"`` into ``<out>-unscaled`` (``before_unscaled``: the same
numbers before scaling, against the same unconstrained run and limit), then reads: the
fitted scales, the reference solution's left-leg reserve before and after scaling, the
per-solution largest left-leg reserve in both conditions against max(2 N.m, 1.1 x the
unconstrained run's largest), the knee band-width ratio, and the seed's Table 1 (RAD increases
and decreases between the GRF peaks, Wilcoxon signed-rank with effect size). ``moco`` fits the
Moco subject's scales (in-sample: its recording holds one stance) and reports the EMG-constrained
reference solution's knee and hip peaks (BW) and largest right-leg reserve. Results go to
``bench/results/emg_feasibility.json`` (each part replaces its own key).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "emg_feasibility.json"


def _cache() -> Path | None:
    c = os.environ.get("MCMC_COORD_TEST_CACHE")
    return Path(c) if c else None


def moco() -> dict:
    import dataclasses

    import numpy as np

    import mcmc_coord as mc
    from mcmc_coord.curves import joint_for
    from mcmc_coord.workflows.inputs import solver_conditions
    from mcmc_coord.workflows.emg_scales import resolve_scales
    from mcmc_coord.solve import simulate

    cfg = mc.load_config(ROOT / "configs" / "rajagopal2016_moco.toml", overrides={"run.condition": "emg_constrained"})
    trial = mc.prepare(cfg, cache=_cache())
    out = {"config": "configs/rajagopal2016_moco.toml"}
    ones = np.ones((1, trial.n_muscles))
    from mcmc_coord.feasibility import leg_coordinates

    leg = leg_coordinates(trial.coordinates, trial.leg)
    for label, c in (("unscaled", dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, scale="none"))),
                     ("fitted", None)):
        if c is None:
            c, record = resolve_scales(cfg, trial, None, cache=_cache())
            out["scales"] = record
        sim = simulate(trial, solver_conditions(c, trial, log=lambda m: None).problem(ones))
        peaks = {}
        for kind in ("knee", "hip"):
            j = sim.loads.joints.index(joint_for(sim.loads.joints, kind, trial.leg))
            peaks[kind] = float(sim.loads.resultant[0, :, j].max() / trial.body_weight_n)
        res = np.abs(sim.solution.reserve_actuation[0][:, leg])
        out[label] = {"knee_peak_bw": peaks["knee"], "hip_peak_bw": peaks["hip"],
                      "leg_reserve_max_nm": float(res.max()),
                      "leg_reserve_max_coordinate": trial.coordinates[leg[int(res.max(axis=0).argmax())]]}
    free = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, condition="unconstrained"))
    sim = simulate(trial, solver_conditions(free, trial, log=lambda m: None).problem(ones))
    out["unconstrained"] = {
        "knee_peak_bw": float(sim.loads.resultant[0, :, sim.loads.joints.index(joint_for(sim.loads.joints, "knee", trial.leg))].max()
                              / trial.body_weight_n),
        "hip_peak_bw": float(sim.loads.resultant[0, :, sim.loads.joints.index(joint_for(sim.loads.joints, "hip", trial.leg))].max()
                             / trial.body_weight_n),
        "leg_reserve_max_nm": float(np.abs(sim.solution.reserve_actuation[0][:, leg]).max())}
    f = out["fitted"]
    out["done_when"] = {"knee_and_hip_peaks_at_most_5_bw": f["knee_peak_bw"] <= 5 and f["hip_peak_bw"] <= 5,
                        "reserves_at_most_5_nm": f["leg_reserve_max_nm"] <= 5}
    return out


def _leg_max(folder: Path, trial_name: str, condition: str):
    """Per solution (in sample order) the largest analysed-leg reserve over the window (N.m)."""
    import numpy as np

    from mcmc_coord.store import read_results

    t = read_results(folder, columns=["sample", "leg_reserve_max_nm"], trial=trial_name, condition=condition)
    s, first = np.unique(t["sample"].to_numpy(), return_index=True)
    return t["leg_reserve_max_nm"].to_numpy()[first].astype(float)


def _condition_numbers(bu, bc, u, c, limit: float) -> dict:
    """One EMG-constrained run against the unconstrained one (the same weight vectors): reserves,
    share within the limit, knee band-width ratio and the seed's Table 1."""
    import numpy as np

    from mcmc_coord.analysis.rad_table import table1

    assert np.array_equal(bu.samples, bc.samples), "the two runs do not pair by weight vector"
    t1 = table1(bu, bc)
    return {"leg_reserve_max_nm": {"max": float(c.max()), "median": float(np.median(c)), "p95": float(np.percentile(c, 95))},
            "share_within_limit": float((c <= limit).mean()),
            "knee_bandwidth_ratio": t1["bandwidth_ratio"]["knee"],
            "knee_bandwidth_ratio_between_peaks": t1["bandwidth_ratio_between_peaks"]["knee"], "table1": t1}


def uhlrich(samples: int, out_dir: Path) -> dict:
    """The shipped configuration unconstrained and EMG-constrained with the fitted scales (one
    folder), and EMG-constrained with ``emg.scale = "none"`` (the numbers before scaling; folder
    ``<out>-unscaled``), all on the same seed's weight vectors."""
    import numpy as np

    import mcmc_coord as mc
    from mcmc_coord.analysis.bands import load_bands

    config = ROOT / "configs" / "uhlrich2022_sub1.toml"
    unscaled_dir = out_dir.with_name(out_dir.name + "-unscaled")
    timing = {}
    for label, folder, over in (("unconstrained", out_dir, {"run.condition": "unconstrained"}),
                                ("emg_constrained", out_dir, {"run.condition": "emg_constrained"}),
                                ("emg_constrained_unscaled", unscaled_dir,
                                 {"run.condition": "emg_constrained", "emg.scale": "none"})):
        t0 = time.perf_counter()
        mc.run(config, folder, executor="inline", cache=_cache(), log=print, overrides={"run.samples": samples, **over})
        timing[label] = round(time.perf_counter() - t0, 1)
    trial_name = "walking_baseline1"
    u = _leg_max(out_dir, trial_name, "unconstrained")
    limit = max(2.0, 1.1 * float(u.max()))  # feasibility's "auto" threshold
    from mcmc_coord.store import RunLayout

    scales = json.loads(RunLayout(out_dir).emg_scales(trial_name).read_text())
    bu = load_bands(out_dir, trial_name, "unconstrained")
    fitted = _condition_numbers(bu, load_bands(out_dir, trial_name, "emg_constrained"),
                                u, _leg_max(out_dir, trial_name, "emg_constrained"), limit)
    before = _condition_numbers(bu, load_bands(unscaled_dir, trial_name, "emg_constrained"),
                                u, _leg_max(unscaled_dir, trial_name, "emg_constrained"), limit)
    feas = json.loads((out_dir / "diagnostics" / f"{trial_name}-emg_constrained-feasibility.json").read_text())
    return {
        "config": "configs/uhlrich2022_sub1.toml", "samples": samples, "seconds": timing, "out": str(out_dir),
        "out_unscaled": str(unscaled_dir),
        "scales": {k: scales[k] for k in ("scales", "bounds", "at_bound", "calibration_windows", "held_out", "calibration",
                                           "frames", "unmapped_weight", "reference_leg_reserve_nm")},
        "leg_reserve_max_nm": {
            "unconstrained": {"max": float(u.max()), "median": float(np.median(u)), "p95": float(np.percentile(u, 95))},
            "emg_constrained": fitted["leg_reserve_max_nm"],
            "emg_constrained_unscaled": before["leg_reserve_max_nm"]},
        "limit_nm": limit, "share_within_limit": fitted["share_within_limit"], "run_feasibility": feas,
        "knee_bandwidth_ratio": fitted["knee_bandwidth_ratio"],
        "knee_bandwidth_ratio_between_peaks": fitted["knee_bandwidth_ratio_between_peaks"],
        "table1": fitted["table1"],
        # the same weight vectors EMG-constrained with emg.scale = "none": the numbers before scaling
        "before_unscaled": before,
        "done_when": {"95pct_within_limit": fitted["share_within_limit"] >= 0.95,
                      "knee_band_narrows": fitted["knee_bandwidth_ratio"] < 1.0},
    }


def pushoff() -> dict:
    """Why the unscaled band needs ~31 N.m of left-ankle reserve: the ankle moment of each
    plantarflexor at push-off (11.48 s) in the reference solution (all weights 1), unconstrained,
    EMG-constrained unscaled and with the fitted scales (from this file's ``uhlrich`` part)."""
    import numpy as np

    import mcmc_coord as mc
    from mcmc_coord.workflows.inputs import solver_conditions
    from mcmc_coord.solve import simulate

    config = ROOT / "configs" / "uhlrich2022_sub1.toml"
    trial = mc.prepare(mc.load_config(config), cache=_cache())
    fitted = json.loads(RESULTS.read_text())["uhlrich"]["scales"]["scales"]
    ankle = trial.coordinates.index("ankle_angle_l")
    f = int(np.argmin(np.abs(trial.time - 11.48)))
    triceps = ("soleus_l", "gasmed_l", "gaslat_l")
    out = {}
    for label, over in (("unconstrained", {"run.condition": "unconstrained"}),
                        ("emg_unscaled", {"run.condition": "emg_constrained", "emg.scale": "none"}),
                        ("emg_fitted", {"run.condition": "emg_constrained", "emg.scale": fitted})):
        cfg = mc.load_config(config, overrides=over)
        sol = simulate(trial, solver_conditions(cfg, trial, log=lambda m: None).problem(np.ones((1, trial.n_muscles)))).solution
        moment = sol.forces[0, f] * trial.moment_arms[f][:, ankle]
        row = {"time_s": float(trial.time[f]), "ankle_id_nm": float(trial.id_moments[f, ankle]),
               "ankle_reserve_nm": float(sol.reserve_actuation[0, f, ankle]),
               "triceps_surae_nm": float(sum(moment[trial.muscles.index(m)] for m in triceps))}
        row["other_muscles_nm"] = float(moment.sum() - row["triceps_surae_nm"])
        for m in (*triceps, "perlong_l", "perbrev_l", "tibpost_l", "fdl_l", "fhl_l"):
            i = trial.muscles.index(m)
            row[m] = {"activation": float(sol.activations[0, f, i]), "ankle_moment_nm": float(moment[i])}
        out[label] = row
    return out


def _write(key: str, value: dict) -> None:
    data = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    data[key] = value
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=1, default=float) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part", choices=("moco", "uhlrich", "pushoff", "all"))
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "emg_feasibility")
    a = p.parse_args(argv)
    if a.part in ("moco", "all"):
        r = moco()
        _write("moco", r)
        print(json.dumps({k: r[k] for k in ("unscaled", "fitted", "unconstrained", "done_when")}, indent=1))
    if a.part in ("uhlrich", "all"):
        r = uhlrich(a.samples, a.out)
        _write("uhlrich", r)
        print(json.dumps({k: r[k] for k in ("leg_reserve_max_nm", "limit_nm", "share_within_limit",
                                             "knee_bandwidth_ratio", "done_when")}, indent=1))
        print(json.dumps({"fitted": r["table1"]["rad_knee_pct"], "before_unscaled": r["before_unscaled"]["table1"]["rad_knee_pct"],
                          "before_knee_bandwidth_ratio": r["before_unscaled"]["knee_bandwidth_ratio"]}, indent=1))
    if a.part in ("pushoff", "all"):
        r = pushoff()
        _write("pushoff", r)
        print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
