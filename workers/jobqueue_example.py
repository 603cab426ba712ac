"""Run mcmc_coord on a SLURM or PBS cluster through dask-jobqueue (an example to adapt).

    pip install dask-jobqueue
    python workers/jobqueue_example.py slurm --jobs 4 --cores 8 --memory 16GB --walltime 01:00:00 &
    # it prints the scheduler address, then keeps the cluster up:
    mcmc-coord run configs/kainz2024_PA02.toml --scheduler tcp://<address printed above>

Each job starts one dask worker process per core (one thread each). The workers need the same
Python environment as the submitting node (this project installed with ``pip install -e .``);
the prepared trial is sent to every worker by the scheduler, so workers need no access to the
data or the cache. The scheduler runs where this script runs; keep it on a node the workers can
reach, and note it listens on that node's network interface (not only loopback), so run it
inside your institute's network only.
"""
from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("system", choices=["slurm", "pbs"])
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--cores", type=int, default=8, help="cores (= worker processes) per job")
    p.add_argument("--memory", default="16GB", help="memory per job")
    p.add_argument("--walltime", default="01:00:00")
    p.add_argument("--queue", default=None)
    p.add_argument("--account", default=None)
    args = p.parse_args(argv)
    try:
        from dask_jobqueue import PBSCluster, SLURMCluster
    except ImportError:
        raise SystemExit("this example needs dask-jobqueue: pip install dask-jobqueue") from None
    from dask.distributed import Client

    cls = SLURMCluster if args.system == "slurm" else PBSCluster
    cluster = cls(cores=args.cores, processes=args.cores, memory=args.memory, walltime=args.walltime,
                  queue=args.queue, account=args.account,
                  # one thread per worker; and see workers/cluster.py for the mmap threshold
                  job_script_prologue=["export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MALLOC_MMAP_THRESHOLD_=16777216"])
    cluster.scale(jobs=args.jobs)
    client = Client(cluster)
    print(f"scheduler: {cluster.scheduler_address}  (dashboard {client.dashboard_link})", flush=True)
    print(cluster.job_script())
    try:
        while True:
            time.sleep(60)
    except KeyboardInterrupt:
        cluster.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
