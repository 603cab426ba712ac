"""Small-batch solver cost: `python bench/small_batches.py` (prints JSON; nothing written).

A tempered run solves 10-20 weight vectors at a time (one piece of a step), where numpy's per-call
overhead, not arithmetic, sets the time. For batches of 10, 20, 40 and 80 iid weight vectors on
the Uhlrich window (one process, one BLAS thread) this times ``simulate`` with the Newton fast path
(numpy), ``newton.solve_block_reference`` and the compiled kernel (numba, when installed) in turn
(``--repeats`` interleaved rounds, the mean kept), checks that the two numpy paths give the same
activations bit for bit (and reports the kernel's largest difference), and fits time = fixed + per_sample x S:
``fixed`` is the per-call overhead a small batch pays in full.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sizes", type=int, nargs="*", default=[10, 20, 40, 80])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)

    from mcmc_coord.conditions import SolverConditions
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.solve import newton, simulate

    cfg = load_config(ROOT / "configs" / "uhlrich2022_sub1.toml")
    trial = prepare(cfg)[0]
    conditions = SolverConditions(cfg.run.report, cfg.reserves.weight)
    from functools import partial

    from mcmc_coord.solve.kernels import _load as compiled_module

    original = newton.solve_block
    fast, reference = partial(original, kernel="numpy"), newton.solve_block_reference
    kernel = partial(original, kernel="numba") if compiled_module() is not None else None

    def timed(kernel, weights):
        newton.solve_block = kernel
        try:
            t0 = time.perf_counter()
            sim = simulate(trial, conditions.problem(weights))
            return sim.solution.activations, time.perf_counter() - t0
        finally:
            newton.solve_block = original

    rows = []
    for size in args.sizes:
        weights = 10.0 ** np.random.default_rng(size).integers(0, 3, (size, trial.n_muscles))
        timed(fast, weights)  # warm-up
        t_fast, t_ref, t_kernel, same, diff = [], [], [], True, 0.0
        if kernel is not None:
            timed(kernel, weights)  # warm-up (loads the compiled code)
        for _ in range(args.repeats):
            a, t = timed(fast, weights)
            b, u = timed(reference, weights)
            t_fast.append(t)
            t_ref.append(u)
            same &= bool(np.array_equal(a, b))
            if kernel is not None:
                c, v = timed(kernel, weights)
                t_kernel.append(v)
                diff = max(diff, float(np.abs(c - a).max()))
        row = {"samples": size, "fast_ms": round(1e3 * float(np.mean(t_fast)), 1),
               "reference_ms": round(1e3 * float(np.mean(t_ref)), 1), "identical": same}
        if kernel is not None:  # the compiled kernel: agrees to round-off, not bit for bit
            row.update(numba_ms=round(1e3 * float(np.mean(t_kernel)), 1), numba_max_activation_diff=diff)
        rows.append(row)
    x = np.array([r["samples"] for r in rows], float)
    fit = {}
    for key in ("fast_ms", "reference_ms") + (("numba_ms",) if kernel is not None else ()):
        slope, fixed = np.polyfit(x, [r[key] for r in rows], 1)
        fit[key] = {"fixed_ms": round(float(fixed), 1), "per_sample_ms": round(float(slope), 2)}
    print(json.dumps({"frames": trial.n_frames, "rows": rows, "linear_fit": fit}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
