"""Performance against the machine's own yardstick: `python bench/perf.py` -> bench/results/perf.json.

Everything in one run, so that the ratios compare like with like on a machine whose load changes
(the absolute times do not travel; the ratios do, roughly). The solver, iid and tempering are
timed in ``--repeats`` rounds (default 3) of all three, and their medians compared: one run of each
moved by 10-15 % between otherwise quiet runs of this script.

- ``dense_matmul``: numpy float64 matmul of two n x n matrices (n = 2048: BLAS at full speed),
  best of three, with one BLAS thread and with one per core (a separate process each, since the
  thread count is fixed when numpy loads). The second is the machine's dense GFLOP/s.
- ``solver``: the iid run's own 10,000 weight vectors x the Uhlrich window under its solver
  conditions, on a pool of one worker process per core in chunks of 500, the pool started and the
  trial loaded before the clock starts (``bench.run.run_solver``, also ``bench/cohort.py``'s
  yardstick), and its achieved GFLOP/s on the flop estimate below, as a fraction of the dense rate.
- ``iid``: ``mcmc-coord run`` of the default configuration, 10,000 samples, end to end (CLI
  start, local cluster start, solves, Parquet, diagnostics), against the solver alone.
  The commands (iid, tempering, cohort) run in the environment this script was started in, as a
  user starts them, not with the one-BLAS-thread variables its own solver pool is given.
- ``tempering``: the same command with ``--sampler tempering`` and ``bench/mcmc.py``'s settings
  (4 chains x (1 edge + 4) rungs: 20 solves a step, 20 muscles per proposal, beta 7, surrogate
  proposal), 10,000 solves, against iid's wall.
- ``diagnosis``: ``bench/run.py``'s one-trial diagnosis (GC5 ss1 against the in-vivo knee force,
  the full effect library, 200 Monte Carlo samples; the trial prepared beforehand), target 20 s.
- ``invivo``: the five GC5 trials diagnosed leave-one-trial-out (``bench/run.py invivo``),
  target 150 s.
- ``cohort``: the published 10,000-row weight set replayed on the ten Kainz children
  (``mcmc-coord cohort configs/cohorts/kainz_td_vs_pa.toml --run-missing`` on one cluster, the
  children prepared beforehand) end to end, against ten times one child's solver time (PA04,
  before and after the cohort; ``bench/cohort.py`` has the same with every child measured).

Flop estimate of the Newton solver, per (sample, frame), for its coordinate block of n muscles
and m coordinates (here n = 80, m = 18) and k Newton iterations (the solver's own count, averaged
over the run): each iteration builds the m x m Jacobian (2 n m^2: ``weights @ outer``), solves it
(2/3 m^3 + 2 m^2), evaluates the step's muscle terms and the line search (6 n m); each of the k + 1
evaluations of the moments costs 4 n m. Elementwise O(n) work, the line search's sort, the
tendon tables and the contact forces are left out, so the estimate is a lower bound on the dense
work. It is a dense-equivalent count: the compiled (numba) kernel, the default, touches only the
571 structural nonzeros of the 1,440 moment arms and updates the Jacobian incrementally, and so
executes about a tenth of it (docs/performance-notes.md).
"""
from __future__ import annotations

import os

#: the environment the commands are timed in: the one this script was started in, as a user starts
#: ``mcmc-coord`` (the line below is for this script's own solver pool; with it the CLI runs once
#: hid a thread cluster whose compiled kernel's BLAS was not held to one thread: 2x the wall)
USER_ENV = dict(os.environ)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread per worker process; set before numpy loads

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "configs" / "uhlrich2022_sub1.toml"
MATMUL_N = 2048
#: bench/mcmc.py's defaults (the README's replica-exchange table)
TEMPERING = {"run.chains": 4, "run.rungs": 4, "run.edge_rungs": 1, "run.beta_max": 3.0, "run.beta": 7.0,
             "run.beta_min": 0.1, "run.proposal_size": 20, "run.pieces": 2, "run.adapt_fraction": 0.2,
             "run.proposal": "surrogate", "run.proposal_tilt": 1.0}

_MATMUL = """
import time, numpy as np
n = {n}
a, b = np.random.default_rng(0).random((n, n)), np.random.default_rng(1).random((n, n))
a @ b
best = min((lambda t: (a @ b, time.perf_counter() - t)[1])(time.perf_counter()) for _ in range(3))
print(2 * n ** 3 / best / 1e9)
"""


def dense_gflops(threads: int, n: int = MATMUL_N) -> float:
    env = {**os.environ, **{v: str(threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    out = subprocess.run([sys.executable, "-c", _MATMUL.format(n=n)], env=env, capture_output=True, text=True,
                         check=True)
    return round(float(out.stdout.strip()), 2)


FLOPS_KIND = ("dense-equivalent: the numpy reference path's dense work; the numba kernel executes about "
              "2.4e4 flops per (sample, frame), using only the moment arms' structural nonzeros")


def flops_per_sample_frame(iterations: float, n: int, m: int) -> float:
    """The module docstring's estimate for ``iterations`` Newton iterations."""
    return iterations * (2 * n * m * m + 2 * m ** 3 / 3 + 2 * m * m + 6 * n * m) + (iterations + 1) * 4 * n * m


def bench_solver(samples: int, workers: int, chunk: int, config: Path = CONFIG) -> dict:
    """``bench.run.run_solver`` on the iid run's own weights, with its flop estimate."""
    from bench.run import run_solver
    from mcmc_coord.solve.structure import coordinate_blocks

    r = run_solver(config, samples, workers, chunk)
    trial = r.pop("trial")
    block = max(coordinate_blocks(trial.moment_arms), key=lambda b: b.muscles.size)
    n, m = int(block.muscles.size), int(block.coordinates.size)
    iterations = r["newton_iterations_mean"]
    flops = flops_per_sample_frame(iterations, n, m) * samples * trial.n_frames
    return {**r, "newton_iterations_mean": round(iterations, 3), "block_muscles": n, "block_coordinates": m,
            "flops_per_sample_frame": round(flops_per_sample_frame(iterations, n, m)),
            "flops_estimate": float(f"{flops:.4g}"), "flops_estimate_kind": FLOPS_KIND,
            "gflops": round(flops / r["wall_s"] / 1e9, 3)}


def timed_cli(out: Path, samples: int, workers: int, extra: list[str]) -> float:
    cmd = [sys.executable, "-m", "mcmc_coord.cli", "run", str(CONFIG), "--samples", str(samples),
           "--workers", str(workers), "--out", str(out), *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=USER_ENV)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return round(wall, 2)


CHILD = "kainz2024_PA04"  # 76 frames, about the ten children's mean (76.6)


def bench_cohort(tmp: Path, workers: int, chunk: int) -> dict:
    """The ten-child replay end to end (``bench/cohort.py``'s command, a fresh runs folder) against
    10 x one child's solver time (its replayed rows on a process pool; before and after, averaged)."""
    from bench.cohort import COHORT, chunk_seconds, child_solver, timed_cohort
    from mcmc_coord.analysis.cohorts import load_cohort
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.prepare import prepare

    members = [m for names in load_cohort(COHORT).groups.values() for m in names]
    for name in members:  # OpenSim's one-off extraction is not what this measures
        prepare(load_config(ROOT / "configs" / f"{name}.toml"))
    before = child_solver(CHILD, None, workers, chunk, None)
    wall, _ = timed_cohort(tmp / "runs", None, workers, None, env=USER_ENV)
    after = child_solver(CHILD, None, workers, chunk, None)
    child_s = (before["wall_s"] + after["wall_s"]) / 2
    return {"members": len(members), "samples_per_member": before["samples"], "wall_s": wall,
            "chunk_s_per_worker": round(chunk_seconds(tmp / "runs") / workers, 2),
            "child_solver": {"child": CHILD, "frames": before["frames"], "wall_s": round(child_s, 2),
                             "before_and_after_s": [before["wall_s"], after["wall_s"]]},
            "ratio_to_10_children_solver": round(wall / (len(members) * child_s), 2)}


def bench_diagnoses() -> dict:
    from bench.run import bench_diagnose, bench_invivo

    one = bench_diagnose()
    five = bench_invivo()
    return {"one_trial": {k: one[k] for k in ("trial", "effects", "mc_samples", "wall_s", "verdict")},
            "invivo": {"trials": 5, "wall_s": five["wall_s"], "verdict": five["verdict"],
                       "max_held_out_bw": five["held_out_best_physical"]["max_after_bw"]}}


def meets(r: dict) -> dict:
    """Each done-when target: met or not (None when its section was skipped)."""
    t, d, c = r["targets"], r["diagnosis"], r["cohort"]
    return {"tempering": r["tempering"]["ratio_to_iid"] <= t["tempering_ratio_to_iid"],
            "iid": r["iid"]["ratio_to_solver"] <= t["iid_ratio_to_solver"],
            "solver": r["solver"]["fraction_of_dense"] >= t["solver_fraction_of_dense"],
            "diagnosis_one_trial": None if d is None else d["one_trial"]["wall_s"] <= t["diagnosis_one_trial_s"],
            "invivo": None if d is None else d["invivo"]["wall_s"] <= t["invivo_five_trials_s"],
            "cohort": None if c is None else c["ratio_to_10_children_solver"] <= t["cohort_ratio_to_10_children_solver"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--samples", type=int, default=10000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chunk", type=int, default=500)
    p.add_argument("--out", default=str(RESULTS / "perf.json"))
    p.add_argument("--repeats", type=int, default=3,
                   help="rounds of (solver, iid, tempering); their medians are compared (default 3)")
    p.add_argument("--skip", nargs="*", default=[], choices=["diagnosis", "cohort"],
                   help="leave out the long sections (for a quick look; make bench runs all)")
    args = p.parse_args(argv)

    from bench.run import machine

    t_all = time.perf_counter()
    dense = {"n": MATMUL_N, "threads": args.workers, "gflops": dense_gflops(args.workers),
             "gflops_1_thread": dense_gflops(1)}
    tempering_args = ["--sampler", "tempering", "--target", "knee_impulse_low"]
    for key, value in TEMPERING.items():
        tempering_args += ["--set", f"{key}={json.dumps(value)}"]
    solvers, iid_walls, tempering_walls = [], [], []
    with tempfile.TemporaryDirectory(prefix="mcmc_coord_bench_perf_") as tmp:
        # rounds of (solver, iid, tempering), so that a change of the machine's load meets all three;
        # the ratios are of the medians
        for k in range(args.repeats):
            solvers.append(bench_solver(args.samples, args.workers, args.chunk))
            iid_walls.append(timed_cli(Path(tmp) / f"iid{k}", args.samples, args.workers, []))
            tempering_walls.append(timed_cli(Path(tmp) / f"tempering{k}", args.samples, args.workers, tempering_args))
        cohort = None if "cohort" in args.skip else bench_cohort(Path(tmp), args.workers, args.chunk)
    solver = sorted(solvers, key=lambda r: r["wall_s"])[(len(solvers) - 1) // 2]  # median_low, as the walls
    solver["wall_s_rounds"] = [r["wall_s"] for r in solvers]
    iid_wall, tempering_wall = statistics.median_low(iid_walls), statistics.median_low(tempering_walls)
    diagnoses = None if "diagnosis" in args.skip else bench_diagnoses()
    dense["gflops_after"] = dense_gflops(args.workers)  # the load may have changed meanwhile
    result = {
        "benchmark": "perf", "config": "configs/uhlrich2022_sub1.toml",
        "note": "one run on a shared machine: absolute times are noisy, the ratios are taken within this run",
        "dense_matmul": dense,
        "solver": {**solver, "fraction_of_dense": round(solver["gflops"] / dense["gflops"], 4)},
        "iid": {"samples": args.samples, "wall_s": iid_wall, "wall_s_rounds": iid_walls,
                "ratio_to_solver": round(iid_wall / solver["wall_s"], 2)},
        "tempering": {"solves": args.samples, "settings": TEMPERING, "target": "knee_impulse_low",
                      "wall_s": tempering_wall, "wall_s_rounds": tempering_walls,
                      "ratio_to_iid": round(tempering_wall / iid_wall, 2)},
        "diagnosis": diagnoses, "cohort": cohort,
        "targets": {"tempering_ratio_to_iid": 1.5, "iid_ratio_to_solver": 1.3, "solver_fraction_of_dense": 0.25,
                    "diagnosis_one_trial_s": 20, "invivo_five_trials_s": 150, "cohort_ratio_to_10_children_solver": 2.0},
        "wall_s_total": round(time.perf_counter() - t_all, 1), "machine": machine(),
    }
    result["meets"] = meets(result)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
