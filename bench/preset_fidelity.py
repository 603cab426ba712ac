"""Preset fidelity: the ``opensim-so`` preset's baseline against OpenSim's own tools, every shipped model.

For each trial, OpenSim's StaticOptimization + JointReaction run through the AnalyzeTool
(``reference_tools.run_opensim_so``: the dataset's model with the run's reserves, optimal forces
from the dataset's actuator file where there is one, use_model_force_set, activation exponent 2,
the dataset's ExternalLoads, 6 Hz low-pass, the analysed stance, IPOPT tolerance 1e-8 and 1000
iterations, a coordinates copy whose coupler-dependent columns are in radians). The preset is
solved with its activation floor (``workflows.inputs.condition_bounds``) and its hip / knee / ankle
resultant contact forces of the analysed leg are compared with OpenSim's over the stance frames
both have. Frames where IPOPT reported no solution are OpenSim's failures: they are counted,
the RMSE is given with and without them, and at each the two costs are compared at matched
constraints (OpenSim's sum a^2 + sum control^2 against the preset's, both from the same forces).

    python bench/preset_fidelity.py [--trials uhlrich,GC5_ss1,...] [--cache DIR] [--out FILE] [--original]

``--original`` gives OpenSim the coordinates files unchanged (the old yardstick) for comparison.
OpenSim outputs are cached in ``cache/fidelity/`` (git-ignored): delete it to regenerate.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"
TOLERANCE_BW = 0.05
BODIES = {"hip": "femur", "walker_knee": "tibia", "ankle": "talus"}

#: trial label -> configuration file (the analysed stance is the configuration's window)
TRIALS = {
    "uhlrich": "uhlrich2022_sub1.toml",
    **{f"GC5_{s}": f"bicer2022_gc5_{s}.toml" for s in ("ss1", "ss3", "ss8", "ss9", "ss11")},
    "PA02": "kainz2024_PA02.toml", "TD01": "kainz2024_TD01.toml", "TD05": "kainz2024_TD05.toml",
    "moco": "rajagopal2016_moco.toml",
}


@dataclass
class Comparison:
    """Preset vs OpenSim over the common stance frames of one trial."""

    rmse_bw: dict[str, float]
    rmse_bw_without_failed: dict[str, float]
    frames: int
    failed_frames: list[float]
    cost_at_failed: list[dict]


def preset_loads(cfg, cache: Path):
    """The floored preset's baseline: (trial, (F, 3) resultants in N of hip, knee, ankle, solution)."""
    from mcmc_coord.config import apply_preset
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.workflows.inputs import condition_bounds
    from mcmc_coord.solve import SOProblem, solve

    cfg = apply_preset(cfg, "opensim-so")
    trial, _ = prepare(cfg, cache=cache, log=print)
    sol = solve(trial, SOProblem(np.ones((1, trial.n_muscles)), bounds=condition_bounds(cfg, trial, log=print)))
    loads = joint_loads(trial, sol.actuator_forces())
    idx = [trial.joints.index(f"{k}_{trial.leg}") for k in BODIES]
    return cfg, trial, loads.resultant[0][:, idx], sol


def opensim_resultants(reaction: Path, leg: str) -> tuple[np.ndarray, np.ndarray]:
    from mcmc_coord.formats import read_storage

    rx = read_storage(reaction)
    cols = []
    for joint, body in BODIES.items():
        j, b = f"{joint}_{leg}", f"{body}_{leg}"
        cols.append(np.linalg.norm(rx.columns([f"{j}_on_{b}_in_{b}_f{a}" for a in "xyz"]), axis=1))
    return rx.time, np.stack(cols, axis=1)


def stance_mask(trial) -> np.ndarray:
    from mcmc_coord.curves import stance_window

    on, off = stance_window(trial.time, trial.grf_vertical[:, 0 if trial.leg == "l" else 1])
    return (trial.time >= on - 1e-9) & (trial.time <= off + 1e-9)


def _costs(trial, sol, tool, rows: list[int], times: np.ndarray) -> list[dict]:
    """OpenSim's and the preset's objective at OpenSim's failed frames, both as sum a^2 + sum
    (reserve control)^2 with the same reserve strengths: a failed frame whose OpenSim cost is
    higher than the preset's is a frame OpenSim did not solve, not a different optimum."""
    from mcmc_coord.formats import read_storage

    if not rows:
        return []
    act = read_storage(tool.activation)
    frc = read_storage(tool.force)
    res_cols = [f"{c}_reserve" for c in trial.coordinates]
    out = []
    for f, t in zip(rows, times):
        r = int(np.argmin(np.abs(act.time - t)))
        a = act.columns(list(trial.muscles))[r]
        ctl = frc.columns(res_cols)[r] / trial.reserve_strength
        ours = float(np.sum(sol.activations[0, f] ** 2) + np.sum(sol.reserves[0, f] ** 2))
        out.append({"time": float(t), "opensim_cost": float(np.sum(a ** 2) + np.sum(ctl ** 2)), "preset_cost": ours})
    return out


def compare(trial, ours: np.ndarray, sol, tool) -> Comparison:
    t_os, theirs = opensim_resultants(tool.reaction, trial.leg)
    stance = stance_mask(trial)
    rows, os_rows = [], []
    for f, t in enumerate(trial.time):
        k = int(np.argmin(np.abs(t_os - t)))
        if stance[f] and abs(t_os[k] - t) < 1e-4:
            rows.append(f)
            os_rows.append(k)
    diff = (ours[rows] - theirs[os_rows]) / trial.body_weight_n
    failed = np.array([any(abs(trial.time[f] - x) < 1e-3 for x in tool.failed_times) for f in rows])
    names = [f"{k}_{trial.leg}" for k in BODIES]
    rmse = {n: round(float(np.sqrt(np.mean(diff[:, j] ** 2))), 4) for j, n in enumerate(names)}
    ok = ~failed if (~failed).any() else np.ones_like(failed)
    rmse_ok = {n: round(float(np.sqrt(np.mean(diff[ok, j] ** 2))), 4) for j, n in enumerate(names)}
    bad_rows = [f for f, b in zip(rows, failed) if b]
    return Comparison(rmse, rmse_ok, len(rows), [round(float(trial.time[f]), 4) for f in bad_rows],
                      _costs(trial, sol, tool, bad_rows, trial.time[bad_rows]))


def run_trial(label: str, cache: Path, out_root: Path, clean: bool = True) -> dict:
    from mcmc_coord.config import load_config
    from mcmc_coord.opensim_io.reference_tools import run_opensim_so
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    t0 = time.perf_counter()
    cfg, trial, ours, sol = preset_loads(load_config(CONFIGS / TRIALS[label]), cache)
    t_preset = time.perf_counter() - t0
    folder = out_root / ("original" if not clean else "clean") / label
    tool = run_opensim_so(prepare_spec(cfg), trial_files(cfg), folder, joints=trial.joints, convergence=1e-8, max_iterations=1000, name="fid",
                          clean_coordinates=clean)
    cmp = compare(trial, ours, sol, tool)
    worst = max(cmp.rmse_bw.values())
    return {"trial": label, "config": TRIALS[label], "frames": cmp.frames, "rmse_bw": cmp.rmse_bw,
            "rmse_bw_without_opensim_failures": cmp.rmse_bw_without_failed,
            "opensim_failed_frames": len(cmp.failed_frames), "opensim_failed_times": cmp.failed_frames,
            "cost_at_failed_frames": cmp.cost_at_failed, "worst_rmse_bw": worst, "pass": worst <= TOLERANCE_BW,
            "coordinates_given_to_opensim": "cleaned copy" if clean else "original file",
            "input_warnings": trial.meta.get("warnings", []),
            "seconds": {"opensim": tool.seconds, "preset_prepare_and_solve": round(t_preset, 1)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default=",".join(TRIALS))
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--opensim-out", type=Path, default=ROOT / "cache" / "fidelity")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "preset_fidelity.json")
    ap.add_argument("--original", action="store_true", help="give OpenSim the coordinates files unchanged")
    args = ap.parse_args(argv)
    rows = []
    for label in args.trials.split(","):
        row = run_trial(label, args.cache, args.opensim_out, clean=not args.original)
        print(json.dumps({k: row[k] for k in ("trial", "rmse_bw", "opensim_failed_frames", "seconds")}), flush=True)
        rows.append(row)
    result = {"benchmark": "preset_fidelity", "tolerance_bw": TOLERANCE_BW,
              "opensim_setup": "AnalyzeTool: StaticOptimization (exponent 2, use_model_force_set, muscle physiology, "
                               "IPOPT 1e-8 / 1000 iterations) then JointReaction on its forces; dataset model + reserves "
                               "(dataset actuator file where there is one), dataset ExternalLoads, 6 Hz, analysed window, "
                               "coordinates with coupled columns in radians",
              "preset": "opensim-so with its activation floor (conditions.condition_bounds)",
              "all_pass": all(r["pass"] for r in rows), "trials": rows}
    if args.original:
        args.out = args.out.with_name(args.out.stem + "_original.json")
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}; all pass: {result['all_pass']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
