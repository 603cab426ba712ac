"""Two effects at once: greedy forward selection over the effect library, scored on held-out data.

Real gaps are rarely one effect. Fitting every pair of a library of E effects is E^2/2 joint fits;
the search here fits about (``SEEDS`` + ``SWAPS``) E of them:

1. *Singles.* Every effect's held-out gap from the grid the engine fitted it on; the ``REFINE``
   best pairable ones zoomed like the pairs (step 4), so a pair never meets a coarser single.
2. *Forward step.* Each of the ``SEEDS`` best pairable singles (a strength group nested in a better
   seed skipped: ``distinct_seeds``) is joined with every other pairable
   effect and the two are fitted jointly on the product of their coarse axes: ``COARSE`` values over
   each range plus its neutral value (one batched solve per trial where both effects batch). With
   the neutral value a pair's grid holds each member alone, so on the coarse grid no pair loses to
   a single it contains, and a pair whose members are the planted ones at 0.6-0.8 is not pushed
   off its best point by a partner forced 15 % away from neutral.
3. *Swap step.* After the zoom (step 4), with one member of the best pair kept, the other is
   replaced by every pairable effect (the best single need not be in the planted pair: a group
   overlapping both planted groups can beat each alone), and the new pairs are zoomed with the
   rest; for every member of the ``KEEP_TOP`` best pairs, repeated while one of them has a member
   no pass has kept yet, at most ``SWAPS`` times
   (one pass left GC5's knee-crossing + hip-extensor case at knee flexors + hip extensors).
4. *Zoom.* Successive halving (``halving``): every searched pair is refitted once on a 5 x 5
   grid around its best point (step halved; the coarse grid alone cannot rank pairs: a strength
   factor 0.075 off moves the loads more than a wrong pair does), the better half of them once
   more, half of those once more, and so on down to the ``REFINE`` best, refitted until the step
   is below ``MIN_STEP`` of the range (TD05's planted knee-crossing 0.8 + hip-extensor 0.6 pair,
   held out: 0.127 BW on the coarse grid, 0.062 after one round, 0.025 after two, 0.011 at the end).

Fitting. The fits of one step (the forward step's or a swap pass's new pairs, each a coarse grid
and one zoom round; one halving round's zooms) are independent and all known before any is
scored: the engine's workers fit them at the same time (``prefetch.Prefetch.map``; the refined
singles of step 1 alongside the whole search), each fit's batches exactly the ones fitted here one
after the other, so the search is the same bit for bit whatever the number of workers.

Held-out scoring. With several trials: leave one trial out. With one trial: leave one of
``FRAME_FOLDS`` contiguous blocks of its scored frames out. In each fold the grid point with the
smallest gap on the calibration part is scored on the held-out part; a candidate's gap is the mean
over folds. The gap of a part is the mean over its trials of the RMS over its frames of the frame
error (``TrialTarget.frame_errors``: mean over the measured joints of ((sim - meas) / BW)^2), the
same for singles and pairs, so they compare on equal terms.

Pairable: muscle-group strength, passive force, the cost exponent and the contact-force penalty
(strength factors of two groups multiply where the groups share muscles). Two objective changes
together are not paired; neither are two strength groups with the same muscles (no data can tell
them apart), the Monte Carlo coordination (a sample index, no parameter to refine) or the effects
that need their own prepare (tendon) or EMG.

Complexity rule. The pair replaces the single-effect verdict when (a) the gap before is above the
engine's noise floor, (b) the pair shrinks the held-out gap by at least the engine's
``MIN_SHRINK_PCT`` on average and in every fold, and (c) its held-out gap is below the best
single's by at least ``MARGIN_PCT`` % of the gap before. (c) is the price of the second parameter:
on the withheld benchmark's single-effect cases the best pair's held-out gain over the planted
single was at most a few % of the gap before (the second parameter fits leftover solver
differences), on its two-effect cases it was tens of %.

Separation. Every other searched pair that also passes the rule and whose held-out gap is within
the engine's ``TIE_BW`` of the winner's is reported with it: the data cannot separate them
(``identifiable = false``), and the verdict names the members of them all.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from ..errors import SolveError
from ..solve import ContactTerm
from .effects import CostExponent, Effect, JcfPenalty, PassiveForce, Simulation, Strength, TrialContext, simulate_weights
from .prefetch import Prefetch
from .target import MIN_SHRINK_PCT, NOISE_FLOOR_BW, TIE_BW, TrialTarget

MARGIN_PCT = 10.0
SEEDS = 3
SWAPS = 4  # swap passes at most (they stop when every member of the KEEP_TOP best pairs has been kept once)
KEEP_TOP = 3
COARSE = 5
ZOOM = 5
REFINE = 2
MIN_STEP = 0.02
FRAME_FOLDS = 5
PAIRABLE = (Strength, PassiveForce, CostExponent, JcfPenalty)

Part = list[tuple[int, np.ndarray]]  # (trial index, indices into its scored frames)


def folds(targets: list[TrialTarget]) -> list[tuple[Part, Part]]:
    """(calibration, held-out) parts: leave one trial out, or with one trial one block of frames."""
    n = [int(np.count_nonzero(t.scored)) for t in targets]
    if len(targets) > 1:
        return [([(i, np.arange(n[i])) for i in range(len(targets)) if i != h], [(h, np.arange(n[h]))])
                for h in range(len(targets))]
    blocks = [b for b in np.array_split(np.arange(n[0]), min(FRAME_FOLDS, n[0])) if b.size]
    return [([(0, np.concatenate([b for j, b in enumerate(blocks) if j != k]))], [(0, blocks[k])])
            for k in range(len(blocks))]


def part_gap(errors: list[np.ndarray], part: Part) -> np.ndarray:
    """(G,) gap of every grid point on one part (``errors``: per trial (G, F_scored) frame errors)."""
    return np.mean([np.sqrt(np.nanmean(errors[t][:, idx], axis=1)) for t, idx in part], axis=0)


def held_out(errors: list[np.ndarray], fl: list[tuple[Part, Part]]) -> tuple[list[int], np.ndarray]:
    """Per fold the grid point fitted on the calibration part and its gap on the held-out part."""
    picks = [int(np.nanargmin(part_gap(errors, cal))) for cal, _ in fl]
    return picks, np.array([float(part_gap(errors, held)[g]) for g, (_, held) in zip(picks, fl)])


def simulate_joint(effects: tuple[Effect, ...], ctx: TrialContext, values: np.ndarray) -> Simulation:
    """Loads and activations with every effect applied at once for (G, k) ``values``: strength
    factors multiply, the exponent is batched, the passive-force scale and the penalty's alpha are
    solved one value at a time (each distinct combination one batched solve)."""
    t = ctx.trial
    G = values.shape[0]
    strength = np.ones((G, t.n_muscles))
    exponent = None
    loose = []  # (column, effect) of the effects that need their own solve per value
    for col, e in enumerate(effects):
        if isinstance(e, Strength):
            strength = strength * e.factors(t, values[:, col])
        elif isinstance(e, CostExponent):
            exponent = values[:, col]
        elif isinstance(e, (PassiveForce, JcfPenalty)):
            loose.append((col, e))
        else:
            raise ValueError(f"effect {e.name!r} cannot be fitted jointly")
    keys = values[:, [c for c, _ in loose]] if loose else np.zeros((G, 1))
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    loads, acts = None, None
    for u, key in enumerate(uniq):
        rows = np.nonzero(inv == u)[0]
        trial, kw = t, {}
        for (_, e), x in zip(loose, key):
            if isinstance(e, PassiveForce):
                trial = dataclasses.replace(trial, passive_force=trial.passive_force * x)
            else:
                kw["contact"] = ContactTerm(ctx.joints["knee"], "squared", float(x))
        sim = _solve_rows(trial, ctx.bounds, strength[rows], None if exponent is None else exponent[rows], kw)
        if loads is None:
            loads = {k: np.empty((G, v.shape[1])) for k, v in sim.loads.items()}
            acts = np.empty((G, *sim.activations.shape[1:]))
        for k, v in sim.loads.items():
            loads[k][rows] = v
        acts[rows] = sim.activations
    return Simulation(loads, acts)


def _solve_rows(trial, bounds, strength: np.ndarray, exponent: np.ndarray | None, kw: dict) -> Simulation:
    """One batched solve; when it fails (the cost exponent's IRLS not converging at a grid corner:
    Uhlrich, strength with p near 4), each row alone, and a row that fails alone is NaN (a grid
    point the fit cannot pick: ``part_gap`` is NaN there, ``nanargmin`` skips it)."""
    ones = np.ones_like(strength)
    try:
        return simulate_weights(trial, ones, bounds, strength=strength, exponent=exponent, **kw)
    except SolveError:
        pass
    parts: list[Simulation | None] = []
    for r in range(strength.shape[0]):
        try:
            parts.append(simulate_weights(trial, ones[r:r + 1], bounds, strength=strength[r:r + 1],
                                          exponent=None if exponent is None else exponent[r:r + 1], **kw))
        except SolveError:
            parts.append(None)
    shape = next((p for p in parts if p is not None), None) or simulate_weights(trial, ones[:1], bounds, **kw)
    nan = Simulation({k: np.full_like(v, np.nan) for k, v in shape.loads.items()}, np.full_like(shape.activations, np.nan))
    return Simulation({k: np.concatenate([(p or nan).loads[k] for p in parts]) for k in shape.loads},
                      np.concatenate([(p or nan).activations for p in parts]))


@dataclass
class Fit:
    """One effect or a pair on the union of the grids it was simulated on, with its held-out score."""

    effects: tuple[Effect, ...]
    grid: np.ndarray  # (G, k)
    errors: list[np.ndarray]  # per trial (G, F_scored)
    fold_gaps: np.ndarray | None = None
    picks: list[int] | None = None
    zoomed: bool = False
    steps: list[float] | None = None  # the grid's current step per parameter (None: the coarse grid's)

    @property
    def name(self) -> str:
        return " + ".join(e.name for e in self.effects)

    @property
    def gap(self) -> float:
        return float(self.fold_gaps.mean())

    def score(self, fl) -> Fit:
        self.picks, self.fold_gaps = held_out(self.errors, fl)
        return self

    def best_point(self) -> int:
        """The grid point with the smallest gap on all the data."""
        return int(np.nanargmin(part_gap(self.errors, [(i, np.arange(e.shape[1])) for i, e in enumerate(self.errors)])))

    def params(self, g: int | None = None) -> dict[str, float]:
        g = self.best_point() if g is None else g
        return {f"{e.name}.{e.parameter}": float(self.grid[g, k]) for k, e in enumerate(self.effects)}


def _simulate(effects, targets, grid) -> list[np.ndarray]:
    return [t.frame_errors(simulate_joint(effects, t.ctx, grid)) for t in targets]


def coarse_axis(e: Effect) -> np.ndarray:
    """COARSE values over the effect's range and its neutral value: with the neutral value in both
    axes a pair's grid holds each member alone (the other one off), so a pair is never ranked
    below a single it contains for want of a grid point, and a group that overlaps a planted one
    can be switched off in favour of its partner."""
    axis = np.linspace(e.low, e.high, COARSE)
    return np.union1d(axis, [e.neutral]) if e.low <= e.neutral <= e.high else axis


def fit_pair(a: Effect, b: Effect, targets: list[TrialTarget], fl) -> Fit:
    """The pair on the product of both coarse axes, scored held-out; zoom steps from the
    COARSE spacing (the neutral value is an extra point, not a finer grid)."""
    grid = np.array([(x, y) for x in coarse_axis(a) for y in coarse_axis(b)])
    steps = [(e.high - e.low) / (COARSE - 1) for e in (a, b)]
    return Fit((a, b), grid, _simulate((a, b), targets, grid), steps=steps).score(fl)


def zoom(fit: Fit, targets: list[TrialTarget], fl, rounds: int = 99) -> Fit:
    """Refit around the best point, halving the grid's step each round (at most ``rounds``) until it
    is below MIN_STEP of the range; the new points join the grid (the held-out fits choose from all
    of them). Singles are zoomed too, so that a pair is never compared with a coarser single."""
    ranges = [(e.low, e.high) for e in fit.effects]
    if fit.steps is None:
        fit.steps = [float(np.min(np.diff(np.unique(fit.grid[:, k])))) for k in range(len(ranges))]
    while rounds > 0 and any(s / (hi - lo) >= MIN_STEP for s, (lo, hi) in zip(fit.steps, ranges) if hi > lo):
        centre = fit.grid[fit.best_point()]
        axes = [np.unique(np.clip(np.linspace(c - s, c + s, ZOOM), lo, hi)) for c, s, (lo, hi) in zip(centre, fit.steps, ranges)]
        grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(axes), -1).T
        errs = _simulate(fit.effects, targets, grid)
        fit.grid = np.concatenate([fit.grid, grid])
        fit.errors = [np.concatenate([old, new]) for old, new in zip(fit.errors, errs)]
        fit.steps = [2 * s / (ZOOM - 1) for s in fit.steps]
        rounds -= 1
    fit.zoomed = True
    return fit.score(fl)


def pairable(a: Effect, b: Effect, trial) -> bool:
    if a.name == b.name or (a.kind == b.kind == "objective"):
        return False
    if isinstance(a, Strength) and isinstance(b, Strength):  # the same muscles under two names
        one = np.ones(1)
        return not np.array_equal(a.factors(trial, one * 0.5), b.factors(trial, one * 0.5))
    return True


def search_pairs(targets: list[TrialTarget], effects: list[Effect], single_errors: dict[str, list[np.ndarray]],
                 base_errors: list[np.ndarray], seeds: int = SEEDS, log=None, ahead: Prefetch | None = None) -> dict:
    """The forward selection of the module docstring. ``single_errors``: per effect name the engine's
    per-trial (G, F_scored) frame errors over its grid; ``base_errors``: the same for the plain model;
    ``ahead``: the engine's workers, which fit each step's independent fits at the same time
    (``Prefetch.map``; None: one after the other here). The result is the same whatever their number."""
    log = log or (lambda msg: None)
    ahead = Prefetch(targets, 1) if ahead is None else ahead
    run = ahead.map
    t0 = time.perf_counter()
    fl = folds(targets)
    base_folds = np.array([float(part_gap(base_errors, held)[0]) for _, held in fl])
    singles = {name: held_out(errs, fl)[1] for name, errs in single_errors.items()}
    pool = sorted((e for e in effects if isinstance(e, PAIRABLE)), key=lambda e: singles[e.name].mean())
    # the engine's grid, exactly (``Effect.grid``), then zoomed like the pairs; the search does not
    # wait for them (its seeds and order are the engine's singles'), so they are zoomed alongside
    refine = [Fit((e,), e.grid(single_errors[e.name][0].shape[0])[:, None], list(single_errors[e.name])) for e in pool[:REFINE]]
    refining = [ahead.value(_zoomed, f, fl, 99) for f in refine]  # None: zoomed here, after the search
    trial = targets[0].ctx.trial
    fits: dict[frozenset, Fit] = {}

    def fit_new(candidates):
        new = {}  # the pairs not fitted yet, each once in the order first asked (a pair's axes keep that order)
        for a, b in candidates:
            key = frozenset((a.name, b.name))
            if key not in fits and key not in new and pairable(a, b, trial):
                new[key] = (a, b)
        # ranked after one zoom round (halving's first)
        fits.update(zip(new, run(_first_fit, [(a, b, fl) for a, b in new.values()], lambda a, b, _: _cost((a, b)))))

    def halve():
        # successive halving: a planted pair 0.075 off the coarse grid can rank below wrong pairs
        # there (GC5's knee-crossing 0.8 + hip-extensor 0.6: held out 0.132 BW at (0.725, 0.725),
        # the best single 0.088; one zoom round 0.057, to the end 0.007), so every pair had one
        # round when fitted; a fit already fine enough is only rescored
        widths = halving(len(fits))
        for k, width in enumerate(widths):
            if k == 0 and len(widths) > 1:
                continue  # that first round
            rounds = 99 if k == len(widths) - 1 else 1
            keys = [key for key, _ in sorted(fits.items(), key=lambda kv: kv[1].gap)[:width]]
            fits.update(zip(keys, run(_zoomed, [(fits[key], fl, rounds) for key in keys], lambda f, *_: _cost(f.effects))))

    seeded = distinct_seeds(pool, seeds, trial)
    swaps = forward_swap(pool, seeded, fit_new, fits, halve)
    single_fits = {f.effects[0].name: fut.result() if fut else _zoomed(targets, f, fl, 99) for f, fut in zip(refine, refining)}
    singles.update({name: f.fold_gaps for name, f in single_fits.items()})
    best_single = min(singles, key=lambda n: singles[n].mean())
    if not fits:
        return {"searched": 0, "pairs": [], "gap_before": float(base_folds.mean())}
    ranked = sorted(fits.values(), key=lambda f: f.gap)
    log(f"pair search: {len(fits)} pairs of {len(pool)} pairable effects, best {ranked[0].name} "
        f"gap {ranked[0].gap:.4f} BW (best single {best_single} {singles[best_single].mean():.4f})")
    return {"folds": "leave one trial out" if len(targets) > 1 else f"leave one of {len(fl)} blocks of frames out",
            "gap_before": float(base_folds.mean()), "gap_before_folds": base_folds.tolist(),
            "best_single": best_single, "best_single_gap": float(singles[best_single].mean()),
            "best_single_folds": singles[best_single].tolist(),
            "best_single_params": single_fits[best_single].params() if best_single in single_fits else None,
            "searched": len(fits), "seeds": [e.name for e in seeded], "swap_passes": swaps, "pairable": len(pool), "library": len(effects),
            "pairs": [_row(f, fl, base_folds) for f in ranked[:10]], "seconds": round(time.perf_counter() - t0, 1)}


def _cost(effects: tuple[Effect, ...]) -> int:
    """A fit's rough duration relative to a pair of strength groups (one batched solve of its grid):
    the cost exponent's reweighted QPs about ten such solves, the passive force and the penalty
    one solve per value. Only the order the workers take the fits in, never their numbers."""
    return (10 if any(isinstance(e, CostExponent) for e in effects) else 1) * \
        (3 if any(isinstance(e, (PassiveForce, JcfPenalty)) for e in effects) else 1)


def _first_fit(targets: list[TrialTarget], a: Effect, b: Effect, fl) -> Fit:
    """A new pair's coarse grid and one zoom round (a task of ``Prefetch.map``)."""
    return zoom(fit_pair(a, b, targets, fl), targets, fl, rounds=1)


def _zoomed(targets: list[TrialTarget], fit: Fit, fl, rounds: int) -> Fit:
    """``zoom`` as a task of ``Prefetch.map``."""
    return zoom(fit, targets, fl, rounds)


def halving(n: int) -> list[int]:
    """How many of ``n`` ranked pairs each zoom round refits: all, then half of them (rounded up)
    round by round, and the last ``REFINE`` until the step is fine enough."""
    widths = [n]
    while widths[-1] > REFINE:
        widths.append(max(REFINE, -(-widths[-1] // 2)))
    return widths


def distinct_seeds(pool: list[Effect], n: int, trial) -> list[Effect]:
    """The ``n`` best pool effects (``pool`` in single order), skipping a strength group nested in
    an earlier seed (its muscles a subset or a superset of the seed's): a nested group is the same
    family at another grain, and its forward pairs repeat the seed's (triceps surae and the
    plantarflexors, hip flexors and iliopsoas)."""
    one = np.full(1, 0.5)
    members = {e.name: frozenset(np.flatnonzero(e.factors(trial, one)[0] != 1.0)) for e in pool if isinstance(e, Strength)}
    out: list[Effect] = []
    for e in pool:
        if len(out) == n:
            break
        m = members.get(e.name)
        if m is not None and any(s.name in members and (m <= members[s.name] or m >= members[s.name]) for s in out):
            continue
        out.append(e)
    return out


def forward_swap(pool: list[Effect], seeds: list[Effect], fit_new, fits: dict, halve=lambda: None,
                 top: int = KEEP_TOP) -> int:
    """Steps 2-4 of the module docstring: every seed joined with every pool effect and the pairs
    halved (``halve``: step 4); then, while the ``top`` best pairs have a member no pass has kept
    yet, a swap pass (those members kept, the other replaced by every pool effect) and the halving
    again, at most SWAPS passes. ``fit_new([(a, b), ...])`` fits the pairs into ``fits`` (each
    once), a step's pairs at once so that they can be fitted at the same time. One pass is not
    enough when the best single overlaps both planted groups (the first pass swaps in one planted
    group, the next swaps out the overlapping one), and the best pair after the halving need not be the best
    before it (on TD05 the halving's winner was knee flexors + hip extensors, whose hip extensors
    no pass had kept: the planted knee-crossing + hip-extensor pair was never tried), nor need
    its members lead to the planted pair (on GC5 the zoomed best was iliopsoas + hip adductors,
    with hip extensors in the pairs behind it). Returns the passes made."""
    fit_new([(a, b) for a in seeds for b in pool])
    if not fits:
        return 0
    halve()
    kept = {e.name for e in seeds}
    passes = 0
    while passes < SWAPS:
        best = sorted(fits.values(), key=lambda f: f.gap)[:top]
        fresh = list({e.name: e for f in best for e in f.effects if e.name not in kept}.values())
        if not fresh:
            break
        passes += 1
        kept.update(e.name for e in fresh)
        fit_new([(keep, c) for keep in fresh for c in pool])
        halve()
    return passes


def _row(f: Fit, fl, base_folds: np.ndarray) -> dict:
    shrink = (base_folds - f.fold_gaps) / np.where(base_folds > 0, base_folds, np.nan) * 100.0
    lo_hi = {f"{e.name}.{e.parameter}": [e.low, e.high] for e in f.effects}
    g = f.best_point()
    return {"effect": f.name, "effects": [e.name for e in f.effects], "kinds": [e.kind for e in f.effects],
            "params": f.params(g), "fold_params": [f.params(p) for p in f.picks],
            "gap_after": f.gap, "gap_after_folds": f.fold_gaps.tolist(),
            "shrink_pct": float(np.nanmean(shrink)), "shrinks_in_every_fold": bool(np.all(shrink > 0)),
            "range": lo_hi, "at_edge": {k: ("low" if v <= r[0] else "high" if v >= r[1] else None)
                                        for (k, v), r in zip(f.params(g).items(), lo_hi.values())},
            "zoomed": f.zoomed}


def passes(row: dict, found: dict) -> bool:
    """The complexity rule (module docstring) for one pair row of ``search_pairs``."""
    margin = MARGIN_PCT / 100.0 * found["gap_before"]
    return (row["shrink_pct"] >= MIN_SHRINK_PCT and row["shrinks_in_every_fold"]
            and found["best_single_gap"] - row["gap_after"] >= margin)


def pair_verdict(found: dict, noisy: bool) -> dict | None:
    """The pair verdict when a pair passes the complexity rule, else None (the single verdict stands)."""
    if noisy or found["gap_before"] < NOISE_FLOOR_BW or not found["pairs"]:
        return None
    top = found["pairs"][0]
    if not passes(top, found):
        return None
    ties = [r for r in found["pairs"][1:] if passes(r, found) and r["gap_after"] - top["gap_after"] <= TIE_BW]
    named = list(dict.fromkeys(e for r in (top, *ties) for e in r["effects"]))
    return {"verdict": top["effect"], "verdict_effects": named, "verdict_pairs": [top["effect"], *(r["effect"] for r in ties)],
            "identifiable": not ties, "indistinguishable_support": {r["effect"]: r["gap_after"] for r in ties},
            "verdict_params": top["params"], "verdict_at_edge": top["at_edge"],
            "verdict_text": pair_text(top, ties, found)}


def pair_text(top: dict, ties: list[dict], found: dict) -> str:
    gain = (found["best_single_gap"] - top["gap_after"]) / found["gap_before"] * 100.0
    head = (f"{top['effect']}: two effects together (held-out gap {top['gap_after']:.3f} BW against "
            f"{found['best_single_gap']:.3f} for the best single effect, {found['best_single']}: "
            f"{gain:.0f} % of the gap before, margin {MARGIN_PCT:.0f} %)")
    if not ties:
        return head
    return head + (f"; {', '.join(r['effect'] for r in ties)} explain the data as well (within {TIE_BW} BW held out): "
                   "the data cannot separate these pairs")
