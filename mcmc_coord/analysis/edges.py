"""Edges of the strategy space: how low or high a statistic goes, and which weights get there.

For any run (iid, replay, mcmc, tempering) and any target statistic (``targets.parse_target``):
the lowest and the highest value among the solved weight vectors, with those vectors; and, among
the best ``top`` fraction of distinct weight vectors in each direction (1 % by default), the
share of each muscle at each level, i.e. which muscles must be high or low to reach the edge. A
muscle whose share at one level is far above 1 / levels (the uniform share) is "required".

These are statements about the solutions found, not about a distribution: an iid run's top 1 %
is the top 1 % of uniform draws; a tempered run's is the top 1 % of what its chains visited,
which reaches further out. Neither is a band (``analysis.bands`` is, for iid/replay runs only).
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np


def run_statistic(run: Path, trial: str, condition: str, target) -> np.ndarray:
    """(S,) the target's statistic per sample (sample order) from a run folder's results."""
    from ..store import read_results
    from ..target_spec import parse_target
    from ..targets import resolve
    from .bands import trial_info

    info = trial_info(run, trial)
    shim = SimpleNamespace(muscles=tuple(info["muscles"]), leg=info["leg"], joints=tuple(info["joints"]),
                           body_weight_n=info["body_weight_n"], time=np.asarray(info["time"]))
    stat = resolve(parse_target(target), shim)
    table = read_results(run, columns=["sample", "frame", *stat.columns], trial=trial, condition=condition)
    samples, frames = table["sample"].to_numpy(), table["frame"].to_numpy()
    curves = {}
    for c in stat.columns:
        grid = np.zeros((samples.max() + 1, len(info["time"])), dtype=np.float32)
        grid[samples, frames] = table[c].to_numpy()
        curves[c] = grid
    return stat.from_curves(curves)


def run_weights(run: Path, trial: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """(S, m) weights of the analysed leg's muscles in sample order, and their names."""
    from ..store import read_weights
    from .bands import trial_info

    info = trial_info(run, trial)
    names = tuple(m for m in info["muscles"] if m.endswith("_" + info["leg"]))
    table = read_weights(run, trial)
    order = np.argsort(table["sample"].to_numpy())
    return np.column_stack([table[f"w_{m}"].to_numpy()[order] for m in names]), names


def condition_draws(run: Path, trial: str, condition: str, target) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(values (S,), weights (S, m), names): the target's statistic of one condition's samples and
    the weight vectors they were solved with. A trial's conditions share their weight vectors
    sample by sample, and one run with fewer samples than another solved the first of them."""
    values = run_statistic(run, trial, condition, target)
    weights, names = run_weights(run, trial)
    return values, weights[: values.size], names


def edge_map(values: np.ndarray, weights: np.ndarray, names: tuple[str, ...], levels=(1.0, 10.0, 100.0),
             top: float = 0.01) -> dict:
    """Extremes and the level shares of each muscle among the best ``top`` of distinct vectors;
    ``values`` (S,) and ``weights`` (S, m) in the same sample order."""
    if values.shape[0] != weights.shape[0]:
        raise ValueError(f"{values.shape[0]} values for {weights.shape[0]} weight vectors")
    unique, first = np.unique(weights, axis=0, return_index=True)  # a vector solved twice counts once
    vals = values[first]
    n_top = max(1, int(round(top * vals.size)))
    out = {"distinct_vectors": int(vals.size), "top_fraction": top, "top_count": n_top, "levels": list(levels)}
    for direction, order in (("low", np.argsort(vals, kind="stable")), ("high", np.argsort(-vals, kind="stable"))):
        best = order[:n_top]
        shares = {name: [float((unique[best, j] == lv).mean()) for lv in levels] for j, name in enumerate(names)}
        k = best[0]
        out[direction] = {"value": float(vals[k]), "sample": int(first[k]), "threshold": float(vals[best[-1]]),
                          "weights": dict(zip(names, unique[k].tolist())), "level_shares": shares,
                          "required": required_levels(shares, levels)}
    return out


def required_levels(shares: dict[str, list[float]], levels, at_least: float = 0.8) -> dict[str, float]:
    """Muscles at one level in at least ``at_least`` of the top vectors (uniform share: 1/levels)."""
    return {m: float(levels[int(np.argmax(s))]) for m, s in shares.items() if max(s) >= at_least}
