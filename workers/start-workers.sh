#!/bin/sh
# Dask workers for mcmc-coord runs that join a scheduler someone else started
# (`mcmc-coord run ... --scheduler ADDRESS` or `--scheduler-file FILE`), e.g. inside a site's own
# batch job. Each worker process is single-threaded and gets the environment of the batch jobs
# that `--cluster slurm|pbs` submits (`python -m mcmc_coord.cluster prologue`: one BLAS thread,
# glibc's mmap threshold). A worker needs mcmc_coord installed: never OpenSim, never the data.
#
#   workers/start-workers.sh ADDRESS|SCHEDULER_FILE [PROCESSES [dask worker options ...]]
#
# PROCESSES defaults to the cores of this machine; PYTHON (default python3) is the interpreter
# that has mcmc_coord.
set -eu
PY=${PYTHON:-python3}
[ $# -ge 1 ] || { echo "usage: $0 ADDRESS|SCHEDULER_FILE [PROCESSES [dask worker options ...]]" >&2; exit 2; }
target=$1
shift
processes=$(nproc)
if [ $# -ge 1 ]; then processes=$1; shift; fi
eval "$("$PY" -m mcmc_coord.cluster prologue)"
if [ -f "$target" ]; then
    exec "$PY" -m distributed.cli.dask_worker --scheduler-file "$target" --nworkers "$processes" --nthreads 1 "$@"
fi
exec "$PY" -m distributed.cli.dask_worker "$target" --nworkers "$processes" --nthreads 1 "$@"
