"""Markov-chain diagnostics: effective sample size, split R-hat, band width vs sample count.

``split_rhat`` and ``effective_sample_size`` are the classic split-chain Gelman-Rubin statistic
and Geyer's initial monotone sequence ESS. The run diagnostics report their rank-normalised
forms (Vehtari, Gelman, Simpson, Carpenter & Buerkner 2021, "Rank-normalization, folding, and
localization: an improved R-hat"): ``rank_rhat`` (the larger of the bulk and the folded-tail
R-hat on split, rank-normalised chains), ``ess_bulk`` and ``ess_tail`` (the smaller ESS of the
5 % and 95 % quantile indicators), which stay honest on heavy tails and discrete statistics.
They are plain numpy, checked against AR(1) chains with known ESS and against arviz-stats
(tests/test_tempering.py). Inputs are (chains, draws) arrays; an i.i.d. run is one chain.
A run is flagged when R-hat > ``RHAT_MAX`` or bulk ESS < ``ESS_MIN`` (``chain_warnings``).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .feasibility import FLOOR_NM, Threshold, leg_coordinates, resolve_threshold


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


RHAT_MAX = 1.01  # Vehtari et al. 2021: use the draws only below this
ESS_MIN = 100  # bulk ESS below this: quantiles and the mean are not reliable


def _split(chains: np.ndarray) -> np.ndarray:
    """(C, n) -> (2C, n // 2): first and second halves as separate chains (the middle draw of an
    odd n is dropped), so a drift within a chain shows as disagreement between chains."""
    C, n = chains.shape
    half = n // 2
    return np.concatenate([chains[:, :half], chains[:, n - half:]], axis=0)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of all of ``x`` pooled, ties given the mean of their ranks, in ``x``'s shape:
    ``scipy.stats.rankdata(x, method="average", axis=None)`` to the bit (halves of whole numbers),
    all NaN if any value is NaN as there. Here in numpy: importing scipy.stats costs a run more
    than its diagnostics."""
    flat = np.asarray(x, dtype=float).ravel()
    if np.isnan(flat).any():
        return np.full(x.shape, np.nan)
    order = np.argsort(flat, kind="stable")
    ordered = flat[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])  # first position of each tie group
    ends = np.r_[starts[1:], flat.size]  # one past its last
    ranks = np.empty(flat.size)
    ranks[order] = np.repeat((starts + ends + 1) * 0.5, ends - starts)
    return ranks.reshape(x.shape)


def rank_normalise(x: np.ndarray) -> np.ndarray:
    """Normal scores of the pooled ranks (average ranks for ties), Blom's offset 3/8."""
    from scipy.special import ndtri

    return ndtri((average_ranks(x) - 0.375) / (x.size + 0.25))


def _rhat(chains: np.ndarray) -> float:
    """Gelman-Rubin on chains that are already split."""
    m, k = chains.shape
    W = chains.var(axis=1, ddof=1).mean()
    if not np.isfinite(W) or W == 0:
        return float("nan")
    B = k * chains.mean(axis=1).var(ddof=1)
    return float(np.sqrt(((k - 1) / k * W + B / k) / W))


def rank_rhat(chains: np.ndarray) -> float:
    """Rank-normalised split R-hat: max of bulk and tail (folded) R-hat. nan if too short or
    constant."""
    if chains.shape[1] < 4 or np.ptp(chains) == 0:
        return float("nan")
    split = _split(chains)
    bulk = _rhat(rank_normalise(split))
    tail = _rhat(rank_normalise(np.abs(split - np.median(split))))
    return float(np.nanmax([bulk, tail]))


def ess_bulk(chains: np.ndarray) -> float:
    """ESS of the rank-normalised split chains (location and spread of the bulk)."""
    if chains.shape[1] < 4 or np.ptp(chains) == 0:
        return float("nan")
    return effective_sample_size(rank_normalise(_split(chains)))


def ess_tail(chains: np.ndarray, prob: float = 0.05) -> float:
    """min ESS of the indicators x <= q_prob and x <= q_(1-prob) on split chains."""
    if chains.shape[1] < 4 or np.ptp(chains) == 0:
        return float("nan")
    split = _split(chains)
    out = []
    for q in np.quantile(split, [prob, 1 - prob]):
        indicator = (split <= q).astype(float)
        out.append(effective_sample_size(indicator) if np.ptp(indicator) > 0 else float("nan"))
    return float(np.nanmin(out)) if not np.isnan(out).all() else float("nan")


def chain_summary(chains: np.ndarray) -> dict:
    """Rank-normalised R-hat, bulk and tail ESS of (C, n) chains (nan where undefined)."""
    return {"rhat": rank_rhat(chains), "ess_bulk": ess_bulk(chains), "ess_tail": ess_tail(chains),
            "chains": int(chains.shape[0]), "draws": int(chains.size)}


def chain_warnings(name: str, summary: dict, rhat_max: float = RHAT_MAX, ess_min: float = ESS_MIN) -> list[str]:
    """Sentences for a statistic whose chains have not converged (empty when they have)."""
    out = []
    rhat, ess = summary["rhat"], summary["ess_bulk"]
    if not rhat <= rhat_max:  # nan too: a constant or too short chain has not shown convergence
        out.append(f"{name}: R-hat {rhat:.3f} > {rhat_max} (the chains disagree: run longer, add rungs or lower beta)")
    if not ess >= ess_min:
        out.append(f"{name}: bulk ESS {ess:.0f} < {ess_min} (too few independent draws for quantiles or means)")
    return out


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


def reserve_columns(trial) -> list[str]:
    """The analysed leg's reserve result columns (``feasibility.leg_coordinates``: its joints, not its arm)."""
    return [f"reserve_{trial.coordinates[i]}" for i in leg_coordinates(trial.coordinates, trial.leg)]


def knee_column(trial) -> str:
    from .curves import joint_for

    return f"jcf_{joint_for(trial.joints, 'knee', trial.leg)}_res"


#: per solution, on each of its rows (``store.result_table``): what the feasibility verdict reads
SOLUTION_RESERVE_COLUMNS = ["leg_reserve_max_nm", "leg_reserve_max_pct"]

#: the last verified read of ``_read_once``: (key, table)
_LAST_READ: list = []


def diagnostic_columns(trial) -> tuple[str, ...]:
    """The result columns a run's diagnostics and feasibility verdict read: what a run's chunks
    hand back (``runner.ChunkSpec.keep``) so that a run just made is not read back."""
    return ("sample", "frame", knee_column(trial), *reserve_columns(trial), *SOLUTION_RESERVE_COLUMNS)


def _values(table, name: str) -> np.ndarray:
    """A column of an Arrow table, or of a mapping of numpy vectors (the chunks' own columns,
    ``diagnostic_columns``), as numpy."""
    column = table[name]
    return column if isinstance(column, np.ndarray) else column.to_numpy()


def _read_once(run, trial_name: str, condition: str, columns: list[str]):
    """``store.read_results`` of these columns, or their selection from the previous call's table
    when that one was read from the same chunks and has them all: the same SHA-256 in the manifest
    (what it holds is what the listed files held when verified) and files of unchanged size and
    modification time (a file replaced or removed since is read, and checked, again). A finished
    run's diagnostics and its feasibility verdict read (and verify) the chunks once between them."""
    from pathlib import Path

    from .store import ChunkKey, chunk_records, read_results

    def stamp(rec):
        try:
            st = ChunkKey(trial_name, condition, int(rec["index"])).results_path(Path(run)).stat()
        except OSError:
            return None
        return st.st_size, st.st_mtime_ns, st.st_ino

    chunks = tuple((int(r["index"]), r["results"]["sha256"], stamp(r)) for r in chunk_records(run, trial_name, condition))
    key = (str(Path(run).resolve()), trial_name, condition, chunks)
    if _LAST_READ and _LAST_READ[0][0] == key and set(columns) <= set(_LAST_READ[0][1].column_names):
        return _LAST_READ[0][1].select(columns)
    table = read_results(run, columns=columns, trial=trial_name, condition=condition)
    _LAST_READ[:] = [(key, table)]
    return table


def diagnostic_table(run, trial, condition: str):
    """The result columns every run's diagnostics need (the analysed knee's contact force, the
    analysed leg's reserves), in one read; that read also takes the per-solution reserve columns
    where the chunks hold them, for ``leg_reserve_per_solution`` to reuse."""
    from .errors import RunError

    columns = ["sample", "frame", knee_column(trial), *reserve_columns(trial)]
    try:
        return _read_once(run, trial.name, condition, columns + SOLUTION_RESERVE_COLUMNS).select(columns)
    except RunError:  # chunks written before the per-solution columns
        return _read_once(run, trial.name, condition, columns)


def leg_reserve_per_solution(run, trial, condition: str, columns: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per solution of ``condition``: the analysed leg's largest |reserve| over the window (N.m)
    and the same in % of that coordinate's ID peak (zeros for chunks written before that column).
    ``columns``: the run's ``diagnostic_columns`` as its chunks handed them back (else read)."""
    from .store import read_results

    if columns is not None:
        _, first = np.unique(columns["sample"], return_index=True)
        return columns["leg_reserve_max_nm"][first], columns["leg_reserve_max_pct"][first]
    try:
        t = _read_once(run, trial.name, condition, ["sample", *SOLUTION_RESERVE_COLUMNS])
    except Exception:  # chunks written before the per-solution columns: from the reserve columns
        cols = reserve_columns(trial)
        t = read_results(run, columns=["sample", *cols], trial=trial.name, condition=condition)
        samples = t["sample"].to_numpy()
        values = np.abs(np.column_stack([t[c].to_numpy() for c in cols])).max(axis=1)
        nm = np.zeros(samples.max() + 1)
        np.maximum.at(nm, samples, values)
        return nm[np.unique(samples)], np.zeros(np.unique(samples).size)
    s, first = np.unique(t["sample"].to_numpy(), return_index=True)
    return t["leg_reserve_max_nm"].to_numpy()[first], t["leg_reserve_max_pct"].to_numpy()[first]


def run_threshold(run, trial, condition: str, setting) -> tuple[Threshold, float | None]:
    """The run's reserve threshold (``feasibility.resolve_threshold`` of ``[run] reserve_threshold``)
    and the unconstrained run's largest analysed-leg reserve it was derived from (None if the folder
    holds no finished unconstrained run of the trial, or this is that run)."""
    from .store import RunLayout

    unconstrained = None
    if condition != "unconstrained" and RunLayout(run).diagnostics(trial.name, "unconstrained").is_file():
        unconstrained = float(leg_reserve_per_solution(run, trial, "unconstrained")[0].max())
    threshold = resolve_threshold(setting, unconstrained)
    if setting == "auto" and condition == "unconstrained":  # the run "auto" derives from: its floor
        threshold = dataclasses.replace(threshold, how=f"{FLOOR_NM:g} N.m (auto: the floor, as this is the "
                                        "unconstrained run the other conditions' threshold comes from)")
    return threshold, unconstrained


def reserve_load(trial, table, threshold: Threshold) -> dict:
    """Frames where the analysed leg's reserves exceed the run's threshold (constraints the
    muscles cannot meet)."""
    cols = reserve_columns(trial)
    frames = _values(table, "frame")
    values = np.abs(np.column_stack([_values(table, c) for c in cols]))
    load = values.max(axis=1)
    peak = np.abs(trial.id_moments[:, [trial.coordinates.index(c[8:]) for c in cols]]).max(axis=0)
    load_pct = (values / np.maximum(peak, 1e-12) * 100.0).max(axis=1)
    over = threshold.exceeded(load, load_pct)
    carried = {}
    for f in np.unique(frames[over]):
        sel = frames == f
        per_coord = values[sel].max(axis=0)
        carried[int(f)] = {"time": float(trial.time[f]), "samples": int(over[sel].sum()),
                           "max": float(load[sel].max()), "coordinate": cols[int(per_coord.argmax())][8:]}
    return {"threshold": threshold.describe(), "threshold_how": threshold.how, "coordinates": [c[8:] for c in cols],
            "max": float(load.max()) if load.size else 0.0, "frames_carried": carried}


def knee_statistics(trial, table) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per sample the analysed knee's peak (BW) and impulse (BW s), and its (S, F) curves in BW."""
    from .curves import impulse

    samples, frames = _values(table, "sample"), _values(table, "frame")
    curves = np.zeros((samples.max() + 1, frames.max() + 1))
    curves[samples, frames] = _values(table, knee_column(trial)) / trial.body_weight_n
    return {"knee_peak": curves.max(axis=1), "knee_impulse": impulse(trial.time, curves)}, curves


def run_diagnostics(run, trial, condition: str, threshold: Threshold, draws=None, columns: dict | None = None) -> dict:
    """Diagnostics of a finished run, written to ``RUN/diagnostics/<trial>-<condition>.json``.

    Per sample: the analysed knee's peak contact force (BW) and impulse (BW s). Rank-normalised
    split R-hat (``rhat``), bulk ESS (``ess``) and tail ESS are computed per chain for
    Markov-chain runs (draws in chain order), else over the samples in order as one chain;
    ``warnings`` lists a Markov-chain run's statistics with R-hat > 1.01 or bulk ESS < 100. The
    band width (mean over frames of max - min) is given against the number of samples used, to
    show whether the band has converged. ``reserves``: the frames where the analysed leg's reserves
    exceed ``threshold`` (``run_threshold``, the one the run's feasibility verdict uses).
    ``columns``: the run's ``diagnostic_columns`` as its chunks handed them back, over every
    sample in chunk order (the same values the files hold); else the files are read.
    """
    from .store import RunLayout, write_json_atomic

    table = diagnostic_table(run, trial, condition) if columns is None else columns
    stats, curves = knee_statistics(trial, table)
    out = _summary(trial, condition, stats, curves, table, threshold, draws)
    write_json_atomic(RunLayout(run).diagnostics(trial.name, condition), out)
    return out


def _summary(trial, condition: str, stats: dict, curves: np.ndarray, table, threshold: Threshold, draws=None,
             chain_stats: bool = True) -> dict:
    """``run_diagnostics``' content from the run's knee statistics, curves and ``diagnostic_table``.
    ``chain_stats`` False: each statistic's mean, min and max only (a tempered run puts its cold
    chain's ESS and R-hat in their place; those over all its solves took 0.1 s to be dropped)."""
    from .curves import joint_for

    out = {"trial": trial.name, "condition": condition, "samples": int(curves.shape[0]),
           "joint": joint_for(trial.joints, "knee", trial.leg), "warnings": []}
    for name, values in stats.items():
        moments = {"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}
        if not chain_stats:
            out[name] = moments
            continue
        if draws is not None:
            order = np.lexsort((draws.step, draws.chain))
            chains = by_chain(values, draws.chain, order)
        else:
            chains = values[1:][None, :]
        summary = chain_summary(chains)
        out[name] = {"ess": summary["ess_bulk"], "ess_tail": summary["ess_tail"], "rhat": summary["rhat"], **moments}
        if draws is not None:
            out["warnings"] += chain_warnings(name, summary)
    out["bandwidth_vs_samples_bw"] = bandwidth_curve(curves)
    out["reserves"] = reserve_load(trial, table, threshold)
    if draws is not None:
        out["acceptance"] = [float(a) for a in draws.acceptance]
    return out


def tempering_diagnostics(run, trial, condition: str, draws, target_name: str, threshold: Threshold,
                          columns: dict | None = None) -> dict:
    """A replica-exchange run's diagnostics, written where ``run_diagnostics`` writes: its content
    over all solves, with the knee's ESS and R-hat replaced by those of the cold chain after adaptation, and a
    ``tempering`` block: the target statistic's cold-chain R-hat, bulk and tail ESS, the frozen
    ladder (and which rung is the target's, after any edge rungs), swap rates per neighbouring pair,
    move acceptance per rung, and the extremes found
    (over every solved proposal). Warnings when the cold chain has not converged. ``columns``: the
    run's ``diagnostic_columns`` as its chunks handed them back, in chunk order (else read)."""
    from .store import RunLayout, write_json_atomic

    table = diagnostic_table(run, trial, condition) if columns is None else columns  # read once, if at all
    knee, curves = knee_statistics(trial, table)
    base = _summary(trial, condition, knee, curves, table, threshold, chain_stats=False)
    stats = {"target": draws.value, **knee}
    cold = {name: chain_summary(draws.cold_trace(values)) for name, values in stats.items()}
    out = dict(base)
    for name in ("knee_peak", "knee_impulse"):
        out[name] = {"ess": cold[name]["ess_bulk"], "ess_tail": cold[name]["ess_tail"], "rhat": cold[name]["rhat"],
                     **base[name], "chains_of": "cold chain after adaptation"}
    lo, hi = int(np.argmin(draws.value)), int(np.argmax(draws.value))
    out["tempering"] = {
        "target": target_name, "cold_chain": cold, "steps": int(draws.state.shape[0] - 1),
        "adapt_steps": int(draws.adapt_steps), "ladder_beta": draws.ladder.tolist(), "target_rung": int(draws.target_rung),
        "ladder_beta_initial": draws.ladder_history[0].tolist(), "swap_rate": draws.swap_rate.tolist(),
        "acceptance_per_rung": draws.acceptance.tolist(), "reference_value": float(draws.reference),
        "lowest": {"value": float(draws.value[lo]), "sample": lo}, "highest": {"value": float(draws.value[hi]), "sample": hi},
        "accepted_fraction": float(draws.accepted[draws.step > 0].mean()) if (draws.step > 0).any() else float("nan")}
    out["warnings"] = chain_warnings(f"cold chain, {target_name}", cold["target"])
    out["note"] = ("all solves of a tempered run are biased toward the target's direction (the cold chain, the rung "
                   "at inverse temperature 1, samples the tilted target, hotter rungs flatter versions of it, edge "
                   "rungs sharper ones): their band is no uniform Monte Carlo band")
    write_json_atomic(RunLayout(run).diagnostics(trial.name, condition), out)
    return out
