"""Benchmark of a separate-process cluster: `python bench/cluster.py` (writes bench/results/cluster.json).

The default configuration's whole workload (10,000 weight vectors of the Uhlrich trial, chunks of
500) on a ``dask scheduler`` plus N ``dask worker`` processes (one single-threaded worker each,
loopback only), started as separate processes like on batch nodes; this process is the client
(``run_config`` through ``open_executor(--scheduler ADDRESS)``). N = 1 and N = 2 alternate,
``--repeats`` times each (best kept, every time recorded). Worker start-up is not timed: each
measurement begins once all N workers are registered.

Two times per run: ``wall_s``, all of ``run_config`` (trial from the cache, weights, scatter,
every chunk, diagnostics), and ``chunks_s``, from the progress callback's first call (the trial
is on the workers) to its last (the last chunk written), the part a cluster spreads out.
``ratio`` is chunks_s(N=1) / chunks_s(N=2); the target is >= 1.8 on a quiet machine with at
least two free cores.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # the workers inherit this environment: one thread each

import argparse
import json
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT))

TARGET_RATIO = 1.8
#: as in the batch-job prologue (mcmc_coord/cluster.py): the nanny's malloc settings slow the solver
WORKER_ENV = {"MALLOC_MMAP_THRESHOLD_": str(16 * 2**20)}


class SeparateCluster:
    """A ``dask scheduler`` and ``n`` ``dask worker`` processes on loopback, killed on exit."""

    def __init__(self, n: int, work: Path):
        self.n, self.work, self.procs = n, work, []

    def _start(self, args: list[str]) -> subprocess.Popen:
        env = {**os.environ, **WORKER_ENV}
        proc = subprocess.Popen([sys.executable, "-m", *args], cwd=self.work, env=env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.procs.append(proc)
        return proc

    def __enter__(self) -> str:
        file = self.work / "scheduler.json"
        self._start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(file)])
        address = _read_address(file)
        for k in range(self.n):
            self._start(["distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "1", "--host",
                         "127.0.0.1", "--no-dashboard", "--local-directory", str(self.work / f"worker-{k}")])
        from dask.distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(self.n, timeout=120)
        return address

    def __exit__(self, *exc) -> None:
        for proc in self.procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


def _read_address(file: Path, timeout: float = 60.0) -> str:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            return json.loads(file.read_text())["address"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            time.sleep(0.05)
    raise RuntimeError(f"no scheduler address in {file} after {timeout:.0f} s")


class ChunkClock:
    """A progress callback that remembers when chunks started and stopped finishing."""

    def __init__(self):
        self.first = self.last = None

    def __call__(self, done: int, total: int, units: int) -> None:
        now = time.perf_counter()
        self.first = self.first or now
        self.last = now


def measure(cfg, n: int, cache: Path | None, work: Path) -> dict:
    from mcmc_coord.workflows.run import run_config
    from mcmc_coord.cluster import ClusterSpec, open_executor

    folder = Path(tempfile.mkdtemp(prefix=f"cluster-{n}-", dir=work))
    try:
        with SeparateCluster(n, folder) as address, \
                open_executor(ClusterSpec(scheduler=address, wait_timeout=60), log=lambda msg: None) as executor:
            clock = ChunkClock()
            t0 = time.perf_counter()
            summary = run_config(cfg, folder / "run", executor, cache=cache, log=lambda msg: None, progress=clock)
            wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(folder, ignore_errors=True)  # 10,000 samples are ~160 MB of Parquet
    return {"workers": n, "wall_s": round(wall, 2), "chunks_s": round(clock.last - clock.first, 2),
            "samples": summary.samples, "chunks": summary.chunks,
            "samples_per_s": round(summary.samples / (clock.last - clock.first), 1)}


def best(runs: list[dict], n: int) -> dict:
    return min((r for r in runs if r["workers"] == n), key=lambda r: r["chunks_s"])


def main(argv=None) -> int:
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.prepare import prepare

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "uhlrich2022_sub1.toml")
    p.add_argument("--samples", type=int, help="weight vectors per run (default: the configuration's, 10,000)")
    p.add_argument("--chunk-size", type=int, dest="chunk_size", help="default: the configuration's, 500")
    p.add_argument("--repeats", type=int, default=2, help="runs per worker count, alternated (default 2)")
    p.add_argument("--cache", type=Path, help="prepare cache (default: $MCMC_COORD_CACHE or ./cache)")
    p.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()),
                   help="scratch folder for the run folders, removed after each run (default: system temp)")
    p.add_argument("--json", type=Path, default=RESULTS / "cluster.json", help="default: bench/results/cluster.json")
    args = p.parse_args(argv)

    cfg = load_config(args.config)
    cfg = cfg.with_run(**{k: v for k, v in (("samples", args.samples), ("chunk_size", args.chunk_size)) if v})
    prepare(cfg, cache=args.cache)  # OpenSim once, outside the timings
    args.work.mkdir(parents=True, exist_ok=True)
    runs = []
    for repeat in range(args.repeats):
        for n in (1, 2):
            runs.append({**measure(cfg, n, args.cache, args.work), "repeat": repeat})
            print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    one, two = best(runs, 1), best(runs, 2)
    ratio = one["chunks_s"] / two["chunks_s"]
    result = {
        "benchmark": "cluster", "config": str(args.config.relative_to(ROOT) if args.config.is_relative_to(ROOT)
                                              else args.config),
        "samples": cfg.run.samples, "chunk_size": cfg.run.chunk_size,
        "setup": "dask scheduler + N `dask worker` processes (1 thread each, loopback), client in this process",
        "best": {"1": one, "2": two}, "ratio": round(ratio, 3),
        "ratio_end_to_end": round(one["wall_s"] / two["wall_s"], 3),
        "target_ratio": TARGET_RATIO, "meets_target": ratio >= TARGET_RATIO, "runs": runs,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "load_average_at_end": [round(x, 2) for x in os.getloadavg()]},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"1 worker {one['chunks_s']} s, 2 workers {two['chunks_s']} s: ratio {ratio:.2f} "
          f"(target {TARGET_RATIO}); {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
