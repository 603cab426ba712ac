"""mcmc_coord: how people could coordinate their muscles to produce the same walking motion.

Layers (data flows one way): configuration -> prepare (OpenSim, once per trial, cached) ->
sampler (weight vectors) -> workers (batched static optimisation + contact forces) -> Parquet
-> analysis / diagnosis -> report. The numerical core (``mcmc_coord.solve``,
``mcmc_coord.contact``) takes arrays and returns arrays: no OpenSim, no I/O.
"""
__version__ = "0.1.0"
