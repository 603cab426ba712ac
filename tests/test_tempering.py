"""Replica exchange, rank-normalised diagnostics, tempered runs and target forms, on problems with
known answers (no OpenSim; the run tests use the synthetic trial).

Planted bugs each test catches (checked by planting them):

- cold-chain chi-square: swap acceptance without the temperature difference
  (``log_alpha = logp[hi] - logp[lo]``); an asymmetric uniform proposal (always shift by +1);
  the marginal proposal without its Hastings term; the surrogate proposal without its Hastings term
  (untilted and tilted);
- edge rungs: the cold trace read from rung 0 (the edge rung) instead of the target rung; the
  edge rungs at b = 1 instead of their own inverse temperatures;
- edge ladder: the edge rungs' inverse temperatures moved by the adaptation;
- additive surrogate: level columns transposed (``coef.reshape(m, L - 1)``); the intercept left out;
- surrogate mixing: theta with its sign flipped (proposals toward the low-density levels);
- needle: acceptance with the target's sign flipped; proposals drawn but never applied;
- map order: pieces joined in the order the map yields them (a cluster's completion order);
- ladder: the Robbins-Monro step with its sign reversed (gaps shrink where swaps are easy);
- diagnostics: R-hat without the folded (tail) part; ranks not normalised (raw values);
- report trace: the states of rung 0 (the edge rung of a run with one) instead of the target rung;
- resume: the statistic computed from the float64 solution instead of the stored float32 columns
  (the read-back path then differs and the chain takes another path); steps re-solved on resume;
- blocks: a group of chains drawing only its own rows' random numbers (``rng.random((n, m))``
  instead of the ensemble's, indexed), the groups' move counts not added up, a block's groups
  merged in the order the map yields them, and (executors) a block task mutating the shared state
  instead of a copy (an in-process map then hands the second group the first group's result);
- a fresh run's diagnostics from its chunks: the chunks written now joined when others were read
  back (a resumed run's diagnostics then miss the samples done before);
- chunk writer: the manifest written by the sampler's thread once per block (as before);
  ``PieceSolver.finish`` ignoring ``home`` (an in-process task building its table, as before).
"""
from __future__ import annotations

import re

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import chisquare

from mcmc_coord.config import config_from_dict
from mcmc_coord.diagnostics import chain_warnings, ess_bulk, ess_tail, rank_rhat, split_rhat
from mcmc_coord.errors import ConfigError
from mcmc_coord.tempering import (Blocks, LinearTarget, MapEvaluator, ReplicaExchange, StatisticBlocks,
                                  additive_surrogate, geometric_ladder)
from mcmc_coord.target_spec import TargetError, parse_target

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import tempering_settings

M, LAMBDA = 12, 1.0


def log_levels(step, w):
    """sum of log10 levels: with log pi = lambda * this, each muscle is independently at level j
    with probability proportional to exp(lambda * j)."""
    return np.log10(w).round().sum(axis=1)


def exact_pmf(m=M, lam=LAMBDA) -> np.ndarray:
    p = np.exp(lam * np.arange(3))
    p /= p.sum()
    pmf = np.array([1.0])
    for _ in range(m):
        pmf = np.convolve(pmf, p)
    return pmf


@pytest.mark.parametrize("proposal, tilt", [("uniform", 1.0), ("marginal", 1.0), ("surrogate", 1.0),
                                            ("surrogate", 2.0)])
def test_cold_chain_reproduces_a_known_distribution(proposal, tilt):
    sampler = ReplicaExchange(M, log_levels, LinearTarget(1.0, LAMBDA, relative=False), seed=1, chains=8, rungs=4,
                              edge_rungs=0, k=2, beta_min=0.05, adapt_steps=100, proposal=proposal,
                              proposal_tilt=tilt)
    draws = sampler.run(2500)
    values = draws.cold_trace()[:, ::5].reshape(-1).astype(int)  # thinned: near-independent draws
    expected = exact_pmf() * values.size
    observed = np.bincount(values, minlength=expected.size)
    keep = expected > 5
    obs, exp = np.append(observed[keep], observed[~keep].sum()), np.append(expected[keep], expected[~keep].sum())
    assert chisquare(obs, exp).pvalue > 0.01
    assert (draws.swap_rate > 0.2).all() and (draws.acceptance > 0.1).all()
    assert rank_rhat(draws.cold_trace()) < 1.01


def chi_square_pvalue(values: np.ndarray, pmf: np.ndarray) -> float:
    expected = pmf * values.size
    observed = np.bincount(values, minlength=expected.size)
    keep = expected > 5
    obs, exp = np.append(observed[keep], observed[~keep].sum()), np.append(expected[keep], expected[~keep].sum())
    return chisquare(obs, exp).pvalue


def test_edge_rungs_sample_the_sharper_target_and_leave_the_target_rung_exact():
    sampler = ReplicaExchange(M, log_levels, LinearTarget(1.0, LAMBDA, relative=False), seed=2, chains=8, rungs=3,
                              edge_rungs=1, beta_max=2.0, k=2, beta_min=0.1, adapt_steps=100, proposal="surrogate")
    draws = sampler.run(2500)
    assert draws.target_rung == 1 and draws.ladder[0] == 2.0 and draws.ladder[1] == 1.0
    target = draws.cold_trace()[:, ::5].reshape(-1).astype(int)
    edge = draws.value[draws.state[101::5, :, 0]].reshape(-1).astype(int)
    assert chi_square_pvalue(target, exact_pmf()) > 0.01
    assert chi_square_pvalue(edge, exact_pmf(lam=2 * LAMBDA)) > 0.01  # pi^2: the edge rung's own target
    assert edge.mean() > target.mean() + 1


def test_adaptive_ladder_keeps_the_edge_rungs_and_the_target_fixed():
    kw = dict(target=LinearTarget(1.0, 2.0, relative=False), chains=8, rungs=5, k=2, beta_min=0.01, seed=3,
              proposal="uniform")
    ada = ReplicaExchange(30, log_levels, edge_rungs=2, beta_max=4.0, adapt_steps=300, **kw).run(400)
    np.testing.assert_allclose(ada.ladder[:3], [4.0, 2.0, 1.0])
    assert np.isclose(ada.ladder[-1], 0.01) and (np.diff(ada.ladder) < 0).all()
    assert not np.allclose(ada.ladder[2:], geometric_ladder(5, 0.01))  # the target's side did adapt
    assert (ada.ladder_history[:, :3] == [4.0, 2.0, 1.0]).all()


def test_surrogate_fits_from_the_kept_gram_are_the_fits_from_scratch(monkeypatch):
    """The sampler keeps the surrogate's ``X^T X`` and adds each fit's new rows (counts: exact
    however summed) instead of forming it from every row at each fit: the same theta bits, and
    the same chain as fits from scratch. Planted bug: the kept gram missing the newest step's
    rows (``gram_rows`` advanced before they are added)."""
    import mcmc_coord.tempering as tempering
    from mcmc_coord.tempering import surrogate_gram

    rng = np.random.default_rng(5)
    idx, y = rng.integers(0, 3, (300, 12)).astype(np.int8), rng.normal(size=300)
    gram = surrogate_gram(idx[:7], 3) + surrogate_gram(idx[7:180], 3) + surrogate_gram(idx[180:], 3)
    assert additive_surrogate(idx, y, 3, gram=gram).tobytes() == additive_surrogate(idx, y, 3).tobytes()
    kw = dict(target=LinearTarget(1.0, 0.7, relative=False), chains=3, rungs=3, edge_rungs=1, k=2, adapt_steps=25,
              seed=4, proposal="surrogate", beta_max=2.0, beta_min=0.05)
    kept = ReplicaExchange(10, row_statistic, **kw).run(40)
    fits = []
    scratch = lambda idx, y, levels, ridge=1.0, gram=None: fits.append(len(y)) or additive_surrogate(  # noqa: E731
        idx, y, levels, ridge)
    monkeypatch.setattr(tempering, "additive_surrogate", scratch)
    fresh = ReplicaExchange(10, row_statistic, **kw).run(40)
    assert len(fits) == 25
    for name in ("weights", "value", "state", "accepted", "ladder"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(fresh, name), err_msg=name)


def test_additive_surrogate_recovers_planted_level_effects():
    rng = np.random.default_rng(4)
    theta = rng.normal(size=(9, 3))
    theta[:, 0] = 0.0
    idx = rng.integers(0, 3, size=(400, 9))
    y = 2.5 + theta[np.arange(9), idx].sum(axis=1)
    np.testing.assert_allclose(additive_surrogate(idx, y, 3, ridge=1e-9), theta, atol=1e-6)


EFFECT = np.random.default_rng(5).normal(size=(20, 3)) * np.array([0.0, 1.0, 1.0])


def heterogeneous(step, w):
    """An additive statistic whose muscles matter unequally: per-muscle level effects ~ N(0, 1)."""
    return EFFECT[np.arange(20), np.log10(w).round().astype(int)].sum(axis=1)


def test_surrogate_proposal_mixes_where_learned_frequencies_do_not():
    # every muscle changes at every step: only a proposal that knows the target's shape gets accepted
    kw = dict(target=LinearTarget(1.0, 1.5, relative=False), seed=2, chains=6, rungs=3, edge_rungs=0, k=20,
              beta_min=0.2, adapt_steps=30)
    ess = {}
    for proposal in ("marginal", "surrogate"):
        draws = ReplicaExchange(20, heterogeneous, proposal=proposal, **kw).run(300)
        ess[proposal] = ess_bulk(draws.cold_trace())
        if proposal == "surrogate":
            assert draws.acceptance[0] > 0.4 and rank_rhat(draws.cold_trace()) < 1.05
    assert ess["surrogate"] > 200 and ess["surrogate"] > 10 * ess["marginal"]


def needle_value(step, w):
    """12 key muscles must be 100; on top, 3 more must be 1 all at once (no partial credit)."""
    level = np.log10(w).round()
    guided = (level[:, :12] == 2).sum(axis=1)
    jackpot = (guided == 12) & (level[:, 12:15] == 0).all(axis=1)
    return guided + 10.0 * jackpot


def test_finds_a_planted_needle_that_iid_misses():
    solves = 8000
    sampler = ReplicaExchange(40, needle_value, LinearTarget(1.0, 6.0, relative=False), seed=0, chains=8, rungs=5,
                              edge_rungs=0, k=3, beta_min=0.05, adapt_steps=40, proposal="uniform")
    draws = sampler.run(sampler.steps_for(solves))
    assert draws.value.size == solves
    best = int(np.argmax(draws.value))
    assert draws.value[best] == 22
    np.testing.assert_array_equal(draws.weights[best, :15], [100.0] * 12 + [1.0] * 3)
    iid = 10.0 ** np.random.default_rng(0).integers(0, 3, size=(solves, 40))
    assert needle_value(0, iid).max() < 22


def test_the_same_whatever_order_a_map_yields_in():
    def reversed_map(task, items):
        return list(reversed([task(i) for i in items]))

    def statistic(w):
        return np.log(w).sum(axis=1) * np.arange(1, w.shape[0] + 1) / w.shape[0]  # depends on the row order

    kw = dict(target=LinearTarget(-1.0, 0.3, relative=False), chains=3, rungs=3, edge_rungs=0, k=2, adapt_steps=5,
              beta_min=0.05, proposal="uniform")
    a = ReplicaExchange(8, MapEvaluator(statistic, map, pieces=3), **kw).run(30)
    b = ReplicaExchange(8, MapEvaluator(statistic, reversed_map, pieces=3), **kw).run(30)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.value, b.value)


def row_statistic(step, w):
    """Not additive (a pair term), so that the proposals' surrogate fit has something to miss."""
    level = np.log10(w).round()
    return level.sum(axis=1) + 0.3 * level[:, 0] * level[:, 1]


@pytest.mark.parametrize("proposal", ["uniform", "marginal", "surrogate"])
def test_blocks_give_the_step_by_step_chain_bit_for_bit(proposal):
    """Blocks of any length, any number of groups after adaptation, any map order, the adapting
    steps in one task or as parallel per-step tasks (``coupled_steps``): the same chain as one
    evaluation per step from the driver, and with a block's groups side by side in one task
    (``group_map``). Planted bugs: a block task advancing the state it was handed, the per-step
    parts joined in the map's order instead of the rows'."""
    def reversed_map(task, items):
        return list(reversed([task(i) for i in items]))

    kw = dict(target=LinearTarget(1.0, 0.7, relative=False), chains=4, rungs=3, edge_rungs=1, k=2, adapt_steps=7,
              seed=3, proposal=proposal, beta_max=2.0, beta_min=0.05)
    plain = ReplicaExchange(10, row_statistic, **kw).run(40)
    assert plain.move_attempts.sum() > 0 and plain.swap_attempts.sum() > 0
    def threads_map(task, items):  # a block's groups in one task, on threads, the last group first
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(items)) as pool:
            futures = [pool.submit(task, item) for item in reversed(items)]
        return [f.result() for f in reversed(futures)]

    for steps, groups, map_fn, coupled, group_map in (
            (5, 1, map, False, None), (3, 2, reversed_map, False, None), (1, 3, map, False, None),
            (40, 4, reversed_map, False, None), (3, 2, reversed_map, True, None), (6, 4, map, True, None),
            (3, 2, reversed_map, False, threads_map), (7, 4, map, False, threads_map)):
        blocks = Blocks(map_fn, steps, groups, coupled_steps=coupled, group_map=group_map)
        blocked = ReplicaExchange(10, StatisticBlocks(row_statistic), blocks=blocks, **kw).run(40)
        for name in ("weights", "value", "log_target", "state", "accepted", "beta", "ladder", "ladder_history",
                     "swap_attempts", "swap_accepts", "move_attempts", "move_accepts"):
            np.testing.assert_array_equal(getattr(blocked, name), getattr(plain, name), err_msg=f"{name} {steps} {groups} {coupled}")


def test_adaptive_ladder_equalises_swap_rates():
    # a wide ladder on 30 muscles: geometric spacing swaps easily at the hot end, rarely at the cold
    kw = dict(target=LinearTarget(1.0, 2.0, relative=False), chains=8, rungs=6, edge_rungs=0, k=2, beta_min=0.01,
              seed=3, proposal="uniform")
    geo = ReplicaExchange(30, log_levels, ladder="geometric", adapt_steps=300, **kw).run(900)
    ada = ReplicaExchange(30, log_levels, ladder="adaptive", adapt_steps=300, **kw).run(900)
    np.testing.assert_allclose(geo.ladder, geometric_ladder(6, 0.01))
    assert ada.ladder[0] == 1.0 and np.isclose(ada.ladder[-1], 0.01) and (np.diff(ada.ladder) < 0).all()
    assert np.ptp(ada.swap_rate) < 0.5 * np.ptp(geo.swap_rate)


def test_every_solve_is_kept_with_its_provenance():
    sampler = ReplicaExchange(6, log_levels, LinearTarget(1.0, 0.5, relative=False), chains=2, rungs=3, edge_rungs=0, k=1,
                              beta_min=0.05, adapt_steps=2, proposal="uniform")
    d = sampler.run(10)
    assert d.value.size == 11 * 6 and (d.weights[0] == 1).all() and d.rung[0] == 0 and d.chain[0] == 0
    np.testing.assert_array_equal(d.value, log_levels(0, d.weights))  # every solve, in sample order
    assert d.accepted[:6].all() and set(np.unique(d.step)) == set(range(11))
    assert (d.beta[d.rung == 0] == 1).all() and (d.beta[d.rung == 2] < d.beta[d.rung == 1]).all()
    # a replica's state is a sample proposed at or before that step
    assert (d.step[d.state] <= np.arange(11)[:, None, None]).all()


# --- diagnostics ------------------------------------------------------------------------------


def ar1(rho, chains, n, rng):
    x = np.zeros((chains, n))
    for t in range(1, n):
        x[:, t] = rho * x[:, t - 1] + rng.normal(size=chains)
    return x


def test_rank_diagnostics_on_known_chains():
    rng = np.random.default_rng(0)
    iid = rng.normal(size=(4, 1000))
    assert abs(rank_rhat(iid) - 1) < 0.01 and 0.85 * 4000 < ess_bulk(iid) < 1.15 * 4000
    x = ar1(0.9, 4, 5000, rng)
    expected = 20000 * (1 - 0.9) / (1 + 0.9)
    assert 0.75 * expected < ess_bulk(x) < 1.25 * expected and ess_tail(x) > 0
    # one chain with three times the spread: the means agree, so classic split R-hat misses it;
    # the folded (tail) rank R-hat does not
    scaled = rng.normal(size=(4, 1000)) * np.array([[1.0], [1.0], [1.0], [3.0]])
    assert split_rhat(scaled) < 1.01 < rank_rhat(scaled)
    shifted = rng.normal(size=(4, 1000)) + np.array([[0.0], [0.0], [0.0], [1.0]])
    assert rank_rhat(shifted) > 1.05
    # heavy tails: ranks make R-hat and ESS finite and stable where raw moments are not
    cauchy = rng.standard_cauchy(size=(4, 1000))
    assert abs(rank_rhat(cauchy) - 1) < 0.02 and ess_bulk(cauchy) > 2000
    assert chain_warnings("x", {"rhat": 1.02, "ess_bulk": 500}) and chain_warnings("x", {"rhat": 1.0, "ess_bulk": 50})
    assert not chain_warnings("x", {"rhat": 1.005, "ess_bulk": 500})


def test_rank_diagnostics_agree_with_arviz_stats():
    """Reference values from arviz-stats 0.8.0 on these chains (``arviz_stats.base.array_stats``:
    ``rhat(method="rank")``, ``ess(method="bulk")``, ``ess(method="tail", prob=0.05)``, chain axis 0),
    computed 2026-12-15; ours agree to 1e-15 relative."""
    rng = np.random.default_rng(0)
    rng.normal(size=(4, 1000))
    x = ar1(0.9, 4, 2000, rng)
    assert rank_rhat(x) == pytest.approx(1.003018431669768, rel=1e-9)
    assert ess_bulk(x) == pytest.approx(464.71573597973156, rel=1e-9)
    assert ess_tail(x) == pytest.approx(894.4058234906204, rel=1e-9)


# --- target forms -----------------------------------------------------------------------------


def test_target_forms():
    assert parse_target("uniform") is None
    knee = parse_target("knee_impulse_low")
    assert knee == parse_target({"joint": "knee", "statistic": "impulse", "direction": "low"})
    assert knee.sign == -1 and knee.name == "knee_impulse_low"
    hip = parse_target("hip_peak_high")
    assert hip.joints == (("hip", 1.0),) and hip.statistic == "peak"
    mix = parse_target({"terms": {"knee": 1.0, "hip": 0.5}, "statistic": "peak", "direction": "low"})
    assert mix.joints == (("knee", 1.0), ("hip", 0.5))
    mus = parse_target("force:glmed+glmin_impulse_high")
    assert mus.muscles == ("glmed", "glmin") and mus == parse_target(
        {"muscles": ["glmed", "glmin"], "statistic": "impulse", "direction": "high"})
    for bad in ("knee_max", "elbow_peak_low", "force:_peak_low", {"joint": "knee"},
                {"joint": "knee", "terms": {"hip": 1}, "statistic": "peak", "direction": "low"}):
        with pytest.raises(TargetError):
            parse_target(bad)


RAW = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                      "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                      "external_loads": "x.xml"},
       "run": {"sampler": "tempering", "target": "knee_impulse_high", "samples": 240, "chains": 4, "rungs": 3,
               "pieces": 2, "proposal_size": 2}}


def test_configured_defaults_are_the_samplers():
    """A run whose configuration names no ladder or proposal gets the sampler built in code with
    no arguments: every TemperingSettings field, the config's default and ReplicaExchange's default
    (the configured sampler from ``edge_run`` compared field by field). Planted bug: one default
    changed on one side (config's rungs = 5, or ReplicaExchange's proposal = "uniform")."""
    import dataclasses

    from mcmc_coord.config import RunSpec
    from mcmc_coord.edge_run import make_replica_exchange
    from mcmc_coord.tempering import DEFAULTS, TemperingSettings

    names = [f.name for f in dataclasses.fields(TemperingSettings)]
    assert {n: getattr(RunSpec(), n) for n in names} == dataclasses.asdict(DEFAULTS)
    bare = {k: v for k, v in RAW["run"].items() if k not in ("chains", "rungs", "proposal_size")}
    cfg = config_from_dict({**RAW, "run": {**bare, "samples": 400}}, "x")
    configured = make_replica_exchange(cfg.run, M, log_levels)
    in_code = ReplicaExchange(M, log_levels)
    same = [f.name for f in dataclasses.fields(ReplicaExchange)
            if f.name not in ("evaluate", "target", "seed", "adapt_steps", "blocks", "levels")]
    assert set(names) <= set(same)
    assert {n: getattr(configured, n) for n in same} == {n: getattr(in_code, n) for n in same}


def test_config_checks_tempering_settings():
    run = config_from_dict(RAW, "x").run
    assert run.tempering_batch == run.chains * (run.edge_rungs + run.rungs) == 4 * (run.edge_rungs + 3)
    assert config_from_dict({**RAW, "run": {**RAW["run"], "edge_rungs": 0}}, "x").run.tempering_batch == 4 * 3
    for change, needle in (({"samples": 250}, "multiple of run.chains x (run.edge_rungs + run.rungs) = 16"),
                           ({"edge_rungs": 5}, "multiple of run.chains x (run.edge_rungs + run.rungs) = 32"),
                           ({"edge_rungs": 1, "beta_max": 1.0}, "run.beta_max must be"),
                           ({"pieces": 5}, "must divide"), ({"target": "uniform"}, "needs a run.target"),
                           ({"beta_min": 0.0}, "run.beta_min must be"), ({"target": "knee_max"}, "run.target must be one of")):
        with pytest.raises(ConfigError, match=re.escape(needle)):
            config_from_dict({**RAW, "run": {**RAW["run"], **change}}, "x")


# --- a tempered run on the synthetic trial ------------------------------------------------------


class CountingMap:
    """inline map that counts solved chunks, and can fail after ``fail_after`` of them (a kill)."""

    def __init__(self, trial, fail_after=None):
        self.trial, self.fail_after, self.solved = trial, fail_after, 0

    def __call__(self, task, items):
        for item in items:
            if self.fail_after is not None and self.solved >= self.fail_after:
                raise KeyboardInterrupt("killed")
            self.solved += 1
            yield task(item, self.trial)


@pytest.mark.parametrize("extra", [{"edge_rungs": 0, "proposal": "marginal"},
                                   {"edge_rungs": 1, "proposal": "surrogate", "proposal_tilt": 1.5}])
def test_tempered_run_keeps_every_solve_and_resumes_bit_exactly(tmp_path, extra):
    from mcmc_coord.analysis.edges import run_statistic
    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.report.run import cold_chain_trace
    from mcmc_coord.store import read_results, verify_run

    cfg = config_from_dict({**RAW, "run": {**RAW["run"], **extra}}, "synthetic")
    trial = synthetic_trial()
    whole, _, diag = run_tempering(*tempering_settings(cfg), trial, tmp_path / "whole", CountingMap(trial), log=lambda m: None)
    assert diag["tempering"]["target"] == "knee_impulse_high" and "warnings" in diag
    rung = diag["tempering"]["target_rung"]
    assert rung == cfg.run.edge_rungs and diag["tempering"]["ladder_beta"][rung] == 1.0
    # the report's trace is the target rung's (not the edge rung's), from the files
    np.testing.assert_array_equal(cold_chain_trace(tmp_path / "whole", "synthetic", rung), whole.cold_trace(burn=False))
    draws = pq.read_table(tmp_path / "whole" / "sampler" / "trial=synthetic" / "draws.parquet")
    assert draws.num_rows == 240 and {"step", "chain", "rung", "temperature", "accepted", "log_target"} <= set(
        draws.column_names)
    # the statistic the chain used is the one the stored results give
    np.testing.assert_array_equal(run_statistic(tmp_path / "whole", "synthetic", "unconstrained", "knee_impulse_high"),
                                  whole.value)
    assert read_results(tmp_path / "whole", columns=["sample"]).num_rows == 240 * trial.n_frames

    # in blocks of 2 steps the run is some tasks (how many depends on the adapting steps and the
    # groups): the map is killed half-way through them, so the manifest holds the chunks finished
    # before it
    counted = CountingMap(trial)
    run_tempering(*tempering_settings(cfg), trial, tmp_path / "counted", counted, log=lambda m: None, block_steps=2)
    killed = CountingMap(trial, fail_after=counted.solved // 2)
    with pytest.raises(KeyboardInterrupt):
        run_tempering(*tempering_settings(cfg), trial, tmp_path / "resumed", killed, log=lambda m: None, block_steps=2)
    import json

    records = json.loads((tmp_path / "resumed" / "manifest.json").read_text())["chunks"].values()
    recorded = len(records)
    # a chunk is a block of 2 whole steps (every chain and rung): contiguous samples, as an iid chunk's
    batch = cfg.run.tempering_batch
    assert sorted((r["first_sample"], r["samples"]) for r in records) == [(2 * batch * j, 2 * batch) for j in range(recorded)]
    total = -(-240 // (2 * batch))  # the last chunk may hold one step
    assert 0 < recorded < total
    messages = []
    resumed, _, _ = run_tempering(*tempering_settings(cfg), trial, tmp_path / "resumed", CountingMap(trial), log=messages.append,
                                  block_steps=2)
    # only the chunks the killed run had not recorded are solved (the steps of the block that was
    # running at the kill: solved again); the rest are read back
    assert f"resumed: {recorded} chunks read back from the folder, {total - recorded} solved" in messages
    for name in ("weights", "value", "state", "accepted", "ladder"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(whole, name))
    a = read_results(tmp_path / "whole").sort_by("sample")
    b = read_results(tmp_path / "resumed").sort_by("sample")
    assert a.equals(b)
    assert verify_run(tmp_path / "resumed").ok


def test_tempered_run_records_its_emg_in_the_trial_info(tmp_path):
    """A tempered EMG-constrained run keeps its EMG record (route, fitted scales) in the trial info
    and its plan, as ``execute`` does: the report reads it there. Planted bug caught: the record
    not passed on to ``write_trial_info`` (the report then shows no route or scales)."""
    import json

    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.report.feasibility import _trial_emg

    cfg = config_from_dict(RAW, "synthetic")
    trial = synthetic_trial()
    record = {"scales": {"source": "fit", "scales": {"c0": 1.5}, "held_out": True},
              "processing": {"route": "processed"}}
    run_tempering(*tempering_settings(cfg), trial, tmp_path, CountingMap(trial), log=lambda m: None, emg_info=record)
    assert _trial_emg(tmp_path, "synthetic") == {cfg.run.condition: record}
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["plans"][f"synthetic/{cfg.run.condition}"]["emg"] == record


@pytest.mark.slow
@pytest.mark.parametrize("coupled_steps, one_task, workers", [(True, False, "processes"), (False, False, "processes"),
                                                              (False, True, "processes"), (False, True, "threads")])
def test_tempered_chains_are_the_same_inline_and_on_a_local_cluster(tmp_path, coupled_steps, one_task, workers):
    """One seed, the same chain and the same stored results whether the block tasks run in this
    process or on a local dask cluster of two worker processes (results in completion order, the
    trial scattered, every value pickled both ways), with the adapting steps as one task or as
    per-step parallel tasks on the cluster (in this process: the default), and after adaptation
    as tasks of groups of chains or one task of every chain (pieces on threads; inline: groups).
    Planted bug: a block task advancing the state
    it was handed instead of a copy (in this process the second group then starts from the first
    group's result; on the cluster each gets its own copy)."""
    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.store import read_results
    from mcmc_coord.cluster import ClusterSpec, open_executor

    cfg = config_from_dict({**RAW, "run": {**RAW["run"], "samples": 320, "edge_rungs": 1, "proposal": "surrogate"}},
                           "synthetic")
    trial = synthetic_trial()
    inline, _, _ = run_tempering(*tempering_settings(cfg), trial, tmp_path / "inline", CountingMap(trial), log=lambda m: None,
                                 block_steps=3, one_task=False)
    # threads: the default local cluster with the numba kernel, a task's pieces on threads of a thread
    with open_executor(ClusterSpec(workers=2, local_workers=workers), log=lambda m: None) as executor:
        cluster, _, _ = run_tempering(*tempering_settings(cfg), trial, tmp_path / "cluster", executor.bind(trial), log=lambda m: None,
                                      block_steps=3, coupled_steps=coupled_steps, one_task=one_task)
    assert inline.adapt_steps > 0 and inline.state.shape[0] == 20
    for name in ("weights", "value", "log_target", "state", "accepted", "beta", "ladder", "swap_accepts",
                 "move_accepts"):
        np.testing.assert_array_equal(getattr(cluster, name), getattr(inline, name), err_msg=name)
    a = read_results(tmp_path / "inline").sort_by([("sample", "ascending"), ("frame", "ascending")])
    b = read_results(tmp_path / "cluster").sort_by([("sample", "ascending"), ("frame", "ascending")])
    assert a.equals(b)


def test_edge_map_names_the_muscles_that_make_the_edge():
    from mcmc_coord.analysis.edges import edge_map

    rng = np.random.default_rng(1)
    w = 10.0 ** rng.integers(0, 3, size=(4000, 5))
    values = -np.log10(w[:, 2]) + 0.01 * rng.normal(size=4000)  # low weight on muscle c: high value
    out = edge_map(values, w, ("a", "b", "c", "d", "e"), top=0.05)
    assert out["high"]["required"] == {"c": 1.0} and out["low"]["required"] == {"c": 100.0}
    assert out["high"]["value"] == values[out["high"]["sample"]] and out["distinct_vectors"] == len(np.unique(w, axis=0))


def test_tempered_and_markov_target_solves_apply_the_runs_solver_conditions(tmp_path):
    """Calibrated strengths, a contact term and activation bounds reach every solve: each stored
    chunk equals the conditioned problem solved directly, the chain's values are those results'
    statistic, and the mcmc sampler's target gives the same statistic as the stored results.
    Planted bugs: the evaluator building its chunks without the conditions (bare weights), the
    Markov target solving the plain problem."""
    from mcmc_coord.conditions import SolverConditions
    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.runner import ChunkSpec, compute_chunk
    from mcmc_coord.samplers import leg_muscles
    from mcmc_coord.solve import ContactTerm, simulate
    from mcmc_coord.store import read_results, read_weights, stored_curves
    from mcmc_coord.targets import make_target

    cfg = config_from_dict({**RAW, "run": {**RAW["run"], "samples": 48}}, "synthetic")
    trial = synthetic_trial()
    factors = np.linspace(0.6, 1.4, trial.n_muscles)
    lb = np.full((trial.n_frames, trial.n_muscles), 0.02)
    conditions = SolverConditions(strength=factors, contact=ContactTerm("knee_l", "squared", 0.5),
                                  bounds=(lb, np.ones_like(lb)))
    draws, _, _ = run_tempering(*tempering_settings(cfg), trial, tmp_path / "run", CountingMap(trial), conditions, log=lambda m: None)
    weights = read_weights(tmp_path / "run").sort_by("sample")
    w = np.column_stack([weights[f"w_{m}"].to_numpy() for m in trial.muscles])
    direct = simulate(trial, conditions.problem(w))
    stored = read_results(tmp_path / "run").sort_by([("sample", "ascending"), ("frame", "ascending")])
    F = trial.n_frames
    for column, values in stored_curves(trial, direct.solution, direct.loads,
                                        ["jcf_knee_l_res", f"force_{trial.muscles[3]}"]).items():
        np.testing.assert_allclose(stored[column].to_numpy().reshape(-1, F), values, rtol=1e-5, atol=1e-3)
    plain = simulate(trial, SolverConditions().problem(w))
    assert np.abs(plain.loads.resultant - direct.loads.resultant).max() > 1.0  # the conditions matter here

    sampled = leg_muscles(trial.muscles, trial.leg)
    target = make_target("knee_impulse_high", 1.0, trial, sampled, conditions)
    leg_w = w[:6][:, [trial.muscles.index(m) for m in sampled]]
    record = compute_chunk(ChunkSpec(str(tmp_path / "chunk"), "unconstrained", 0, np.arange(6), w[:6], conditions), trial)
    assert record["samples"] == 6
    from mcmc_coord.targets import resolve
    from mcmc_coord.target_spec import parse_target

    stat = resolve(parse_target("knee_impulse_high"), trial)
    from_files = stat.from_table(pq.read_table(record["results"]["path"]).sort_by([("sample", "ascending"), ("frame", "ascending")]))
    np.testing.assert_array_equal(target.values(leg_w, trial), from_files)


def test_stored_curves_are_the_result_tables_columns():
    """Planted bug: stored_curves reading the reference-mode forces in consistent mode, or float64."""
    from mcmc_coord.solve import SOProblem, simulate
    from mcmc_coord.store import result_table, stored_curves

    trial = synthetic_trial()
    w = 10.0 ** np.random.default_rng(3).integers(0, 3, (4, trial.n_muscles))
    for report in ("consistent", "reference"):
        sim = simulate(trial, SOProblem(w, report=report))
        table = result_table(trial, "x", np.arange(4), sim.solution, sim.loads, report)
        cols = ["jcf_knee_r_res", f"force_{trial.muscles[1]}", f"act_{trial.muscles[7]}"]
        for name, values in stored_curves(trial, sim.solution, sim.loads, cols, report).items():
            assert values.dtype == np.float32
            np.testing.assert_array_equal(values, table[name].to_numpy().reshape(4, -1))


def test_a_task_of_every_chain_solves_its_pieces_side_by_side_with_the_same_results(tmp_path, monkeypatch):
    """A block task of every chain solves its pieces on threads, one per usable core, while the
    ladder adapts; after it (``one_task``) its groups of chains run side by side on threads, each
    solving its own piece of every step. The chain and every stored value are the same as with
    one thread, and as with tasks of groups of chains after adaptation (one piece each, no
    thread). Planted bugs: the pieces' values put together in the order the threads finish
    (reversed here), not in piece order; the groups' outputs taken in the order they finish."""
    import threading

    from mcmc_coord import edge_run
    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.store import read_results

    cfg = config_from_dict({**RAW, "run": {**RAW["run"], "adapt_fraction": 0.5}}, "synthetic")
    trial = synthetic_trial()
    runs, threaded = {}, {}
    piece = edge_run.PieceSolver._piece
    for cores, one_task in ((1, True), (2, False), (2, True)):
        monkeypatch.setattr(edge_run, "usable_cores", lambda cores=cores: cores)
        seen = threaded[cores, one_task] = []
        monkeypatch.setattr(edge_run.PieceSolver, "_piece", lambda self, step, *a, seen=seen: (
            seen.append((step, threading.current_thread().name.split("_")[0])), piece(self, step, *a))[1])
        runs[cores, one_task], _, _ = run_tempering(*tempering_settings(cfg), trial, tmp_path / f"{cores}{one_task}",
                                                    CountingMap(trial), log=lambda m: None, block_steps=4,
                                                    one_task=one_task)
    one = runs[1, True]
    steps, adapt = one.state.shape[0] - 1, one.adapt_steps
    assert 4 < adapt < steps
    on = lambda key, *names: sorted(step for step, thread in threaded[key] if thread in names)  # noqa: E731
    assert not on((1, True), "mcmc-coord-piece", "mcmc-coord-group")
    for key in ((2, False), (2, True)):  # while adapting: the task's thread and the piece pool's take the pieces
        assert on(key, "MainThread", "mcmc-coord-piece")[:2 * (adapt + 1)] == sorted(2 * list(range(adapt + 1)))
        assert on(key, "mcmc-coord-piece")
    assert on((2, True), "mcmc-coord-group") == sorted(2 * list(range(adapt + 1, steps + 1)))
    for key in ((2, False), (2, True)):
        for name in ("weights", "value", "state", "accepted", "ladder"):
            np.testing.assert_array_equal(getattr(runs[key], name), getattr(one, name), err_msg=f"{key} {name}")
        assert read_results(tmp_path / "1True").sort_by("sample").equals(
            read_results(tmp_path / f"{key[0]}{key[1]}").sort_by("sample"))


def test_a_fresh_tempered_runs_diagnostics_come_from_its_chunks_as_the_files_give_them(tmp_path, monkeypatch):
    """A tempered run's diagnostics take the columns its chunks handed back to the chunk writer
    instead of reading and verifying every file again: the same diagnostics as from the files. A
    resumed run (chunks read back) reads its files, so its diagnostics cover every sample. Planted
    bug: ``ChunkBlocks.solved_columns`` joining the chunks written now when others were read back
    (the resumed run's diagnostics then miss the samples of the chunks done before)."""
    import json

    from mcmc_coord import diagnostics as diag_module
    from mcmc_coord.diagnostics import run_threshold, tempering_diagnostics
    from mcmc_coord.edge_run import run_tempering

    cfg = config_from_dict(RAW, "synthetic")
    trial = synthetic_trial()
    run = lambda out, map_fn: run_tempering(*tempering_settings(cfg), trial, out, map_fn, log=lambda m: None,  # noqa: E731
                                            block_steps=2)
    monkeypatch.setattr(diag_module, "_read_once", lambda *a, **k: pytest.fail("read the files back"))
    draws, _, kept = run(tmp_path / "fresh", CountingMap(trial))
    monkeypatch.undo()
    diag_module._LAST_READ.clear()
    threshold = run_threshold(tmp_path / "fresh", trial, cfg.run.condition, cfg.run.reserve_threshold)[0]
    read = tempering_diagnostics(tmp_path / "fresh", trial, cfg.run.condition, draws, "knee_impulse_high", threshold)
    assert json.dumps(kept, sort_keys=True) == json.dumps(read, sort_keys=True)
    assert kept["samples"] == 240

    counted = CountingMap(trial)
    run(tmp_path / "counted", counted)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "resumed", CountingMap(trial, fail_after=counted.solved // 2))
    resumed, _, diag = run(tmp_path / "resumed", CountingMap(trial))
    np.testing.assert_array_equal(resumed.value, draws.value)
    assert json.dumps(diag, sort_keys=True) == json.dumps(kept, sort_keys=True)


def test_the_sampler_thread_leaves_the_chunks_and_manifest_to_the_chunk_writer(tmp_path, monkeypatch):
    """Between blocks the sampler's thread only hands the parts to the chunk writer: the chunk
    files and the manifest of every block are written in the writer thread, so the sampler's
    thread writes the manifest as often (at the start and end) whatever the number of blocks, and
    the run is the same. Planted bug: the manifest written by the sampler's thread in
    ``ChunkBlocks.flush`` (as before), once per block."""
    import threading

    from mcmc_coord import edge_run
    from mcmc_coord.edge_run import run_tempering
    from mcmc_coord.store import read_results, verify_run

    writes = []
    real = edge_run.write_manifest
    monkeypatch.setattr(edge_run, "write_manifest",
                        lambda *a: (writes.append(threading.current_thread() is threading.main_thread()), real(*a)))
    cfg = config_from_dict(RAW, "synthetic")
    trial = synthetic_trial()
    runs = {}
    for steps in (2, 6):
        writes.clear()
        runs[steps] = run_tempering(*tempering_settings(cfg), trial, tmp_path / str(steps), CountingMap(trial),
                                    log=lambda m: None, block_steps=steps)[0]
        chunks = -(-240 // (steps * cfg.run.tempering_batch))
        assert writes.count(False) == chunks  # one per block that completes chunks: here every block
        runs[steps] = (runs[steps], writes.count(True))
        assert verify_run(tmp_path / str(steps)).ok
    assert runs[2][1] == runs[6][1]
    np.testing.assert_array_equal(runs[2][0].value, runs[6][0].value)
    assert read_results(tmp_path / "2").sort_by("sample").equals(read_results(tmp_path / "6").sort_by("sample"))


def test_a_block_task_in_this_process_leaves_its_result_table_to_the_chunk_writer(tmp_path):
    """A block task that runs in the process that made its part (a thread cluster's, an inline
    map's) hands its solved pieces back untouched, nothing to send, and the chunk writer builds
    the table off the chain's critical path; a task elsewhere builds it before travelling back
    (a worker process sends the table, not the solutions). The same chunks either way. Planted
    bug: ``PieceSolver.finish`` ignoring ``home`` (the table built in the task, as before)."""
    import os
    import pickle

    from mcmc_coord.edge_run import PieceSolver, run_tempering
    from mcmc_coord.store import read_results

    cfg = config_from_dict(RAW, "synthetic")
    trial = synthetic_trial()
    seen = []

    # an item is one group's (a tuple ending in its part), or a list of them (groups in one task)
    groups = lambda x: x if isinstance(x, list) else [x]  # noqa: E731
    moved = lambda item: item[:-1] + (PieceSolver(**{**item[-1].__dict__, "home": os.getpid() + 1}),)  # noqa: E731

    def elsewhere(task, items):  # as a worker process: the part made in another process
        for item in items:
            out = task([moved(g) for g in item] if isinstance(item, list) else moved(item), trial)
            seen.extend(("elsewhere", o[-1].table is not None and not o[-1]._pending) for o in groups(out))
            yield pickle.loads(pickle.dumps(out))

    def here(task, items):
        for item in items:
            out = task(item, trial)
            seen.extend(("here", o[-1].table is None and bool(o[-1]._pending)) for o in groups(out))
            yield out

    for name, map_fn in (("here", here), ("elsewhere", elsewhere)):
        run_tempering(*tempering_settings(cfg), trial, tmp_path / name, map_fn, log=lambda m: None, block_steps=4)
    assert seen and all(ok for _, ok in seen) and {kind for kind, _ in seen} == {"here", "elsewhere"}
    assert read_results(tmp_path / "here").equals(read_results(tmp_path / "elsewhere"))
