"""Replica exchange vs iid at equal numbers of solves: `python bench/mcmc.py` -> bench/results/mcmc.json.

On the Uhlrich subject (configs/uhlrich2022_sub1.toml, prepared trial from the cache), for
``knee_impulse_low`` and ``knee_impulse_high``: a replica-exchange run (``run.sampler =
"tempering"``, the run's real chunk machinery: Parquet chunks, manifest, on a local dask cluster of
``--workers`` processes) per budget of 1,000, 5,000 and 10,000 solves, against iid draws (one
10,000-sample run per seed on the same cluster; the first n of them are what an n-sample iid run
solves, the sampler is prefix-consistent). Reported per budget and tempering seed: the most extreme
knee impulse each reached (BW s, over every solved weight vector) and the rung that reached it, the
cold chain's (the rung at inverse temperature 1) rank-normalised R-hat and bulk / tail ESS of the
target statistic, swap and acceptance rates, and the wall time of the run.

Defaults (the README's table): 4 chains x (1 edge rung at beta_max 3 + 4 rungs from 1 to 0.1),
beta 7, 20 muscles per proposal, the surrogate proposal, tempering seeds 0 and 1.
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

BUDGETS = (1000, 5000, 10000)
TARGETS = ("knee_impulse_low", "knee_impulse_high")


def _cache() -> Path:
    return Path(os.environ.get("MCMC_COORD_CACHE", ROOT / "cache"))


def tempering_settings(args) -> dict:
    return {"sampler": "tempering", "chains": args.chains, "rungs": args.rungs, "edge_rungs": args.edge_rungs,
            "beta_max": args.beta_max, "beta": args.beta, "beta_min": args.beta_min, "proposal_size": args.k,
            "pieces": args.workers, "adapt_fraction": args.adapt, "seeds": args.seeds, "proposal": args.proposal,
            "proposal_tilt": args.tilt}


def run_one(cfg, out: Path, executor) -> tuple[dict, float]:
    from mcmc_coord.workflows.run import run_config

    t0 = time.perf_counter()
    summary = run_config(cfg, out, executor, cache=_cache(), log=lambda m: None)
    return summary.diagnostics, time.perf_counter() - t0


def knee_impulse(out: Path, trial: str) -> np.ndarray:
    """Per sample, in sample order (BW s over the window), from the run's Parquet results."""
    from mcmc_coord.analysis.edges import run_statistic

    return run_statistic(out, trial, "unconstrained", "knee_impulse_high")


def extreme_rung(out: Path, trial: str, sample: int) -> int:
    """The rung whose proposal reached the extreme (edge rungs come before the target's)."""
    import pyarrow.parquet as pq

    from mcmc_coord.store import RunLayout

    draws = pq.read_table(RunLayout(out).draws(trial), columns=["sample", "rung"])
    return int(draws["rung"].to_numpy()[np.flatnonzero(draws["sample"].to_numpy() == sample)[0]])


def target_beta(args, target: str) -> float:
    """``--target-beta knee_impulse_low=15``: a target's own beta, else ``--beta``."""
    given = dict(item.split("=", 1) for item in args.target_beta)
    return float(given.get(target, args.beta))


def target_k(args, target: str) -> int:
    """``--target-k knee_impulse_high=10``: a target's own proposal size, else ``--k``."""
    given = dict(item.split("=", 1) for item in args.target_k)
    return int(given.get(target, args.k))


def bench_tempering(base, target: str, budget: int, seed: int, executor, tmp: Path, args) -> dict:
    own = {"beta": target_beta(args, target), "proposal_size": target_k(args, target), "seed": seed}
    settings = {k: v for k, v in tempering_settings(args).items() if k != "seeds"}
    cfg = base.with_run(**{**settings, **own}, target=target, samples=budget)
    out = tmp / f"{target}-{budget}-{seed}"
    diag, wall = run_one(cfg, out, executor)
    t = diag["tempering"]
    values = knee_impulse(out, diag["trial"])
    cold = t["cold_chain"]["target"]
    best = int(np.argmin(values) if target.endswith("low") else np.argmax(values))
    return {"budget": budget, "seed": seed, "beta": cfg.run.beta, "proposal_size": cfg.run.proposal_size, "wall_s": round(wall, 1), "steps": t["steps"], "adapt_steps": t["adapt_steps"],
            "extreme": float(values[best]), "extreme_rung": extreme_rung(out, diag["trial"], best),
            "target_rung": t["target_rung"],
            "rhat": cold["rhat"], "ess_bulk": cold["ess_bulk"], "ess_tail": cold["ess_tail"],
            "cold_draws": cold["draws"], "swap_rate": [round(r, 3) for r in t["swap_rate"]],
            "acceptance_per_rung": [round(a, 3) for a in t["acceptance_per_rung"]],
            "ladder_beta": [round(b, 4) for b in t["ladder_beta"]], "warnings": diag["warnings"]}


def bench_iid(base, executor, tmp: Path, seeds: int) -> tuple[list[np.ndarray], list[float]]:
    runs, walls = [], []
    for seed in range(seeds):
        cfg = base.with_run(sampler="iid", samples=max(BUDGETS), seed=seed)
        out = tmp / f"iid-{seed}"
        diag, wall = run_one(cfg, out, executor)
        runs.append(knee_impulse(out, diag["trial"]))
        walls.append(round(wall, 1))
    return runs, walls


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chains", type=int, default=4)
    p.add_argument("--rungs", type=int, default=4)
    p.add_argument("--beta", type=float, default=7.0)
    p.add_argument("--target-beta", nargs="*", default=[], dest="target_beta", metavar="TARGET=BETA",
                   help="a target's own beta (e.g. knee_impulse_low=15)")
    p.add_argument("--target-k", nargs="*", default=[], dest="target_k", metavar="TARGET=K",
                   help="a target's own proposal size (e.g. knee_impulse_high=10)")
    p.add_argument("--beta-min", type=float, default=0.1, dest="beta_min")
    p.add_argument("--edge-rungs", type=int, default=1, dest="edge_rungs")
    p.add_argument("--beta-max", type=float, default=3.0, dest="beta_max")
    p.add_argument("--tilt", type=float, default=1.0)
    p.add_argument("--k", type=int, default=20)
    p.add_argument("--adapt", type=float, default=0.2)
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1], help="tempering seeds (a row per budget and seed)")
    p.add_argument("--proposal", default="surrogate")
    p.add_argument("--iid-seeds", type=int, default=3, dest="iid_seeds")
    p.add_argument("--targets", nargs="*", default=list(TARGETS))
    p.add_argument("--budgets", nargs="*", type=int, default=list(BUDGETS))
    p.add_argument("--out", default=str(RESULTS / "mcmc.json"))
    args = p.parse_args(argv)

    from bench.run import machine
    from mcmc_coord.config import load_config
    from mcmc_coord.cluster import ClusterSpec, open_executor

    base = load_config(ROOT / "configs" / "uhlrich2022_sub1.toml")
    t_all = time.perf_counter()
    result = {"benchmark": "mcmc", "config": "configs/uhlrich2022_sub1.toml", "statistic": "knee impulse (BW s)",
              "settings": {**tempering_settings(args), "target_beta": {t: target_beta(args, t) for t in args.targets},
                           "target_proposal_size": {t: target_k(args, t) for t in args.targets}},
              "budgets": args.budgets, "targets": {}}
    with tempfile.TemporaryDirectory(prefix="mcmc_coord_bench_mcmc_") as tmp, \
            open_executor(ClusterSpec(workers=args.workers), log=lambda m: None) as executor:
        tmp = Path(tmp)
        iid, iid_walls = bench_iid(base, executor, tmp, args.iid_seeds) if args.iid_seeds else ([], [])
        result["iid"] = {"seeds": args.iid_seeds, "wall_s_10000": iid_walls}
        for target in args.targets:
            low = target.endswith("low")
            rows = []
            for budget, seed in ((b, s) for b in args.budgets for s in args.seeds):
                row = bench_tempering(base, target, budget, seed, executor, tmp, args)
                extremes = [float(v[:budget].min() if low else v[:budget].max()) for v in iid]
                row["iid_extreme_per_seed"] = extremes
                if extremes:
                    row["iid_best"] = min(extremes) if low else max(extremes)
                    row["more_extreme_than_iid"] = bool(row["extreme"] < row["iid_best"] if low
                                                        else row["extreme"] > row["iid_best"])
                row["ess_bulk_per_10000_solves"] = None if row["ess_bulk"] is None else round(row["ess_bulk"] * 10000 / budget, 1)
                rows.append(row)
                print(json.dumps({target: row}), file=sys.stderr, flush=True)
            result["targets"][target] = rows
    result["wall_s_total"] = round(time.perf_counter() - t_all, 1)
    result["machine"] = machine()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
