"""Worker side and cluster launch of mcmc_coord runs (dask.distributed).

``tasks`` holds what runs on a worker; ``cluster`` starts or connects to a cluster and hands the
runner a ``map``-like executor. The library itself never imports dask.
"""
