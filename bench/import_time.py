"""What ``import mcmc_coord`` costs: `python bench/import_time.py` -> bench/results/import.json.

Each repeat is a fresh interpreter (``python -c``) timing the import itself with
``time.perf_counter`` around it, so interpreter start-up is not counted; the JSON keeps every
repeat, their median and minimum, the heavy packages found in ``sys.modules`` afterwards (none of
scipy, pyarrow, osqp, qpsolvers, dask, opensim is the claim; ``tests/test_cli.py`` checks the
same list), and numpy's own import time measured the same way, since the package loads it.
Target: median <= 0.2 s.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
HEAVY = ("scipy", "pyarrow", "osqp", "qpsolvers", "dask", "distributed", "opensim", "pandas", "matplotlib")
CODE = ("import sys, time; t = time.perf_counter(); import {module}; dt = time.perf_counter() - t; "
        "print(dt); print(','.join(m for m in {heavy!r} if m in sys.modules))")


def timed(module: str) -> tuple[float, list[str]]:
    out = subprocess.run([sys.executable, "-c", CODE.format(module=module, heavy=HEAVY)], capture_output=True,
                         text=True, check=True, cwd=ROOT).stdout.split("\n")
    return float(out[0]), [m for m in out[1].split(",") if m]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "import.json"))
    args = p.parse_args(argv)
    from bench.run import machine

    runs = [timed("mcmc_coord") for _ in range(args.repeats)]
    numpy = [timed("numpy")[0] for _ in range(args.repeats)]
    seconds = [round(t, 4) for t, _ in runs]
    result = {"benchmark": "import", "seconds": seconds, "median_s": round(statistics.median(seconds), 4),
              "min_s": min(seconds), "numpy_median_s": round(statistics.median(numpy), 4),
              "heavy_modules_loaded": sorted({m for _, heavy in runs for m in heavy}),
              "target_median_s": 0.2, "machine": machine()}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
