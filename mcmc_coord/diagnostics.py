"""Markov-chain diagnostics: effective sample size, split R-hat, band width vs sample count.

ESS follows Geyer's initial monotone sequence on the chains' combined autocorrelation, R-hat the
split-chain Gelman-Rubin statistic (both as in Vehtari et al. 2021, without rank normalisation).
Inputs are plain arrays; an i.i.d. run is one chain.
"""
from __future__ import annotations

import numpy as np


def _autocov(x: np.ndarray) -> np.ndarray:
    n = x.shape[-1]
    x = x - x.mean(axis=-1, keepdims=True)
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, size, axis=-1)
    ac = np.fft.irfft(f * np.conj(f), size, axis=-1)[..., :n]
    return ac / n


def split_rhat(chains: np.ndarray) -> float:
    """chains: (C, n). Values near 1 mean the chains agree; > 1.01 asks for longer chains."""
    C, n = chains.shape
    half = n // 2
    if half < 2:
        return float("nan")
    parts = np.concatenate([chains[:, :half], chains[:, n - half:]], axis=0)
    m, k = parts.shape
    means, variances = parts.mean(axis=1), parts.var(axis=1, ddof=1)
    W, B = variances.mean(), k * means.var(ddof=1)
    if W == 0:
        return 1.0
    var_plus = (k - 1) / k * W + B / k
    return float(np.sqrt(var_plus / W))


def effective_sample_size(chains: np.ndarray) -> float:
    """chains: (C, n) -> ESS of the mean over all C * n draws."""
    C, n = chains.shape
    if n < 4:
        return float(C * n)
    acov = _autocov(chains)
    chain_var = acov[:, 0] * n / (n - 1)
    W = chain_var.mean()
    if W == 0:
        return float(C * n)
    var_plus = W * (n - 1) / n + (chains.mean(axis=1).var(ddof=1) if C > 1 else 0.0)
    rho = 1.0 - (W - acov.mean(axis=0)) / var_plus
    rho[0] = 1.0
    # Geyer: sums of adjacent pairs, truncated at the first negative pair, made monotone
    pairs = rho[: (n // 2) * 2].reshape(-1, 2).sum(axis=1)
    stop = np.argmax(pairs < 0) if np.any(pairs < 0) else pairs.size
    pairs = np.minimum.accumulate(pairs[:stop]) if stop else pairs[:1]
    tau = -1.0 + 2.0 * pairs.sum()
    return float(min(C * n / max(tau, 1e-12), C * n * np.log10(C * n)))


def by_chain(values: np.ndarray, chain: np.ndarray, order: np.ndarray | None = None) -> np.ndarray:
    """Arrange per-sample values into (C, n) by chain id (samples with chain < 0 are left out)."""
    order = np.arange(values.size) if order is None else order
    ids = np.unique(chain[chain >= 0])
    rows = [values[order][chain[order] == c] for c in ids]
    n = min(len(r) for r in rows)
    return np.stack([r[:n] for r in rows])


def bandwidth_curve(curves: np.ndarray, counts=None) -> dict:
    """Mean band width (max - min over samples, averaged over frames) using the first n samples."""
    S = curves.shape[0]
    counts = counts or sorted({c for c in (10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, S) if c <= S})
    running_max = np.maximum.accumulate(curves, axis=0)
    running_min = np.minimum.accumulate(curves, axis=0)
    return {int(n): float((running_max[n - 1] - running_min[n - 1]).mean()) for n in counts}


RESERVE_THRESHOLD = 1.0  # N.m (N for translations): above this a reserve carries real load


def reserve_load(run, trial, condition: str) -> dict:
    """Frames where the analysed leg's reserves carry load (constraints the muscles cannot meet)."""
    from .store import read_results

    cols = [f"reserve_{c}" for c in trial.coordinates if c.endswith("_" + trial.leg)]
    table = read_results(run, columns=["frame", *cols], trial=trial.name, condition=condition)
    frames = table["frame"].to_numpy()
    values = np.abs(np.column_stack([table[c].to_numpy() for c in cols]))
    load = values.max(axis=1)
    carried = {}
    for f in np.unique(frames[load > RESERVE_THRESHOLD]):
        sel = frames == f
        per_coord = values[sel].max(axis=0)
        carried[int(f)] = {"time": float(trial.time[f]), "samples": int((load[sel] > RESERVE_THRESHOLD).sum()),
                           "max": float(load[sel].max()), "coordinate": cols[int(per_coord.argmax())][8:]}
    return {"threshold": RESERVE_THRESHOLD, "coordinates": [c[8:] for c in cols],
            "max": float(load.max()) if load.size else 0.0, "frames_carried": carried}


def run_diagnostics(run, trial, condition: str, draws=None) -> dict:
    """Diagnostics of a finished run, written to ``RUN/diagnostics/<trial>-<condition>.json``.

    Per sample: the analysed knee's peak contact force (BW) and impulse (BW s). ESS and R-hat are
    computed per chain for Markov-chain runs (draws in chain order), else over the samples in
    order as one chain. The band width (mean over frames of max - min) is given against the
    number of samples used, to show whether the band has converged.
    """
    from pathlib import Path

    from .analysis.curves import impulse, joint_for
    from .store import read_results

    knee = joint_for(trial.joints, "knee", trial.leg)
    column = f"jcf_{knee}_res"
    table = read_results(run, columns=["sample", "frame", column], trial=trial.name, condition=condition)
    samples, frames = table["sample"].to_numpy(), table["frame"].to_numpy()
    S, F = samples.max() + 1, frames.max() + 1
    curves = np.zeros((S, F))
    curves[samples, frames] = table[column].to_numpy() / trial.body_weight_n
    stats = {"knee_peak": curves.max(axis=1), "knee_impulse": impulse(trial.time, curves)}
    out = {"trial": trial.name, "condition": condition, "samples": int(S), "joint": knee}
    for name, values in stats.items():
        if draws is not None:
            order = np.lexsort((draws.step, draws.chain))
            chains = by_chain(values, draws.chain, order)
        else:
            chains = values[1:][None, :]
        out[name] = {"ess": effective_sample_size(chains), "rhat": split_rhat(chains),
                     "mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}
    out["bandwidth_vs_samples_bw"] = bandwidth_curve(curves)
    out["reserves"] = reserve_load(run, trial, condition)
    if draws is not None:
        out["acceptance"] = [float(a) for a in draws.acceptance]
    from .store import write_json_atomic

    write_json_atomic(Path(run) / "diagnostics" / f"{trial.name}-{condition}.json", out)
    return out
