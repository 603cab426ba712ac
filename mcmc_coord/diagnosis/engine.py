"""Fit every effect of the library on calibration trials, score it on held-out trials, rank.

For each effect the gap (mean over the measured joints of the RMSE in body weights over the
scored frames) is computed on a grid of parameter values for every trial, in one batched solve
per trial where the effect allows it. With several trials the fit is leave-one-trial-out: for
each held-out trial the parameter minimising the summed gap of the other trials is found (grid
minimum refined by a parabola through its neighbours, then simulated exactly), and the gap of the
held-out trial before and after is reported. Effects are ranked by the mean held-out shrink; two
effects at once are the pair search's (``pairs``: forward selection, held out, a margin over the
best single). The diagnosis is never told which effect is present.

Ranges: strength 0.3-2, cost exponent 1.2-4.5 (the IRLS solver does not converge reliably above); the contact-force penalty's range is widened x4 at a
time (to 3200) while its fit sits at the top. A fitted value within half a grid step of a range
end is flagged (``at_edge``: the true value may lie beyond it).

Solving. Each effect's grid on a trial is one solve of its batch (one solve per value where the
solver takes one value at a time: the contact-force penalty, passive force, tendons). Those solves
and the sparse strength fit run ahead in worker processes (``prefetch``) and land
in the trial's memo (``TrialContext.simulation``); a repeated solve (the Monte Carlo band's set,
a fold's refit solved again for its held-out metrics) is looked up. The pair search's fits run on
the same workers, a step's fits at a time (``pairs``). Batches are never merged or
split, because the solver's round-off depends on which rows share a batch: the result is the same
bit for bit whatever the number of workers. The bootstrap refits read the solved grids' frame
errors (no solve).

Support (``support``, ``shrink_pct_ci``): a paired bootstrap over trials and, within each trial,
over blocks of frames (block = a tenth of the scored frames, so neighbouring frames move
together), ``BOOTSTRAP`` replicates with a fixed seed. In each replicate every effect is refitted
on its grid (in-sample) and its gap computed; an effect's support is the share of replicates in
which it has the smallest gap of all single effects (ties shared).

Decision rule. An effect is *credible* when it shrinks the held-out gap by at least
``MIN_SHRINK_PCT`` in every fold (one trial: in-sample) and the mean gap before exceeds
``NOISE_FLOOR_BW``. The verdict is the credible single effect with the largest mean shrink;
``none`` when there is none. Every other credible effect b is *indistinguishable* from the verdict
a when the data cannot tell them apart on the measured quantities: |gap_a - gap_b| <= ``TIE_BW``
on the full data, or b's gap is within ``TIE_BW`` of a's, or below it, in at least
``TIE_SUPPORT`` of the paired replicates (a is not better with 95 % confidence). The verdict then
names them all (``verdict_effects``, ``identifiable = false``). Physical and objective effects are
also ranked apart (``ranking_physical``, ``ranking_objective``); every effect stays in the ranking
with its shrink whatever the verdict.
"""
from __future__ import annotations

import time
import dataclasses
from dataclasses import dataclass

import numpy as np

from .effects import Effect, Simulation
from .gap import band_containment, gap_metrics, phase_gaps, significant_phases
from .prefetch import Prefetch, default_workers
from .target import MIN_SHRINK_PCT, NOISE_FLOOR_BW, TIE_BW, TIE_SUPPORT, TrialTarget  # noqa: F401  (engine's names too)

GRID = 25
GRID_SLOW = 9
BOOTSTRAP = 200
WIDEN = 4.0


def _parabola_min(x: np.ndarray, y: np.ndarray, i: int) -> float:
    if i == 0 or i == x.size - 1:
        return float(x[i])
    x0, x1, x2 = x[i - 1:i + 2]
    y0, y1, y2 = y[i - 1:i + 2]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / denom
    return float(np.clip(-b / (2 * a), x0, x2)) if a > 0 else float(x[i])


@dataclass
class Candidate:
    """One effect (or a pair) to fit: simulate(trial_index, values (G, k)) -> Simulation."""

    name: str
    params: tuple[str, ...]
    grid: np.ndarray  # (G, k)
    simulate: object
    discrete: bool
    effects: tuple[Effect, ...]


def _single(effect: Effect, targets: list[TrialTarget]) -> Candidate:
    n = GRID if effect.batched else GRID_SLOW
    grid = effect.grid(n)[:, None]
    return Candidate(effect.name, (effect.parameter,), grid,
                     lambda i, v, e=effect: e.simulate(targets[i].ctx, v[:, 0]), effect.discrete, (effect,))


def _simulate_grid(cand: Candidate, targets: list[TrialTarget]):
    sims = [cand.simulate(i, cand.grid) for i in range(len(targets))]
    losses = np.stack([t.loss(s) for t, s in zip(targets, sims)])  # (T, G)
    errors = [t.frame_errors(s) for t, s in zip(targets, sims)]
    return losses, errors


def widened(effect: Effect, targets: list[TrialTarget]) -> tuple[Effect, Candidate, np.ndarray, list]:
    """The effect with its range widened (x``WIDEN`` at a time, up to ``max_high``) while the fit on
    all trials sits at the top of the range; its candidate, grid losses and frame errors."""
    while True:
        cand = _single(effect, targets)
        losses, errors = _simulate_grid(cand, targets)
        at_top = int(np.argmin(losses.sum(axis=0))) == cand.grid.shape[0] - 1
        if not (at_top and effect.max_high and effect.high < effect.max_high):
            return effect, cand, losses, errors
        effect = dataclasses.replace(effect, high=min(effect.high * WIDEN, effect.max_high))


def edge_flags(cand: Candidate, folds: list[dict]) -> dict[str, str | None]:
    """Per parameter: "low"/"high" when any fold's fit lies within half a grid step of the range's
    end (the true value may lie beyond it), else None."""
    out = {}
    for k, name in enumerate(cand.params):
        axis = np.unique(cand.grid[:, k])
        if cand.discrete or axis.size < 2:
            out[name] = None
            continue
        half = 0.5 * float(np.min(np.diff(axis)))
        vals = np.array([f["params"][k] for f in folds])
        out[name] = "low" if np.any(vals <= axis[0] + half) else ("high" if np.any(vals >= axis[-1] - half) else None)
    return out


def fit_candidate(cand: Candidate, targets: list[TrialTarget], base: list[float], losses: np.ndarray | None = None) -> dict:
    """Grid losses per trial, then leave-one-trial-out fits (in-sample with one trial)."""
    if losses is None:
        losses = np.stack([targets[i].loss(cand.simulate(i, cand.grid)) for i in range(len(targets))])  # (T, G)
    T = len(targets)
    folds = []
    for h in range(T):
        cal = [i for i in range(T) if i != h] or [h]
        total = losses[cal].sum(axis=0)
        g = int(np.argmin(total))
        theta = cand.grid[g].copy()
        if not cand.discrete and cand.grid.shape[1] == 1:
            theta[0] = _parabola_min(cand.grid[:, 0], total, g)
        if np.allclose(theta, cand.grid[g]):
            after = float(losses[h, g])
        else:
            after = float(targets[h].loss(cand.simulate(h, theta[None]))[0])
        before = base[h]
        folds.append({"held_out": h, "params": theta.tolist(), "gap_before": before, "gap_after": after,
                      "shrink_pct": (before - after) / before * 100.0 if before > 0 else 0.0})
    shrink = np.array([f["shrink_pct"] for f in folds])
    params = np.array([f["params"] for f in folds])
    if cand.discrete:  # a value that was fitted, not an average of them: the most frequent one
        values, counts = np.unique(params, axis=0, return_counts=True)
        central = values[np.argmax(counts)]
    else:
        central = params.mean(axis=0)
    return {"effect": cand.name, "params": dict(zip(cand.params, central.tolist())),
            "params_sd": dict(zip(cand.params, params.std(axis=0).tolist())),
            "gap_before": float(np.mean([f["gap_before"] for f in folds])),
            "gap_after": float(np.mean([f["gap_after"] for f in folds])),
            "shrink_pct": float(shrink.mean()), "shrink_pct_sd": float(shrink.std()),
            "shrinks_in_every_fold": bool((shrink > 0).all()),
            "credible_in_every_fold": bool((shrink >= MIN_SHRINK_PCT).all()), "held_out": T > 1,
            "range": {p: [float(cand.grid[:, k].min()), float(cand.grid[:, k].max())] for k, p in enumerate(cand.params)},
            "at_edge": edge_flags(cand, folds), "folds": folds}


def _effect_grid(targets: list[TrialTarget], i: int, effect: Effect) -> None:
    """The first grid ``widened`` solves for ``effect`` on trial ``i`` (a task run ahead)."""
    cand = _single(effect, targets)
    cand.simulate(i, cand.grid)


def where(targets: list[TrialTarget], base_sims: list[Simulation], bands: list[dict] | None) -> list[dict]:
    """Gap metrics per trial and joint, significant phases across trials, band containment."""
    out = []
    if targets[0].emg is not None:
        for t, sim in zip(targets, base_sims):
            mapped = np.nonzero(~np.isnan(t.emg[0]))[0]
            for m in mapped:
                ok = t.scored
                diff = sim.activations[0, ok, m] - t.emg[ok, m]
                out.append({"trial": t.ctx.trial.name, "joint": t.ctx.trial.muscles[m], "metric": "activation_rmse",
                            "value": float(np.sqrt(np.mean(diff ** 2))), "phase_pct": [0, 100]})
        return out
    for k, (t, sim) in enumerate(zip(targets, base_sims)):
        for kind, meas in t.loads.items():
            ok = t.scored & ~np.isnan(meas)
            m = gap_metrics(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_cycle[ok], t.grf[ok])
            name = t.ctx.trial.name
            # every validation metric (metrics.VALIDATION_METRICS; helper "paper", issue 25)
            for metric, value in m["validation"].items():
                out.append({"trial": name, "joint": kind, "metric": metric, "value": value,
                            "phase_pct": None if metric.startswith("peak") else [0, 100]})
            # [medial] the gap per phase of stance, per measured kind (total knee and compartments)
            for phase, g in phase_gaps(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_stance[ok]).items():
                out.append({"trial": name, "joint": kind, "metric": "mean_gap_bw", "value": g["mean_gap_bw"], "phase_pct": phase})
            if bands:
                contained = band_containment(meas[ok], bands[k][kind][0][ok], bands[k][kind][1][ok], t.pct_stance[ok])
                for phase, frac in contained.items():
                    out.append({"trial": name, "joint": kind, "metric": "inside_band_fraction", "value": frac,
                                "phase_pct": phase})
    for kind in targets[0].loads:
        gaps = []
        for t, sim in zip(targets, base_sims):
            ok = t.scored & ~np.isnan(t.loads[kind])
            pct = t.pct_stance[ok]
            gaps.append(np.interp(np.linspace(0, 100, 101), pct, (sim.loads[kind][0, ok] - t.loads[kind][ok]) / t.bw))
        for ph in significant_phases(np.array(gaps)):
            out.append({"trial": "all", "joint": kind, "metric": "significant_gap_bw", "value": ph["mean_gap"],
                        "phase_pct": [ph["from_pct"], ph["to_pct"]]})
    return out


def held_out_metrics(best: dict, effects: list[Effect], targets: list[TrialTarget], base_sims) -> list[dict]:
    """RMSE (% BW), R^2 and peak errors of each held-out trial, plain model vs the best effect
    fitted without that trial."""
    effect = next(e for e in effects if e.name == best["effect"])
    out = []
    for fold in best["folds"]:
        t = targets[fold["held_out"]]
        value = np.array([fold["params"][0]])
        after = effect.simulate(t.ctx, value.astype(int) if effect.discrete and effect.name == "coordination" else value)
        row = {"trial": t.ctx.trial.name, "effect": effect.name, "params": fold["params"]}
        for label, sim in (("before", base_sims[fold["held_out"]]), ("after", after)):
            row[label] = {}
            for kind, meas in t.loads.items():
                ok = t.scored & ~np.isnan(meas)
                row[label][kind] = gap_metrics(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_cycle[ok], t.grf[ok])
        out.append(row)
    return out


def _replicates(widths: list[int], n: int, seed: int) -> list[list[tuple[int, np.ndarray]]]:
    """``n`` bootstrap replicates: trials drawn with replacement (when there are several), and in
    each drawn trial blocks of a tenth of its frames drawn with replacement."""
    rng = np.random.default_rng(seed)
    T = len(widths)
    out = []
    for _ in range(n):
        trials = rng.integers(0, T, T) if T > 1 else np.zeros(1, int)
        rep = []
        for t in trials:
            F = widths[t]
            L = max(1, F // 10)
            starts = rng.integers(0, F - L + 1, int(np.ceil(F / L)))
            rep.append((int(t), (starts[:, None] + np.arange(L)[None]).ravel()[:F]))
        out.append(rep)
    return out


def bootstrap_gaps(errors: list[np.ndarray], reps) -> np.ndarray:
    """(B,) gap of one effect refitted on its grid in each replicate: min over the grid of the mean
    over drawn trials of the RMS error over drawn frames."""
    return bootstrap_gaps_many({"": errors}, reps)[""]


def bootstrap_gaps_many(errors: dict[str, list[np.ndarray]], reps) -> dict[str, np.ndarray]:
    """``bootstrap_gaps`` of every effect at once: per trial the grids of all effects stacked
    ((sum G, F), one row per grid point), so each replicate draws its frames once for all of them.
    Row by row the same reductions as one effect alone, so the gaps are the same numbers; except
    that numpy sums a single row in another order than rows of a block, so one-point grids are
    done alone."""
    alone = [n for n in errors if errors[n][0].shape[0] == 1]
    out = {n: _bootstrap_block({n: errors[n]}, reps)[n] for n in alone}
    out.update(_bootstrap_block({n: e for n, e in errors.items() if n not in alone}, reps))
    return {n: out[n] for n in errors}


def _bootstrap_block(errors: dict[str, list[np.ndarray]], reps) -> dict[str, np.ndarray]:
    if not errors:
        return {}
    names = list(errors)
    sizes = [errors[n][0].shape[0] for n in names]
    ends = np.cumsum(sizes)
    stacked = [np.concatenate([errors[n][t] for n in names]) for t in range(len(errors[names[0]]))]
    out = np.empty((len(names), len(reps)))
    for b, rep in enumerate(reps):
        g = np.mean([np.sqrt(np.nanmean(stacked[t][:, idx], axis=1)) for t, idx in rep], axis=0)  # (sum G,)
        out[:, b] = [np.nanmin(part) for part in np.split(g, ends[:-1])]
    return dict(zip(names, out))


def support(gaps: dict[str, np.ndarray], base: np.ndarray) -> dict[str, dict]:
    """Share of replicates each effect has the smallest gap (ties within 1e-12 shared), and the
    5-95 % interval of its in-sample shrink."""
    names = list(gaps)
    G = np.stack([gaps[n] for n in names])  # (E, B)
    best = G.min(axis=0)
    winners = np.abs(G - best[None]) <= 1e-12
    share = (winners / winners.sum(axis=0, keepdims=True)).mean(axis=1)
    if not np.any(base > 0):  # a perfect baseline: no shrink to speak of
        return {n: {"support": float(share[k]), "shrink_pct_ci": [None, None]} for k, n in enumerate(names)}
    shrink = (base[None] - G) / np.where(base > 0, base, np.nan)[None] * 100.0
    return {n: {"support": float(share[k]), "shrink_pct_ci": [float(np.nanpercentile(shrink[k], 5)),
                                                              float(np.nanpercentile(shrink[k], 95))]}
            for k, n in enumerate(names)}


def credible(r: dict) -> bool:
    return r["shrink_pct"] >= MIN_SHRINK_PCT and r["shrinks_in_every_fold"]


def indistinguishable(top: str, other: str, full_gap: dict[str, float], gaps: dict[str, np.ndarray]) -> float | None:
    """The share of paired replicates in which ``other`` is within TIE_BW of ``top`` or better
    (returned when the pair is indistinguishable by the decision rule, else None)."""
    share = float(np.mean(gaps[other] <= gaps[top] + TIE_BW))
    if abs(full_gap[top] - full_gap[other]) <= TIE_BW or share >= TIE_SUPPORT:
        return share
    return None


def decide(singles: list[dict], noisy: bool, full_gap: dict[str, float], gaps: dict[str, np.ndarray]) -> dict:
    """The verdict by the module's decision rule (``singles`` sorted by mean held-out shrink)."""
    ok = [r for r in singles if credible(r)]
    if noisy or not ok:
        return {"verdict": "none", "verdict_effects": [], "identifiable": True, "ties": {}}
    top = ok[0]["effect"]
    ties = {}
    for r in ok[1:]:
        share = indistinguishable(top, r["effect"], full_gap, gaps)
        if share is not None:
            ties[r["effect"]] = share
    return {"verdict": top, "verdict_effects": [top, *ties], "identifiable": not ties, "ties": ties}


def verdict_text(d: dict, measured: list[str]) -> str:
    if d["verdict"] == "none":
        return "none: no effect shrinks the gap credibly"
    if d["identifiable"]:
        return f"{d['verdict']} (identifiable: no other credible effect explains the data as well)"
    return (f"{' or '.join(d['verdict_effects'])}: these explain the measured {', '.join(measured)} equally well "
            "(indistinguishable on the measured quantities; more measurements are needed to tell them apart)")


def gap_curves(targets: list[TrialTarget], base_sims: list[Simulation]) -> dict:
    """Per measured joint the gap (simulated - measured, BW) on 0-100 % stance (101 points): per
    trial and the mean, for the figure that localises it."""
    if targets[0].emg is not None:
        return {}
    pct = np.linspace(0, 100, 101)
    out = {}
    for kind in targets[0].loads:
        rows = []
        for t, sim in zip(targets, base_sims):
            ok = t.scored & ~np.isnan(t.loads[kind])
            rows.append(np.interp(pct, t.pct_stance[ok], (sim.loads[kind][0, ok] - t.loads[kind][ok]) / t.bw))
        rows = np.array(rows)
        out[kind] = {"pct_stance": pct.tolist(), "per_trial": rows.round(4).tolist(), "mean": rows.mean(axis=0).round(4).tolist()}
    return out


def sparse_strength(targets: list[TrialTarget], base: list[float], max_muscles: int = 3, min_gain: float = 0.05,
                    grid: np.ndarray | None = None) -> dict:
    """Which muscles must change: a greedy sparse per-muscle strength fit (in-sample, all trials).

    Each step tries every analysed-leg muscle not chosen yet at every grid factor, keeps the
    (muscle, factor) that lowers the summed gap most, and stops after ``max_muscles`` or when a step
    gains less than ``min_gain`` of the gap before. Factors on the grid edge are flagged."""
    from .effects import simulate_weights

    grid = np.linspace(0.3, 2.0, 18) if grid is None else grid
    t0 = targets[0].ctx.trial
    pool = [m for m in t0.muscles if m.endswith("_" + t0.leg) and all(m in t.ctx.trial.muscles for t in targets)]
    chosen: dict[str, float] = {}
    total = float(np.sum(base))
    steps = []
    while len(chosen) < max_muscles:
        cands = [(m, v) for m in pool if m not in chosen for v in grid]
        loss = np.zeros(len(cands))
        for t in targets:
            tr = t.ctx.trial
            idx = {m: k for k, m in enumerate(tr.muscles)}
            S = np.ones((len(cands), tr.n_muscles))
            for m, v in chosen.items():
                S[:, idx[m]] = v
            for k, (m, v) in enumerate(cands):
                S[k, idx[m]] = v
            loss += t.loss(simulate_weights(tr, np.ones_like(S), t.ctx.bounds, strength=S))
        k = int(np.argmin(loss))
        if total - loss[k] < min_gain * float(np.sum(base)):
            break
        m, v = cands[k]
        chosen[m] = float(v)
        total = float(loss[k])
        steps.append({"muscle": m, "factor": float(v), "gap_after": total / len(targets),
                      "at_edge": "low" if v <= grid[0] else ("high" if v >= grid[-1] else None)})
    return {"muscles": chosen, "gap_before": float(np.mean(base)), "gap_after": total / len(targets),
            "shrink_pct": (1 - total / float(np.sum(base))) * 100 if np.sum(base) > 0 else 0.0,
            "steps": steps, "in_sample": True, "grid": [float(grid[0]), float(grid[-1]), int(grid.size)]}


def _compact(r: dict) -> dict:
    return {k: r.get(k) for k in ("effect", "kind", "params", "shrink_pct", "support", "shrink_pct_ci", "at_edge",
                                  "gap_before", "gap_after")}


def diagnose(targets: list[TrialTarget], effects: list[Effect], pairs: int = 3, bands: list[dict] | None = None,
             log=None, sparse: bool = False, bootstrap: int = BOOTSTRAP, seed: int = 0, workers: int | None = None) -> dict:
    """``pairs``: the pair search's seeds (at most ``pairs.SEEDS``; 0: no pair search);
    ``workers``: processes that run the solves ahead (``prefetch``; default one per core, 1: none);
    the result is the same whatever their number."""
    with Prefetch(targets, default_workers() if workers is None else workers) as ahead:
        return _diagnose(targets, effects, pairs, bands, log, sparse, bootstrap, seed, ahead)


def _diagnose(targets, effects, pairs, bands, log, sparse, bootstrap, seed, ahead: Prefetch) -> dict:
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    neutral = effects[0].neutral
    base_sims = [effects[0].simulate(t.ctx, np.array([neutral])) for t in targets]
    base = [float(t.loss(sim)[0]) for t, sim in zip(targets, base_sims)]
    log(f"base gap per trial: {', '.join(f'{b:.3f}' for b in base)}")
    sparse = sparse and targets[0].emg is None
    sparse_ahead = ahead.value(sparse_strength, base) if sparse else None  # the longest task: first
    for eff in effects:
        if not eff.needs_variant:  # a variant is prepared (OpenSim) once, in this process
            ahead.solves(eff.name, _effect_grid, eff)
    ranking, used, errors = [], [], {}
    for eff in effects:
        t1 = time.perf_counter()
        ahead.wait(eff.name)
        eff, cand, losses, errs = widened(eff, targets)
        res = fit_candidate(cand, targets, base, losses)
        res["kind"] = eff.kind
        ranking.append(res)
        used.append(eff)
        errors[eff.name] = errs
        log(f"{eff.name:28s} shrink {res['shrink_pct']:6.1f} %  ({time.perf_counter() - t1:.1f} s)")
    singles = sorted(ranking, key=lambda r: -r["shrink_pct"])
    reps = _replicates([e.shape[1] for e in errors[used[0].name]], bootstrap, seed)
    base_errors = [t.frame_errors(s) for t, s in zip(targets, base_sims)]
    gaps = bootstrap_gaps_many(errors, reps)
    sup = support(gaps, bootstrap_gaps(base_errors, reps))
    full_gap = {r["effect"]: r["gap_after"] for r in ranking}
    for r in ranking:
        r.update(sup[r["effect"]])
    ranking.sort(key=lambda r: -r["shrink_pct"])
    single_best = singles[0]
    noisy = np.mean(base) < NOISE_FLOOR_BW and targets[0].emg is None
    d = decide(singles, noisy, full_gap, gaps)
    measured = list(targets[0].loads) if targets[0].emg is None else ["EMG"]
    verdict_row = next((r for r in singles if r["effect"] == d["verdict"]), None)
    physical = [r for r in singles if r["kind"] == "physical"]
    objective = [r for r in singles if r["kind"] == "objective"]
    held_out = {}
    if targets[0].emg is None:
        for label, row in (("best", single_best), ("best_physical", physical[0] if physical else None),
                           ("best_objective", objective[0] if objective else None)):
            if row is not None:
                held_out[label] = held_out_metrics(row, used, targets, base_sims)
    out = {"held_out_metrics": held_out.get("best", []),
           "held_out_best_physical": held_out.get("best_physical", []),
           "held_out_best_objective": held_out.get("best_objective", []),
           "gap_metric": "activation RMSE over EMG-mapped muscles" if targets[0].emg is not None
           else f"RMSE in BW, mean over {', '.join(targets[0].loads)}",
           "trials": [t.ctx.trial.name for t in targets], "gap_before_per_trial": base,
           "where": where(targets, base_sims, bands), "gap_curves": gap_curves(targets, base_sims),
           "ranking": ranking, "verdict": d["verdict"],
           "verdict_params": verdict_row["params"] if verdict_row else {},
           "verdict_effects": d["verdict_effects"], "identifiable": d["identifiable"],
           "indistinguishable_support": d["ties"], "verdict_text": verdict_text(d, measured),
           "verdict_at_edge": verdict_row["at_edge"] if verdict_row else {},
           "ranking_physical": [_compact(r) for r in physical], "ranking_objective": [_compact(r) for r in objective],
           "noise_floor_bw": NOISE_FLOOR_BW, "min_shrink_pct": MIN_SHRINK_PCT,
           "decision_rule": {"tie_bw": TIE_BW, "tie_support": TIE_SUPPORT, "bootstrap": bootstrap, "seed": seed}}
    # --- pair hook (diagnosis.pairs): two effects at once by greedy forward selection, held-out; a
    # pair that beats the best single effect by the stated margin replaces the single verdict
    if pairs and len(used) > 1:
        from .pairs import SEEDS, pair_verdict, search_pairs

        out["pair_search"] = search_pairs(targets, used, errors, base_errors, seeds=min(pairs, SEEDS), log=log,
                                          ahead=ahead)
        won = pair_verdict(out["pair_search"], noisy)
        out["single_verdict"] = {k: out[k] for k in ("verdict", "verdict_effects", "identifiable", "verdict_text")}
        if won:
            out.update(won)
    # --- end pair hook
    if sparse:
        out["sparse_strength"] = sparse_ahead.result() if sparse_ahead else sparse_strength(targets, base)
        log(f"sparse strength: {out['sparse_strength']['muscles']} shrink {out['sparse_strength']['shrink_pct']:.1f} %")
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out
