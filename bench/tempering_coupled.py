"""How a tempered run's blocks become tasks, timed:
`python bench/tempering_coupled.py [--samples 600] [--adapt 1.0] [--workers 2] [--repeats 2]`.

While the ladder adapts every chain takes part in every step, so a block of those steps is one
task (its pieces on threads, one per usable core of its worker; no round trip);
``edge_run.run_tempering(coupled_steps=True, one_task=False)`` ("per_step") instead steps the
chain in the driver and sends each step's groups as parallel tasks (every worker busy, a round
trip per step). After adaptation a block is one task of every chain ("one_task", the default:
``edge_run.ONE_TASK``; its groups of chains side by side on threads, ``edge_run.GroupThreads``) or ``gcd(chains, pieces)`` tasks of groups of chains ("groups"); use
``--adapt 0.2`` (``bench/perf.py``'s) to see that part. Which is faster depends on the machine's load and the scheduler's
latency: this runs both, alternating, on one local cluster (the settings of ``bench/perf.py``'s
tempering run; ``--adapt 1.0``: every step adapts, the case where they differ) and prints the wall
of each run and whether the chains agree (they must: same seed, same values). Nothing is written
to bench/results.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from bench.perf import CONFIG, TEMPERING
    from mcmc_coord import edge_run
    from mcmc_coord.cluster import open_executor
    from mcmc_coord.config import load_config
    from mcmc_coord.store import RunLayout
    from mcmc_coord.workflows.run import run_config

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--samples", type=int, default=600)
    p.add_argument("--adapt", type=float, default=1.0, help="run.adapt_fraction")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--cache", default=os.environ.get("MCMC_COORD_CACHE", str(ROOT / "cache")))
    args = p.parse_args(argv)

    settings = {k.removeprefix("run."): v for k, v in TEMPERING.items()}
    cfg = load_config(CONFIG).with_run(samples=args.samples, adapt_fraction=args.adapt, sampler="tempering",
                                       target="knee_impulse_low", **{k: v for k, v in settings.items()
                                                                      if k != "adapt_fraction"})
    plain = edge_run.run_tempering
    variants = {"per_step": {"coupled_steps": True, "one_task": False},
                "groups": {"coupled_steps": False, "one_task": False},
                "one_task": {"coupled_steps": False, "one_task": True}}
    walls: dict[str, list[float]] = {name: [] for name in variants}
    chains = []
    with open_executor(None, n_workers=args.workers, log=lambda m: None) as executor, \
            tempfile.TemporaryDirectory(prefix="mcmc_coord_bench_coupled_") as tmp:
        for i in range(args.repeats):
            for name, flags in variants.items():
                # run_config imports run_tempering when it runs: this one, with the flags set
                edge_run.run_tempering = lambda *a, _flags=flags, **k: plain(*a, **{**k, **_flags})
                t0 = time.perf_counter()
                run_config(cfg, Path(tmp) / f"{name}{i}", executor, cache=Path(args.cache), log=lambda m: None)
                walls[name].append(round(time.perf_counter() - t0, 2))
                chains.append(Path(tmp) / f"{name}{i}")
                print(name, walls[name][-1], flush=True)
        edge_run.run_tempering = plain
        import pyarrow.parquet as pq

        draws = [pq.read_table(RunLayout(run).draws(cfg.trial.name)) for run in chains]
        same = all(d.equals(draws[0]) for d in draws[1:])
    print(json.dumps({"samples": args.samples, "adapt_fraction": args.adapt, "workers": args.workers,
                      "wall_s": walls, "chains_identical": same, "load_average": os.getloadavg()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
