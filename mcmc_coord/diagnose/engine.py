"""Fit every effect of the library on calibration trials, score it on held-out trials, rank.

For each effect the gap (mean over the measured joints of the RMSE in body weights over the
scored frames) is computed on a grid of parameter values for every trial, in one batched solve
per trial where the effect allows it. With several trials the fit is leave-one-trial-out: for
each held-out trial the parameter minimising the summed gap of the other trials is found (grid
minimum refined by a parabola through its neighbours, then simulated exactly), and the gap of the
held-out trial before and after is reported. Effects are ranked by the mean held-out shrink; the
best pairs of the top effects are fitted on a joint grid. The verdict is the top effect when it
shrinks the held-out gap by at least ``MIN_SHRINK_PCT`` in every fold and the gap before exceeds
the noise floor; otherwise ``none``. The diagnosis is never told which effect is present.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .effects import Effect, Simulation, TrialContext
from .gap import band_containment, gap_metrics, significant_phases

MIN_SHRINK_PCT = 30.0
NOISE_FLOOR_BW = 0.02
GRID = 25
GRID_SLOW = 9


@dataclass
class TrialTarget:
    """What one trial is scored against: measured loads (kind -> (F,) N, NaN where missing) or EMG
    activations ((F, M), NaN for unmapped muscles), over the scored frames."""

    ctx: TrialContext
    loads: dict[str, np.ndarray] = field(default_factory=dict)
    emg: np.ndarray | None = None
    scored: np.ndarray | None = None  # (F,) bool
    pct_cycle: np.ndarray | None = None
    pct_stance: np.ndarray | None = None

    @property
    def bw(self) -> float:
        return self.ctx.trial.body_weight_n

    def loss(self, sim: Simulation) -> np.ndarray:
        """(G,) gap for every simulated parameter value."""
        if self.emg is not None:
            mapped = ~np.isnan(self.emg[0])
            diff = sim.activations[:, self.scored][:, :, mapped] - self.emg[self.scored][:, mapped][None]
            return np.sqrt(np.mean(diff ** 2, axis=(1, 2)))
        out = []
        for kind, meas in self.loads.items():
            ok = self.scored & ~np.isnan(meas)
            out.append(np.sqrt(np.mean((sim.loads[kind][:, ok] - meas[ok][None]) ** 2, axis=1)) / self.bw)
        return np.mean(out, axis=0)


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


def fit_candidate(cand: Candidate, targets: list[TrialTarget], base: list[float]) -> dict:
    """Grid losses per trial, then leave-one-trial-out fits (in-sample with one trial)."""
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
            "shrinks_in_every_fold": bool((shrink > 0).all()), "held_out": T > 1, "folds": folds}


def _pair(a: Effect, b: Effect, targets: list[TrialTarget]) -> Candidate:
    ga, gb = a.grid(7), b.grid(7)
    grid = np.array([(x, y) for x in ga for y in gb])

    def simulate(i, values, a=a, b=b):
        ctx = targets[i].ctx
        t = ctx.trial
        kw = {}
        strength = np.ones((values.shape[0], t.n_muscles))
        for eff, col in ((a, 0), (b, 1)):
            if eff.parameter == "scale" and eff.name.startswith("strength:"):
                strength *= eff.factors(t, values[:, col])
            elif eff.name == "cost_exponent":
                kw["exponent"] = values[:, col]
        from .effects import _simulate_weights

        return _simulate_weights(t, np.ones((values.shape[0], t.n_muscles)), ctx.bounds, strength=strength, **kw)

    return Candidate(f"{a.name} + {b.name}", (f"{a.name}.{a.parameter}", f"{b.name}.{b.parameter}"), grid,
                     simulate, False, (a, b))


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
            m = gap_metrics(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_cycle[ok])
            name = t.ctx.trial.name
            out.append({"trial": name, "joint": kind, "metric": "rmse_pct_bw", "value": m["rmse_pct_bw"], "phase_pct": [0, 100]})
            out.append({"trial": name, "joint": kind, "metric": "r2", "value": m["r2"], "phase_pct": [0, 100]})
            for pk in m["peaks"]:
                out.append({"trial": name, "joint": kind, "metric": f"{pk['peak']}_magnitude_error_pct",
                            "value": pk["magnitude_error_pct"], "phase_pct": None})
                out.append({"trial": name, "joint": kind, "metric": f"{pk['peak']}_timing_error_pct_cycle",
                            "value": pk["timing_error_pct_cycle"], "phase_pct": None})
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
        after = effect.simulate(t.ctx, np.array([fold["params"][0]]))
        row = {"trial": t.ctx.trial.name, "effect": effect.name, "params": fold["params"]}
        for label, sim in (("before", base_sims[fold["held_out"]]), ("after", after)):
            row[label] = {}
            for kind, meas in t.loads.items():
                ok = t.scored & ~np.isnan(meas)
                row[label][kind] = gap_metrics(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_cycle[ok])
        out.append(row)
    return out


def diagnose(targets: list[TrialTarget], effects: list[Effect], pairs: int = 3, bands: list[dict] | None = None,
             log=None) -> dict:
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    neutral = effects[0].neutral
    base_sims = [effects[0].simulate(t.ctx, np.array([neutral])) for t in targets]
    base = [float(t.loss(sim)[0]) for t, sim in zip(targets, base_sims)]
    log(f"base gap per trial: {', '.join(f'{b:.3f}' for b in base)}")
    ranking = []
    for eff in effects:
        t1 = time.perf_counter()
        ranking.append(fit_candidate(_single(eff, targets), targets, base))
        log(f"{eff.name:28s} shrink {ranking[-1]['shrink_pct']:6.1f} %  ({time.perf_counter() - t1:.1f} s)")
    ranking.sort(key=lambda r: -r["shrink_pct"])
    pair_effects = [e for r in ranking for e in effects if e.name == r["effect"] and e.batched and not e.discrete
                    and e.name != "coordination"][:pairs]
    for i, a in enumerate(pair_effects):
        for b in pair_effects[i + 1:]:
            res = fit_candidate(_pair(a, b, targets), targets, base)
            res["pair"] = True
            ranking.append(res)
            log(f"{res['effect']:28s} shrink {res['shrink_pct']:6.1f} %")
    ranking.sort(key=lambda r: -r["shrink_pct"])
    best = ranking[0]
    single_best = next(r for r in ranking if not r.get("pair"))
    noisy = np.mean(base) < NOISE_FLOOR_BW and targets[0].emg is None
    credible = lambda r: r["shrink_pct"] >= MIN_SHRINK_PCT and r["shrinks_in_every_fold"]  # noqa: E731
    verdict = "none"
    if not noisy and credible(single_best):
        verdict = single_best["effect"]
    held_out = held_out_metrics(single_best, effects, targets, base_sims) if targets[0].emg is None else []
    return {"held_out_metrics": held_out,
            "gap_metric": "activation RMSE over EMG-mapped muscles" if targets[0].emg is not None
            else f"RMSE in BW, mean over {', '.join(targets[0].loads)}",
            "trials": [t.ctx.trial.name for t in targets], "gap_before_per_trial": base,
            "where": where(targets, base_sims, bands), "ranking": ranking, "verdict": verdict,
            "verdict_params": single_best["params"] if verdict != "none" else {},
            "best_pair": next((r for r in ranking if r.get("pair")), None) if best.get("pair") else None,
            "noise_floor_bw": NOISE_FLOOR_BW, "min_shrink_pct": MIN_SHRINK_PCT,
            "seconds": round(time.perf_counter() - t0, 1)}
