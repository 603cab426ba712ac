"""The cohort replay against its own yardstick: `python bench/cohort.py` -> bench/results/cohort.json.

Both in one run, so the ratio compares like with like on a machine whose load changes:

- ``solver``: a child's replayed weight set (the published 10,000 rows, 10,001 samples with the
  all-ones sample 0) solved on a pool of one worker process per core in chunks of 500: the solve
  and the contact forces a chunk computes, under the run's solver conditions, without Parquet,
  cluster, diagnostics or report. ``--solver-children all`` (default) measures every member and
  sums them (10 x the mean child); a member name measures that child before and after the cohort
  and multiplies the mean of the two by the member count, "10 x one child's solver time" as
  issue 24 words it.
- ``cohort``: ``mcmc-coord cohort configs/cohorts/kainz_td_vs_pa.toml --run-missing`` end to end
  (CLI start, one local cluster, every member's run with its diagnostics, the tables, the page),
  the runs in a temporary folder, the prepared trials from ``--cache`` (warm it first with
  ``mcmc-coord prepare``: a cold prepare is OpenSim work of 35-90 s per child, not measured here).
- ``ratio``: cohort wall / the summed solver time (issue 24's target: at most 2). Beside it the
  cohort wall against its own chunks' seconds per worker (solve, contact forces and Parquet as
  the workers timed them), a ratio taken under the cohort's own load.

The lead's timing command is the one under ``cohort.command`` in the JSON.
"""
from __future__ import annotations

import os

USER_ENV = dict(os.environ)  # the cohort command is timed in the environment users start it in
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread per worker process; set before numpy loads

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
COHORT = ROOT / "configs" / "cohorts" / "kainz_td_vs_pa.toml"
sys.path.insert(0, str(ROOT))

def child_solver(name: str, samples: int | None, workers: int, chunk: int, cache: Path | None) -> dict:
    """One child's replay solved on a process pool (the module docstring's ``solver``)."""
    from bench.run import run_solver

    r = run_solver(ROOT / "configs" / f"{name}.toml", samples, workers, chunk, cache)
    return {"child": name, "samples": r["samples"], "frames": r["frames"], "wall_s": r["wall_s"],
            "all_converged": r["all_converged"]}


def timed_cohort(runs: Path, samples: int | None, workers: int, cache: Path | None,
                 env: dict | None = None) -> tuple[float, list[str]]:
    """Wall time of the cohort command, its runs into ``runs`` (a copy of the cohort file pointing
    there), in ``env`` (default: the environment this script was started in, not its own BLAS
    settings)."""
    text = COHORT.read_text().replace('runs = "runs"', f'runs = "{runs}"')
    assert f'runs = "{runs}"' in text, "the cohort file's runs line changed"
    cohort = runs.parent / COHORT.name
    cohort.write_text(text)
    cmd = [sys.executable, "-m", "mcmc_coord.cli", "cohort", str(cohort), "--run-missing", "--workers", str(workers),
           "--configs", str(ROOT / "configs"), "--out", str(runs.parent / "report")]
    cmd += ["--samples", str(samples)] if samples else []
    cmd += ["--cache", str(cache)] if cache else []
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=USER_ENV if env is None else env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return round(wall, 2), cmd


def chunk_seconds(runs: Path) -> float:
    """The members' chunk seconds as their workers timed them (solve, contact forces, Parquet),
    summed: the solver's share of the cohort measured under the cohort's own load."""
    return sum(rec["seconds"] for m in runs.glob("*/manifest.json") for rec in json.loads(m.read_text())["chunks"].values())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, help="samples per child (default: the configurations', 10,001)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chunk", type=int, default=500, help="the solver pool's chunk (the configurations' chunk_size)")
    p.add_argument("--cache", type=Path, help="prepare cache (default: $MCMC_COORD_CACHE, else ./cache)")
    p.add_argument("--solver-children", default="all",
                   help="'all': every member's solver time, summed; a member (e.g. kainz2024_TD01): its time x 10")
    p.add_argument("--out", default=str(RESULTS / "cohort.json"))
    args = p.parse_args(argv)

    from bench.run import machine
    from mcmc_coord.analysis.cohorts import load_cohort

    members = [m for ms in load_cohort(COHORT).groups.values() for m in ms]
    measured = members if args.solver_children == "all" else [args.solver_children]
    t_all = time.perf_counter()
    solver = [child_solver(m, args.samples, args.workers, args.chunk, args.cache) for m in measured]
    with tempfile.TemporaryDirectory(prefix="mcmc_coord_bench_cohort_") as tmp:
        wall, cmd = timed_cohort(Path(tmp) / "runs", args.samples, args.workers, args.cache)
        in_chunks = chunk_seconds(Path(tmp) / "runs")
    if len(measured) == 1:  # once more after the cohort (the load changes): the mean of the two
        solver.append(child_solver(measured[0], args.samples, args.workers, args.chunk, args.cache))
    ten = sum(s["wall_s"] for s in solver) / len(solver) * len(members)
    result = {
        "benchmark": "cohort", "cohort_file": "configs/cohorts/kainz_td_vs_pa.toml", "members": len(members),
        "note": "one run on a shared machine: absolute times are noisy, the ratio is taken within this run",
        "solver": {"measured": solver, "members_solver_s": round(ten, 2),
                   "how": "sum over the members" if len(measured) == len(members)
                   else f"{measured[0]} (mean of before and after the cohort) x {len(members)}"},
        "cohort": {"command": " ".join(Path(c).name if c == sys.executable else c for c in cmd), "wall_s": wall,
                   "chunk_s_per_worker": round(in_chunks / args.workers, 2),
                   "ratio_to_chunk_s_per_worker": round(wall / (in_chunks / args.workers), 3)},
        "ratio_to_members_solver": round(wall / ten, 3), "target": 2.0,
        "wall_s_total": round(time.perf_counter() - t_all, 1), "load_average": os.getloadavg(), "machine": machine(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
