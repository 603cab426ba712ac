"""What runs on a worker. Every task takes ``(item, trial)``: the trial is already there."""
from __future__ import annotations

from mcmc_coord.runner import run_chunk as solve_chunk  # one chunk of samples -> Parquet files
from mcmc_coord.targets import SolutionTarget  # Markov-chain target densities are tasks too

__all__ = ["solve_chunk", "SolutionTarget"]
