"""Cluster launch of mcmc_coord runs (dask.distributed, dask-jobqueue).

``cluster`` starts or joins a cluster and hands the runner a ``map``-like executor. What runs on
a worker is library code (``mcmc_coord.runner.with_trial`` around ``compute_chunk`` or a sampler's
target), so a worker needs this package installed, never OpenSim. The library itself never
imports dask.
"""
