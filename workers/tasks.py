"""What runs on a worker: one chunk of samples of one prepared trial."""
from __future__ import annotations

from mcmc_coord.runner import ChunkSpec, compute_chunk
from mcmc_coord.trial import PreparedTrial


def solve_chunk(spec: ChunkSpec, trial: PreparedTrial) -> dict:
    """The trial arrives once per worker (scattered with broadcast); specs are small."""
    return compute_chunk(trial, spec)
