"""The pair search (diagnosis.pairs): two effects at once, found by greedy forward selection and
scored held-out, with the complexity rule that a pair must beat the best single effect by a margin.

Known answers on synthetic trials whose "measured" loads come from our own solver with two
strength groups changed at once (mechanics only; the withheld benchmark uses OpenSim's tools).
"""
import copy
import sys

import numpy as np
import pytest

from mcmc_coord.diagnosis import pairs as pairs_mod
from mcmc_coord.diagnosis.effects import PassiveForce, Strength, TrialContext
from mcmc_coord.diagnosis.engine import MIN_SHRINK_PCT, TrialTarget, diagnose
from mcmc_coord.diagnosis.pairs import folds, simulate_joint
from mcmc_coord.diagnosis.prefetch import Prefetch

from synthetic import synthetic_trial


def _group(name):
    return Strength(f"strength:{name}", "scale", 0.3, 2.0, 1.0, group=name)


KNEE, ANKLE, HIP_EXT, HIP_FLEX = (_group(g) for g in ("knee_crossing", "ankle_crossing", "hip_extensors", "hip_flexors"))
LIBRARY = [KNEE, ANKLE, HIP_EXT, HIP_FLEX]


def _targets(planted, values, seeds=(1, 2, 3)):
    out = []
    for seed in seeds:
        trial = synthetic_trial(frames=10, per_leg=6, seed=seed)
        trial.joints = ("hip_l", "knee_l", "ankle_l")
        trial.reaction_base = np.abs(trial.reaction_base[:, :1]).repeat(3, axis=1) + 500.0
        trial.reaction_map = 20 * np.abs(trial.reaction_map[:, :1]).repeat(3, axis=1)  # loads of BW size
        ctx = TrialContext(trial)
        sim = simulate_joint(planted, ctx, np.array([values], float))
        out.append(TrialTarget(ctx, loads={k: sim.loads[k][0] for k in ("hip", "knee", "ankle")},
                               scored=np.ones(trial.n_frames, bool), pct_cycle=np.linspace(0, 60, trial.n_frames),
                               pct_stance=np.linspace(0, 100, trial.n_frames)))
    return out


def test_joint_simulation_multiplies_strength_factors_of_shared_muscles():
    """Planted bug caught: the second group's factors replacing the first's on shared muscles."""
    t = _targets((KNEE,), [1.0], seeds=(1,))[0]
    both = simulate_joint((KNEE, HIP_EXT), t.ctx, np.array([[0.7, 0.6]]))
    tr = t.ctx.trial
    strength = KNEE.factors(tr, np.array([0.7])) * HIP_EXT.factors(tr, np.array([0.6]))
    assert np.any(np.isclose(strength, 0.42))  # the synthetic groups share a muscle
    from mcmc_coord.diagnosis.effects import simulate_weights

    ref = simulate_weights(tr, np.ones((1, tr.n_muscles)), None, strength=strength)
    for k in ref.loads:
        np.testing.assert_allclose(both.loads[k], ref.loads[k], rtol=1e-12)


def test_folds_leave_one_trial_or_one_block_of_frames_out():
    three = folds(_targets((KNEE,), [1.0]))
    assert [[i for i, _ in held] for _, held in three] == [[0], [1], [2]]
    assert all(h not in [i for i, _ in cal] for h, (cal, _) in enumerate(three))
    one = folds(_targets((KNEE,), [1.0], seeds=(1,)))
    held = np.concatenate([idx for _, part in one for _, idx in part])
    assert sorted(held.tolist()) == list(range(10))  # every frame held out exactly once
    assert all(np.intersect1d(cal[0][1], h[0][1]).size == 0 for cal, h in one)


def test_a_planted_pair_is_found_and_recovered_within_0p05():
    """Known answer: knee-crossing 0.7 and ankle-crossing 0.75 at once, three trials, leave one out.
    Planted bugs caught: a forward selection that stops after one effect (the verdict would be the
    single knee group), the margin rule inverted."""
    res = diagnose(_targets((KNEE, ANKLE), [0.7, 0.75]), LIBRARY, pairs=2, bootstrap=20)
    assert res["single_verdict"]["verdict"] != res["verdict"]
    assert res["verdict"] == "strength:knee_crossing + strength:ankle_crossing"
    assert res["verdict_effects"] == ["strength:knee_crossing", "strength:ankle_crossing"] and res["identifiable"]
    p = res["verdict_params"]
    assert abs(p["strength:knee_crossing.scale"] - 0.7) < 0.05 and abs(p["strength:ankle_crossing.scale"] - 0.75) < 0.05
    found = res["pair_search"]
    assert found["best_single_gap"] - found["pairs"][0]["gap_after"] >= pairs_mod.MARGIN_PCT / 100 * found["gap_before"]
    assert "two effects together" in res["verdict_text"]


def test_a_single_effect_keeps_its_single_verdict():
    """Complexity rule: with one planted effect the best pair (the planted group plus anything) fits
    at least as well in-sample but must not beat the single by the margin held out.
    Planted bug caught: the margin rule inverted (or dropped): the pair would win."""
    res = diagnose(_targets((KNEE,), [0.7]), LIBRARY, pairs=2, bootstrap=20)
    assert res["verdict"] == "strength:knee_crossing" and res["verdict_effects"] == ["strength:knee_crossing"]
    found = res["pair_search"]
    # the best pair is credible on its own (so only the margin keeps it out), but adds too little
    assert found["pairs"] and found["pairs"][0]["shrink_pct"] >= MIN_SHRINK_PCT and found["pairs"][0]["shrinks_in_every_fold"]
    assert found["best_single_gap"] - found["pairs"][0]["gap_after"] < pairs_mod.MARGIN_PCT / 100 * found["gap_before"]
    assert res["verdict_params"] == pytest.approx({"scale": 0.7}, abs=0.02)


def test_pairs_the_data_cannot_separate_are_named_together():
    """The same muscles under a second name in the library: both pairs fit equally, the verdict says
    so. Planted bug caught: ties dropped (an identifiable verdict that picks one name by order)."""
    alias = Strength("strength:alias_of_ankle", "scale", 0.3, 2.0, 1.0, group="ankle_crossing")
    res = diagnose(_targets((KNEE, ANKLE), [0.7, 0.75]), [*LIBRARY, alias], pairs=2, bootstrap=20)
    assert res["identifiable"] is False and len(res["verdict_pairs"]) == 2
    assert set(res["verdict_effects"]) == {"strength:knee_crossing", "strength:ankle_crossing", "strength:alias_of_ankle"}
    assert "cannot separate" in res["verdict_text"]


def test_the_coarse_pair_grid_holds_each_member_alone():
    """The neutral value is on both coarse axes: with one group changed (at a coarse value) the
    pair's grid reproduces it exactly with its partner off, so the coarse step never ranks the pair
    below the single it contains. Planted bug caught: the neutral value left out of the axes (the
    partner would be forced to 0.725 or 1.15 and the gap would stay well above zero)."""
    on_axis = float(pairs_mod.coarse_axis(KNEE)[1])  # 0.725
    targets = _targets((KNEE,), [on_axis])
    fit = pairs_mod.fit_pair(KNEE, ANKLE, targets, folds(targets))
    assert set(np.unique(fit.grid[:, 1])) >= {1.0}
    assert fit.params() == pytest.approx({"strength:knee_crossing.scale": on_axis, "strength:ankle_crossing.scale": 1.0})
    assert fit.gap < 1e-6
    # the zoom refines from the COARSE spacing, not from the gap between a coarse value and the neutral one
    assert fit.steps == pytest.approx([(KNEE.high - KNEE.low) / (pairs_mod.COARSE - 1)] * 2)


class _Scored:
    def __init__(self, a, b, gap):
        self.effects, self.gap = (a, b), gap


def _each(pair):
    """``forward_swap``'s step of fits from a one-pair ``pair(a, b)``."""
    return lambda pairs: [pair(a, b) for a, b in pairs]


def test_swap_passes_continue_until_the_best_pair_is_unchanged():
    """A best single that overlaps both planted groups: the forward step finds (A, C), the first
    swap pass (C, D), the second (D, E), the third nothing better. Planted bug caught: a single
    swap pass (the search would stop at (C, D))."""
    A, B, C, D, E = (_group(g) for g in ("a", "b", "c", "d", "e"))
    table = {frozenset(("a", "c")): 0.5, frozenset(("c", "d")): 0.3, frozenset(("d", "e")): 0.1}
    fits, tried = {}, []

    def pair(x, y):
        key = frozenset((x.group, y.group))
        if x is not y and key not in fits:
            tried.append(key)
            fits[key] = _Scored(x, y, table.get(key, 0.9))

    passes = pairs_mod.forward_swap([A, B, C, D, E], [A, B], _each(pair), fits, top=1)
    best = min(fits.values(), key=lambda f: f.gap)
    assert {e.group for e in best.effects} == {"d", "e"} and passes == 3
    assert len(tried) == len(set(tried)) == 10  # every pair fitted once; all ten of five effects here


def test_seeds_skip_groups_nested_in_a_better_seed():
    """A group whose muscles are a subset (or superset) of a better seed's is the same family at
    another grain: the next distinct effect is seeded instead. Planted bug caught: the seeds the
    top n singles whatever their muscles (the nested alias would take the second seed)."""
    trial = _targets((KNEE,), [1.0], seeds=(1,))[0].ctx.trial
    nested = Strength("strength:knee_again", "scale", 0.3, 2.0, 1.0, group="knee_crossing")
    seeds = pairs_mod.distinct_seeds([KNEE, nested, ANKLE, HIP_EXT], 2, trial)
    assert [e.name for e in seeds] == [KNEE.name, ANKLE.name]
    # overlapping without nesting (the synthetic knee and hip-extensor groups share a muscle): both seeded
    knee, hip = ({m for m, f in zip(trial.muscles, g.factors(trial, np.full(1, 0.5))[0]) if f != 1} for g in (KNEE, HIP_EXT))
    assert knee & hip and not (knee <= hip or hip <= knee)
    assert pairs_mod.distinct_seeds([KNEE, HIP_EXT, ANKLE], 2, trial) == [KNEE, HIP_EXT]


def test_every_searched_pair_is_zoomed_before_the_halving():
    """The coarse grid alone cannot rank pairs (a strength factor 0.075 off the planted one moves the
    loads more than a wrong pair does): each searched pair gets one zoom round before the shortlist.
    Five distinct groups: more than 8 pairs searched, every one reported zoomed. Planted bug caught:
    only the coarse grid's best 8 zoomed (the others' rows would be coarse)."""
    hip_cross = _group("hip_crossing")
    res = diagnose(_targets((KNEE, ANKLE), [0.7, 0.75]), [*LIBRARY, hip_cross], pairs=3, bootstrap=10)
    found = res["pair_search"]
    assert 8 < found["searched"] == len(found["pairs"])
    assert all(r["zoomed"] for r in found["pairs"])
    assert res["verdict"] == "strength:knee_crossing + strength:ankle_crossing"


def test_successive_halving_refits_half_of_the_pairs_each_round():
    """Planted bug caught: a fixed shortlist (8, 4, 2) after the first round: on 93 pairs a planted
    pair outside the best 8 after one round would never be refitted."""
    assert pairs_mod.halving(93) == [93, 47, 24, 12, 6, 3, 2]
    assert pairs_mod.halving(2) == [2] and pairs_mod.halving(1) == [1]


def test_swap_passes_start_from_the_best_pair_after_the_zoom():
    """The zoom can change which pair is best (TD05: the coarse winner was not the zoomed one): the
    swap pass keeps the members of the zoomed best pair. Here the coarse best is (A, C); zoomed,
    (A, D) is better and (D, E) best of all, reached only by keeping D. Planted bug caught: the
    swap pass around the coarse best pair (the halving after it), which never tries (D, E)."""
    A, B, C, D, E = (_group(g) for g in ("a", "b", "c", "d", "e"))
    coarse = {frozenset(("a", "c")): 0.5}
    zoomed = {frozenset(("a", "d")): 0.4, frozenset(("d", "e")): 0.1}
    fits = {}

    def pair(x, y):
        key = frozenset((x.group, y.group))
        if x is not y and key not in fits:
            fits[key] = _Scored(x, y, coarse.get(key, 0.9))

    def halve():
        for key, f in fits.items():
            f.gap = zoomed.get(key, f.gap)

    passes = pairs_mod.forward_swap([A, B, C, D, E], [A], _each(pair), fits, halve, top=1)
    best = min(fits.values(), key=lambda f: f.gap)
    assert {e.group for e in best.effects} == {"d", "e"} and passes == 2


def test_swap_passes_keep_the_members_of_the_best_pairs_behind_the_best():
    """GC5: the zoomed best pair's members (a seed and a group with no better partner) led nowhere,
    while a member of the second best pair led to the planted one. Here (A, B) is best and has no
    fresh member worth keeping; (A, C) is second, and keeping C reaches (C, D). Planted bug caught:
    only the best pair's members kept (the search stops at (A, B))."""
    A, B, C, D = (_group(g) for g in ("a", "b", "c", "d"))
    table = {frozenset(("a", "b")): 0.3, frozenset(("a", "c")): 0.4, frozenset(("c", "d")): 0.1}
    fits = {}

    def pair(x, y):
        key = frozenset((x.group, y.group))
        if x is not y and key not in fits and key != frozenset(("b", "d")):  # (B, D): not pairable
            fits[key] = _Scored(x, y, table.get(key, 0.9))

    pairs_mod.forward_swap([A, B, C, D], [A], _each(pair), fits, top=2)
    assert {e.group for e in min(fits.values(), key=lambda f: f.gap).effects} == {"c", "d"}


def test_a_failed_batch_is_solved_row_by_row_and_a_failing_row_is_nan(monkeypatch):
    """A grid point whose solve fails (the IRLS of a high cost exponent) must not end the search:
    the batch is solved row by row, the failing row is NaN, the others are their own solves.
    Planted bug caught: the SolveError let through (Uhlrich's hip-abductor case crashed)."""
    from mcmc_coord.diagnosis.effects import CostExponent, simulate_weights
    from mcmc_coord.errors import SolveError

    expo = CostExponent("cost_exponent", "p", 1.5, 4.0, 2.0, kind="objective")
    t = _targets((KNEE,), [1.0], seeds=(1,))[0]

    def flaky(trial, weights, bounds, **kw):
        if kw.get("exponent") is not None and np.any(kw["exponent"] == 3.7):
            raise SolveError("frame 0: 1 cost-exponent problems did not converge")
        return simulate_weights(trial, weights, bounds, **kw)

    monkeypatch.setattr(pairs_mod, "simulate_weights", flaky)
    values = np.array([[0.7, 2.0], [0.7, 3.7], [1.0, 2.5]])
    sim = simulate_joint((KNEE, expo), t.ctx, values)
    assert np.all(np.isnan(sim.loads["knee"][1])) and np.all(np.isnan(sim.activations[1]))
    for r in (0, 2):
        alone = simulate_joint((KNEE, expo), t.ctx, values[r:r + 1])
        np.testing.assert_array_equal(sim.loads["knee"][r], alone.loads["knee"][0])
    assert np.all(np.isnan(t.frame_errors(sim)[1])) and not np.any(np.isnan(t.frame_errors(sim)[[0, 2]]))


class _Recording(Prefetch):
    """Every fit a step of the search gets back, as it got it (the serial path changes fits in place)."""

    def __init__(self, targets, workers):
        super().__init__(targets, workers)
        self.fits = []

    def map(self, fn, calls, cost=None):
        out = super().map(fn, calls, cost)
        self.fits.extend(copy.deepcopy(out))
        return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers fork on Linux only")
def test_the_search_on_two_workers_is_the_serial_search_bit_for_bit():
    """Each step's fits run at the same time on the workers; every fit's grid, frame errors and
    held-out score after every step, and the search's result, must be the serial ones bit for bit.
    The passive force's pairs are started first (they take longer). Planted bugs caught: the
    halving's zooms used as if changed in place (the workers' zoomed copies dropped); a step's
    results collected in the order they were started."""
    targets = _targets((KNEE, ANKLE), [0.7, 0.75])
    library = [*LIBRARY, _group("hip_crossing"), PassiveForce("passive_force", "scale", 0.0, 3.0, 1.0, batched=False)]
    single = {e.name: [t.frame_errors(e.simulate(t.ctx, e.grid(9))) for t in targets] for e in library}
    base = [t.frame_errors(KNEE.simulate(t.ctx, np.array([1.0]))) for t in targets]
    runs = {}
    for n in (1, 2):
        with _Recording(targets, n) as ahead:
            assert (ahead.pool is None) == (n == 1)
            found = pairs_mod.search_pairs(targets, library, single, base, seeds=2, ahead=ahead)
        found.pop("seconds")
        runs[n] = found, ahead.fits
    (serial, s_fits), (parallel, p_fits) = runs[1], runs[2]
    assert repr(serial) == repr(parallel) and serial["searched"] > 8
    assert serial["pairs"][0]["effect"] == "strength:knee_crossing + strength:ankle_crossing"
    assert len(s_fits) == len(p_fits) > serial["searched"]
    for s, p in zip(s_fits, p_fits):
        assert s.name == p.name and s.steps == p.steps and s.picks == p.picks and s.zoomed == p.zoomed
        for a, b in [(s.grid, p.grid), (s.fold_gaps, p.fold_gaps), *zip(s.errors, p.errors)]:
            assert a.shape == b.shape and a.tobytes() == b.tobytes()
