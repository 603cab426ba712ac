"""Benchmarks behind the README's speed and memory figures: `make bench` (writes bench/results/*.json).

solver: 10,000 weight vectors x the whole Uhlrich window, compliant tendons, contact forces
included, on a pool of worker processes (one per core), unconstrained and EMG-constrained in
turn, and unconstrained by the numpy reference kernel when the compiled one is in use
(``--repeats`` times, best wall time of each kept, every time recorded); beside it osqp
(through qpsolvers) on a subset of the same weights, in the same run, with the agreement of the two.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread per worker process; set before numpy loads

import argparse
import json
import platform
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

_WORKER: dict = {}  # what a pool worker solves with: its trial and the problem it builds from the weights


def _load_worker(folder: str, conditions=None, bounds=None, kernel: str | None = None) -> None:
    """Pool initialiser: load the trial; solve under the run's ``conditions`` (``run_solver``) or
    with plain ``bounds`` (``bench_solver``), with ``kernel`` when given."""
    from mcmc_coord.trial import PreparedTrial

    if kernel is not None:  # the solver's kernel in this worker (mcmc_coord.solve.kernels)
        os.environ["MCMC_COORD_KERNEL"] = kernel
    _WORKER.update(trial=PreparedTrial.load(folder), conditions=conditions, bounds=bounds)


def _solve(weights: np.ndarray) -> dict:
    """One chunk in a worker: the solve and its contact forces, with the solver's own checks."""
    from mcmc_coord.solve import SOProblem, simulate

    conditions = _WORKER["conditions"]
    problem = SOProblem(weights, bounds=_WORKER["bounds"]) if conditions is None else conditions.problem(weights)
    t0 = time.perf_counter()
    sim = simulate(_WORKER["trial"], problem)
    sol = sim.solution
    return {"seconds": time.perf_counter() - t0, "max_residual": float(sol.moment_residual.max()),
            "converged": bool(sol.converged.all()), "fallbacks": sol.info["qp_fallbacks"],
            "max_knee_bw": float(sim.loads.in_body_weights().max()), "iterations_mean": float(sol.iterations.mean())}


def run_solver(config: Path, samples: int | None, workers: int, chunk: int, cache: Path | None = None) -> dict:
    """The solver alone, the yardstick a run is compared with: ``config``'s own sampler and solver
    conditions (the weights its run draws, reserves and bounds as the run solves them), the solve
    and the contact forces of every chunk on a pool of ``workers`` processes, without Parquet,
    cluster, diagnostics or report. The pool is started, the trial loaded and the kernel compiled
    before the clock starts: those are the run's overhead, not the solver's."""
    from mcmc_coord.config import load_config
    from mcmc_coord.samplers import expand_weights
    from mcmc_coord.solve.kernels import warm_up
    from mcmc_coord.workflows.inputs import solver_conditions
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.workflows.run import make_sampler

    cfg = load_config(config)
    samples = samples or cfg.run.samples
    trial, folder = prepare(cfg, cache=cache)
    kernel = warm_up()  # numba compiles (or loads its cache) here, not in both workers at once
    sampler, sampled = make_sampler(cfg, trial)
    weights = expand_weights(trial.muscles, sampled, sampler.sample(samples).weights)
    conditions = solver_conditions(cfg, trial, log=lambda msg: None)
    chunks = [weights[i:i + chunk] for i in range(0, samples, chunk)]
    with ProcessPoolExecutor(workers, initializer=_load_worker, initargs=(str(folder), conditions)) as pool:
        list(pool.map(_solve, [chunks[-1][:1]] * workers))  # every worker started and loaded: not timed
        t0 = time.perf_counter()
        parts = list(pool.map(_solve, chunks))
        wall = time.perf_counter() - t0
    return {"config": str(Path(config).resolve().relative_to(ROOT)), "samples": samples, "frames": trial.n_frames,
            "workers": workers, "chunk_size": chunk, "wall_s": round(wall, 2), "kernel": kernel,
            "newton_iterations_mean": float(np.average([p["iterations_mean"] for p in parts], weights=[len(c) for c in chunks])),
            "all_converged": all(p["converged"] for p in parts), "trial": trial}


def machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}


def bench_solver(samples: int, osqp_samples: int, workers: int, chunk: int, repeats: int = 3) -> dict:
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
    from mcmc_coord.solve import SOProblem, solve

    cfg = load_config(ROOT / "configs" / "uhlrich2022_sub1.toml")
    trial, folder = prepare(cfg)
    sampled = leg_muscles(trial.muscles, trial.leg)
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=0).draw(samples))
    chunks = [weights[i:i + chunk] for i in range(0, samples, chunk)]

    from mcmc_coord.workflows.inputs import condition_bounds

    bounds = condition_bounds(cfg.with_run(condition="emg_constrained"), trial, log=lambda m: None)
    from mcmc_coord.solve.kernels import default_kernel

    kernel = default_kernel()
    runs = [("unconstrained", None, kernel), ("emg_constrained", bounds, kernel)]
    if kernel != "numpy":  # the reference implementation beside the compiled kernel, in the same run
        runs.append(("numpy_kernel", None, "numpy"))
    walls: dict[str, list[float]] = {name: [] for name, _, _ in runs}
    results: dict[str, list[dict]] = {}
    # the conditions alternate, and each keeps its best wall time: on a shared machine a single
    # sequential pair measured the neighbours as much as the solver
    for _ in range(repeats):
        for condition, bd, kern in runs:
            t0 = time.perf_counter()
            with ProcessPoolExecutor(workers, initializer=_load_worker, initargs=(str(folder), None, bd, kern)) as pool:
                results[condition] = list(pool.map(_solve, chunks))
            walls[condition].append(round(time.perf_counter() - t0, 2))
    parts, emg_parts = results["unconstrained"], results["emg_constrained"]
    wall, wall_emg = min(walls["unconstrained"]), min(walls["emg_constrained"])

    t1 = time.perf_counter()
    subset = weights[:osqp_samples]
    qp = solve(trial, SOProblem(subset, backend="qp", qp_solver="osqp"))
    osqp_s = (time.perf_counter() - t1) / osqp_samples
    fast = solve(trial, SOProblem(subset))
    os.environ["MCMC_COORD_KERNEL"] = "numpy"  # the same subset by the reference implementation
    reference = solve(trial, SOProblem(subset))
    os.environ["MCMC_COORD_KERNEL"] = kernel
    rss_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rss_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {
        "benchmark": "solver", "trial": trial.name, "tendon_mode": trial.tendon, "samples": samples,
        "frames": trial.n_frames, "muscles": trial.n_muscles, "reserves": len(trial.coordinates),
        "joints": len(trial.joints), "workers": workers, "chunk_size": chunk,
        "repeats": repeats, "wall_s": round(wall, 2), "wall_s_all": walls["unconstrained"],
        "s_per_sample_per_core": round(wall * workers / samples, 5),
        "osqp_samples": osqp_samples, "osqp_s_per_sample": round(osqp_s, 4),
        "speedup_vs_osqp": round(osqp_s * samples / wall, 1),
        "speedup_vs_osqp_per_core": round(osqp_s * samples / (wall * workers), 1),
        "max_activation_diff_vs_osqp": float(np.abs(fast.activations - qp.activations).max()),
        "max_moment_residual": max(p["max_residual"] for p in parts),
        "all_converged": all(p["converged"] for p in parts), "qp_fallbacks": sum(p["fallbacks"] for p in parts),
        "kernel": kernel,
        "kernel_vs_numpy": None if kernel == "numpy" else {
            "numpy_wall_s": min(walls["numpy_kernel"]), "numpy_wall_s_all": walls["numpy_kernel"],
            "speedup": round(min(walls["numpy_kernel"]) / wall, 2),
            "max_activation_diff": float(np.abs(fast.activations - reference.activations).max()),
            "max_force_diff_n": float(np.abs(fast.forces - reference.forces).max())},
        "newton_iterations_mean": round(float(np.mean([p["iterations_mean"] for p in parts])), 2),
        "peak_rss_mib": round(rss_self + rss_children * workers, 1),
        "peak_rss_parent_mib": round(rss_self, 1), "peak_rss_worker_mib": round(rss_children, 1),
        "published_solver_hours_same_work": round(0.68 * trial.n_frames * samples / 3600, 1),
        "emg_constrained": {"wall_s": round(wall_emg, 2), "wall_s_all": walls["emg_constrained"],
                            "ratio_to_unconstrained": round(wall_emg / wall, 2),
                            "newton_iterations_mean": round(float(np.mean([p["iterations_mean"] for p in emg_parts])), 2),
                            "all_converged": all(p["converged"] for p in emg_parts),
                            "qp_fallbacks": sum(p["fallbacks"] for p in emg_parts),
                            "max_moment_residual": max(p["max_residual"] for p in emg_parts)},
        "machine": machine(),
    }


def bench_validation() -> dict:
    """Agreement figures quoted in the README: vs reference_so/, vs OpenSim's JointReaction."""
    from mcmc_coord.config import load_config
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.datasets import dataset_dir
    from mcmc_coord.formats import read_storage
    from mcmc_coord.workflows.prepare import prepare, prepare_spec, trial_files
    from mcmc_coord.opensim_io.reference_tools import TrialModel
    from mcmc_coord.solve import SOProblem, moment_residual, solve

    cfg = load_config(ROOT / "configs" / "uhlrich2022_sub1_reference.toml")
    trial, _ = prepare(cfg)
    sol = solve(trial, SOProblem(np.ones((1, trial.n_muscles)), report="reference"))
    base = dataset_dir("uhlrich2022_sub1") / "reference_so"
    ref_f = read_storage(base / "results_forces.sto")
    ref_a = read_storage(base / "results_states.sto").columns([f"/forceset/{m}/activation" for m in trial.muscles])
    ref_j = read_storage(base / "results_JointReaction_JointRxn_ReactionLoads.sto")
    F = ref_f.columns(trial.muscles)
    top = np.argsort(-F.max(axis=0))[:20]
    r = [float(np.corrcoef(F[:, m], sol.reported_forces[0][:, m])[0, 1]) for m in top]
    rmse = [float(np.sqrt(np.mean((F[:, m] - sol.reported_forces[0][:, m]) ** 2)) / trial.max_isometric_force[m]) for m in top]
    bodies = {"hip": "femur", "walker_knee": "tibia", "patellofemoral": "patella", "ankle": "talus"}
    jcf = {}
    for report in ("reference", "consistent"):
        loads = joint_loads(trial, sol.actuator_forces(report))
        for j, joint in enumerate(trial.joints):
            b, side = joint.rsplit("_", 1)
            cols = [f"{joint}_on_{bodies[b]}_{side}_in_{bodies[b]}_{side}_f{a}" for a in "xyz"]
            ref_res = np.linalg.norm(ref_j.columns(cols), axis=1)
            jcf.setdefault(report, {})[joint] = round(float(np.abs(ref_res - loads.resultant[0, :, j]).max()
                                                            / trial.body_weight_n * 100), 3)
    ref_u = np.concatenate([F, ref_f.columns([f"{c}_reserve" for c in trial.coordinates])], axis=1)
    # OpenSim's JointReaction analysis on three Monte Carlo solutions
    model_cfg = load_config(ROOT / "configs" / "uhlrich2022_sub1.toml")
    model = TrialModel(prepare_spec(model_cfg), trial_files(model_cfg))
    rng = np.random.default_rng(7)
    mc = solve(trial, SOProblem(rng.choice([1.0, 10.0, 100.0], (3, trial.n_muscles))))
    forces = mc.actuator_forces()
    ours = joint_loads(trial, forces)
    worst = 0.0
    for s in range(3):
        table = model.joint_reaction_analysis(forces[s], trial.joints)
        for j, joint in enumerate(trial.joints):
            b, side = joint.rsplit("_", 1)
            cols = [f"{joint}_on_{bodies[b]}_{side}_in_{bodies[b]}_{side}_f{a}" for a in "xyz"]
            worst = max(worst, float(np.abs(table.columns(cols) - ours.forces[s, :, j]).max()))
    return {
        "benchmark": "validation", "trial": trial.name,
        "reference_top20_muscles_min_r": round(min(r), 5), "reference_top20_muscles_max_rmse_pct_fmax": round(100 * max(rmse), 3),
        "reference_max_activation_diff": round(float(np.abs(ref_a - sol.reported_activations[0]).max()), 4),
        "reference_jcf_resultant_max_diff_pct_bw": jcf["reference"],
        "consistent_forces_jcf_vs_reference_max_diff_pct_bw": jcf["consistent"],
        "consistent_forces_moment_residual_nm": float(sol.moment_residual.max()),
        "reference_report_moment_residual_nm": round(float(moment_residual(trial, F[None], ref_u[None, :, trial.n_muscles:]).max()), 3),
        "joint_reaction_analysis_max_diff_pct_bw": worst / trial.body_weight_n * 100,
    }


def _timed_run(samples: int, workers: int, out: Path) -> dict:
    import subprocess

    cmd = [sys.executable, "-m", "mcmc_coord.cli", "run", str(ROOT / "configs" / "uhlrich2022_sub1.toml"),
           "--samples", str(samples), "--workers", str(workers), "--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    from mcmc_coord.store import RunLayout

    manifest = json.loads(RunLayout(out).manifest.read_text())
    size = sum(p.stat().st_size for p in out.rglob("*.parquet"))
    return {"samples": samples, "workers": workers, "wall_s": round(wall, 2), "chunks": len(manifest["chunks"]),
            "samples_per_s": round(samples / wall, 1), "parquet_mib": round(size / 2**20, 1)}


def bench_run() -> dict:
    """`make run` on the default configuration end to end (CLI start, cluster start, Parquet),
    with the prepared trial already cached; and a scaling series in samples and workers."""
    import shutil
    import tempfile

    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.prepare import prepare

    prepare(load_config(ROOT / "configs" / "uhlrich2022_sub1.toml"))
    series = []
    with tempfile.TemporaryDirectory(prefix="mcmc_coord_bench_") as tmp:
        for workers in (1, 2):
            for samples in (1000, 5000, 10000):
                out = Path(tmp) / f"{samples}-{workers}"
                series.append(_timed_run(samples, workers, out))
                shutil.rmtree(out)
    full = next(r for r in series if r["samples"] == 10000 and r["workers"] == 2)
    one = next(r for r in series if r["samples"] == 10000 and r["workers"] == 1)
    two = [r for r in series if r["workers"] == 2]
    x, y = np.array([r["samples"] for r in two], float), np.array([r["wall_s"] for r in two])
    slope, fixed = np.polyfit(x, y, 1)
    r2 = 1 - ((y - (slope * x + fixed)) ** 2).sum() / ((y - y.mean()) ** 2).sum()
    return {"benchmark": "run", "config": "configs/uhlrich2022_sub1.toml", **full,
            "speedup_2_vs_1_workers": round(one["wall_s"] / full["wall_s"], 2),
            "linear_fit_2_workers": {"fixed_s": round(fixed, 2), "s_per_1000_samples": round(1000 * slope, 2),
                                     "r2": round(float(r2), 4)},
            "series": series, "machine": machine()}


def bench_analysis() -> dict:
    """All tables of one 10,000-sample trial: read the Parquet columns, normalise, summarise,
    compare conditions (the run is made first when runs/uhlrich2022_sub1 lacks it)."""
    from mcmc_coord.analysis.bands import load_bands, summarise
    from mcmc_coord.analysis.compare import compare_conditions
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.cohort import run_complete

    run = ROOT / "runs" / "uhlrich2022_sub1"
    cfg = load_config(ROOT / "configs" / "uhlrich2022_sub1.toml")
    for condition in ("unconstrained", "emg_constrained"):
        if not run_complete(run, cfg.with_run(condition=condition)):
            import subprocess

            subprocess.run([sys.executable, "-m", "mcmc_coord.cli", "run", str(ROOT / "configs" / "uhlrich2022_sub1.toml"),
                            "--condition", condition, "--out", str(run)], check=True, capture_output=True)
    t0 = time.perf_counter()
    unc = load_bands(run, condition="unconstrained")
    t_load = time.perf_counter() - t0
    summary = summarise(unc)
    t_one = time.perf_counter() - t0
    emg = load_bands(run, condition="emg_constrained")
    summarise(emg)
    compare_conditions(unc, emg)
    wall = time.perf_counter() - t0
    return {"benchmark": "analysis", "samples": int(unc.samples.size), "points": 101, "joints": 3,
            "wall_s": round(wall, 3), "one_condition_all_tables_s": round(t_one, 3), "read_s": round(t_load, 3),
            "two_conditions_and_comparison_s": round(wall, 3), "knee_stance_bandwidth_bw": summary["table3_stance"]["knee"],
            "machine": machine()}


def bench_withheld() -> dict:
    """The withheld-effect confusion matrix across models: generation and diagnosis live in
    bench/withheld.py (``python bench/withheld.py --help``); this runs it with its defaults."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_withheld", ROOT / "bench" / "withheld.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main([])
    return json.loads((RESULTS / "withheld.json").read_text())


def bench_diagnose() -> dict:
    """diagnose on one trial (GC5 ss1, in-vivo knee force) with the full effect library."""
    from mcmc_coord.datasets import CONFIG_DIR
    from mcmc_coord.workflows.diagnose import find_configs, run_diagnosis

    cfgs = find_configs("bicer2022_gc5", "GC5_ss1", CONFIG_DIR)
    run_diagnosis(cfgs, "eTibia_data.mat", mc_samples=10, log=lambda m: None)  # prepare the trial (and rigid variant)
    t0 = time.perf_counter()
    res = run_diagnosis(cfgs, "eTibia_data.mat", mc_samples=200, log=lambda m: None)
    wall = time.perf_counter() - t0
    return {"benchmark": "diagnose", "trial": "GC5_ss1", "effects": len(res["effects"]), "mc_samples": 200,
            "wall_s": round(wall, 1), "target_s": 300, "verdict": res["verdict"], "verdict_params": res["verdict_params"],
            "gap_before_bw": res["gap_before_per_trial"][0], "machine": machine()}


def invivo_summary(res: dict, wall_s: float | None = None) -> dict:
    """The five-trial GC5 diagnosis as users read it: verdict, and per held-out trial the knee RMSE
    (BW, over stance) of the plain model, the best physical effect and the best objective change:
    ``before_bw``/``after_bw`` of the total force (the target's), and ``compartments`` the total,
    medial and lateral RMSE with the first peak's magnitude error (% of the measured peak)."""
    import numpy as np

    def kinds(row, label):
        return {kind: {"rmse_bw": round(m["rmse_bw"], 3),
                       "peak1_error_pct": round(m["peaks"][0]["magnitude_error_pct"], 1)}
                for kind, m in row[label].items()}

    def per_trial(rows):
        return {r["trial"]: {"effect": r["effect"], "params": [round(float(p), 4) for p in r["params"]],
                             "before_bw": round(r["before"]["knee"]["rmse_bw"], 3),
                             "after_bw": round(r["after"]["knee"]["rmse_bw"], 3),
                             "compartments": {"before": kinds(r, "before"), "after": kinds(r, "after")}} for r in rows}

    out = {"benchmark": "invivo", "data": "bicer2022_gc5 eTibia_data.mat (in-vivo knee force: total, medial and "
           "lateral, fitted together), 5 trials, leave-one-trial-out, 200 Monte Carlo samples, default preset",
           "target_held_out_rmse_bw": 0.25,
           "verdict": res["verdict"], "verdict_effects": res["verdict_effects"], "identifiable": res["identifiable"],
           "verdict_params": res["verdict_params"], "wall_s": wall_s}
    for key in ("held_out_best_physical", "held_out_best_objective"):
        rows = per_trial(res[key])
        after = [r["after_bw"] for r in rows.values()]
        out[key] = {"per_trial": rows, "mean_after_bw": round(float(np.mean(after)), 3),
                    "max_after_bw": max(after), "meets_target": bool(max(after) <= 0.25)}
    return out


def bench_invivo() -> dict:
    """``diagnose`` on the five GC5 trials against the in-vivo knee force (leave-one-trial-out)."""
    from mcmc_coord.datasets import CONFIG_DIR
    from mcmc_coord.workflows.diagnose import find_configs, run_diagnosis

    cfgs = find_configs("bicer2022_gc5", "all", CONFIG_DIR)
    t0 = time.perf_counter()
    res = run_diagnosis(cfgs, "eTibia_data.mat", mc_samples=200, log=lambda m: None)
    return {**invivo_summary(res, round(time.perf_counter() - t0, 1)), "machine": machine(),
            "note": f"python bench/run.py invivo (run_diagnosis on the five trials), {time.strftime('%Y-%m-%d')}"}


BENCHMARKS = {"solver": None, "validation": bench_validation, "run": bench_run, "analysis": bench_analysis,
              "withheld": bench_withheld, "diagnose": bench_diagnose, "invivo": bench_invivo}
#: what ``make bench`` runs; the long OpenSim-driven ones (withheld: hours on six models, invivo:
#: about 11 min) run when named
DEFAULT = ("solver", "validation", "run", "analysis", "diagnose")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("which", nargs="*", help=f"benchmarks to run (default: {', '.join(DEFAULT)}; also: "
                   f"{', '.join(b for b in BENCHMARKS if b not in DEFAULT)})")
    p.add_argument("--samples", type=int, default=10_000)
    p.add_argument("--osqp-samples", type=int, default=40)
    p.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    p.add_argument("--chunk", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3, help="solver: runs per condition (best kept)")
    args = p.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    unknown = sorted(set(args.which) - set(BENCHMARKS))
    if unknown:
        p.error(f"unknown benchmark(s): {', '.join(unknown)}")
    for which in args.which or list(DEFAULT):
        if which == "solver":
            result = bench_solver(args.samples, args.osqp_samples, args.workers, args.chunk, args.repeats)
        else:
            result = BENCHMARKS[which]()
        path = RESULTS / f"{which}.json"
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(json.dumps(result, indent=1))
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
