"""Replica exchange (parallel tempering) over weight vectors {levels}^m.

``chains`` independent replica-exchange ensembles run side by side. Each has ``rungs`` replicas
at inverse temperatures 1 = b_0 > b_1 > ... > b_{R-1} = ``beta_min``; replica r samples
pi(w)^{b_r}, so the cold rung samples the target and the hot rungs move almost freely.
``edge_rungs`` more replicas, colder than the target (``beta_max`` >= b > 1, geometric, fixed),
sit above it in the ladder: they sample pi^b, tilted further toward the edge than the target,
and reach past what the target's chain reaches, while the rung at b = 1 (the "cold chain" of the
diagnostics, ``target_rung``) still samples pi exactly (the ensemble's stationary distribution is
the product of its rungs'). So one run both maps the edge and gives a chain that converges. A step:

1. every replica of every chain proposes a move that changes ``k`` randomly chosen muscles, each
   to one of the other levels, uniformly (``proposal = "uniform"``, symmetric), or to a level
   drawn from that rung's per-muscle level frequencies learned while adapting (``"marginal"``,
   an independence-type proposal per muscle, Hastings-corrected, frozen with the ladder), or from
   an additive surrogate of the target fitted to every proposal solved while adapting
   (``"surrogate"``: level probabilities proportional to exp(tilt * b_r * theta_i[level]),
   Hastings-corrected and frozen alike);
2. all chains x (edge_rungs + rungs) proposals are evaluated in ONE batched call ``evaluate(step, weights)``
   (a run splits it into the executor's pieces; every solved proposal is kept as a result);
3. each replica accepts with probability min(1, exp(b_r (log pi(w') - log pi(w))));
4. every ``swap_every`` steps neighbouring rungs (r, r+1) exchange states with probability
   min(1, exp((b_r - b_{r+1}) (log pi(w_{r+1}) - log pi(w_r)))). Even and odd pairs alternate
   (the deterministic even-odd scheme, non-reversible: Okabe et al. 2001; Syed et al. 2022).

During the first ``adapt_steps`` steps the log-temperature gaps adapt toward equal swap
acceptance between every neighbouring pair, the ends fixed (Robbins-Monro as in Miasojedow,
Moulines & Vihola 2013; the log-gap parametrisation of Vousden, Farr & Mandel 2016); then the
ladder is frozen, so the cold chain after ``adapt_steps`` is an exact (non-adaptive) Markov chain
targeting pi. Diagnostics use the cold chain from there on.

The sampler knows nothing of solvers, files or schedulers: ``evaluate`` may be a cheap synthetic
function (tests), a map over a cluster (``MapEvaluator``) or the run's chunk writer
(``edge_run``). It is deterministic given the seed and the values ``evaluate`` returns.

Blocks (``blocks=Blocks(map_fn, steps, groups)``): instead of one evaluation per step from this
process, whole blocks of steps run inside tasks of any ``map_fn(task, items)`` (the builtin
``map``, a cluster's), their state shipped only at block boundaries. While the ladder and the
proposal adapt (steps 0 .. ``adapt_steps``) every chain takes part in them, so a block holds all
chains; after that the chains are independent and run as ``groups`` parallel tasks of whole
chains (or, with ``group_map``, as groups side by side inside one task). The random numbers a step draws never depend on the values (their count and order are
fixed), so each task draws the whole ensemble's numbers and uses its own chains' rows: the chain
is the same, bit for bit, whatever ``groups``, ``steps`` and ``map_fn`` are, and the same as
without blocks when the evaluator returns the same values (``test_tempering``).

Sample numbering: step t's batch is samples t*B .. t*B + B - 1 (B = chains x (edge_rungs + rungs)),
ordered by chain then rung (rung 0 the coldest: the first edge rung, else the target); step 0
evaluates the initial states, and sample 0 (chain 0, rung 0) starts at all ones, the classic static
optimisation.
"""
from __future__ import annotations

from collections.abc import Callable
import copy
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np

from .errors import SamplerError
from .specs import TEMPERING_DEFAULTS as DEFAULTS
from .specs import TemperingSettings  # noqa: F401  (re-exported: the sampler's settings type)


class Evaluator(Protocol):
    """``(step, leg weights (B, m)) -> statistic (B,)``: one batched evaluation per step."""

    def __call__(self, step: int, weights: np.ndarray) -> np.ndarray: ...


class BlockPart(Protocol):
    """What a block task evaluates with: ``(step, first_row, leg weights (n, m), *context) ->
    statistic (n,)`` for batch rows ``first_row .. first_row + n - 1`` of the step; ``context`` is
    what the map passes its tasks (a run's: the trial). Picklable; it comes back after the block,
    after its optional ``finish(*context)`` is called in the task."""

    def __call__(self, step: int, first_row: int, weights: np.ndarray, *context) -> np.ndarray: ...


class BlockEvaluator(Protocol):
    """The evaluator of a blocked run, on the caller's side: ``part(first, last, rows)`` is what
    goes into the task running steps first..last for batch rows ``rows``; ``finished(last, parts)``
    receives the parts back (in group order) once every task of the block is done."""

    def part(self, first: int, last: int, rows: np.ndarray) -> BlockPart: ...

    def finished(self, last: int, parts: list) -> None: ...


@dataclass(frozen=True)
class Blocks:
    """Run the chain in blocks of ``steps`` steps inside tasks of ``map_fn(task, items)`` (any map,
    results in any order), after adaptation as ``groups`` parallel tasks of whole chains. Blocks
    end at multiples of ``steps`` (steps 0..steps-1, steps..2 steps-1, ...; the last block while
    adapting ends at ``adapt_steps``, the next one at the next multiple)."""

    map_fn: Callable
    steps: int = 20
    groups: int = 1
    #: while adapting, step the chain here and evaluate each step's ``groups`` parts as parallel
    #: tasks (a round trip per step, ``groups`` workers busy) instead of one task of every chain
    #: (no round trip, one worker busy); the chain is the same either way
    coupled_steps: bool = False
    #: after adaptation, a block's ``groups`` in ONE task of ``map_fn`` that runs them by
    #: ``group_map(task, items)`` (a list in item order; ``task(item)`` runs one group), e.g. side
    #: by side on threads of the process the task runs in, instead of one task of ``map_fn`` each.
    #: Each group still advances its own copy of the state, so the chain is the same either way
    group_map: Callable | None = None

    def __post_init__(self):
        if self.steps < 1 or self.groups < 1:
            raise SamplerError(f"blocks need steps >= 1 and groups >= 1 (got {self.steps}, {self.groups})")


@dataclass(frozen=True)
class StatisticBlocks:
    """A ``BlockEvaluator`` of a plain ``statistic(step, weights) -> (n,)`` (no side effects)."""

    statistic: Callable

    def part(self, first: int, last: int, rows: np.ndarray) -> StatisticBlocks:
        return self

    def finished(self, last: int, parts: list) -> None:
        pass

    def __call__(self, step: int, first_row: int, weights: np.ndarray, *context) -> np.ndarray:
        return self.statistic(step, weights)


@dataclass(frozen=True)
class LinearTarget:
    """log pi(w) = sign * beta * value(w) / |reference|, reference the all-ones value when
    ``relative`` (so beta is unit-free: 10 favours 10 % more knee impulse by a factor e), else 1."""

    sign: float = 1.0
    beta: float = 1.0
    relative: bool = True

    def log_density(self, values: np.ndarray, reference: float) -> np.ndarray:
        scale = abs(reference) if self.relative else 1.0
        if scale == 0 or not np.isfinite(scale):
            raise SamplerError(f"the target's reference value (all weights 1) is {reference}: cannot scale by it")
        return self.sign * self.beta * np.asarray(values, dtype=float) / scale


@dataclass
class TemperingDraws:
    """Every solved proposal of a replica-exchange run, in sample order, with provenance."""

    weights: np.ndarray  # (N, m) levels of the sampled muscles
    value: np.ndarray  # (N,) the target's statistic
    log_target: np.ndarray  # (N,) log pi (cold, beta 1)
    step: np.ndarray  # (N,) step that proposed it (0: the initial states)
    chain: np.ndarray  # (N,)
    rung: np.ndarray  # (N,) 0 = cold
    beta: np.ndarray  # (N,) inverse temperature of that rung when it was proposed
    accepted: np.ndarray  # (N,) bool: the proposal became its replica's state (initial states: True)
    state: np.ndarray  # (T + 1, C, R) sample number of each replica's state after step t (after swaps)
    ladder: np.ndarray  # (R,) frozen inverse temperatures
    ladder_history: np.ndarray  # (swap rounds while adapting + 1, R)
    adapt_steps: int
    swap_attempts: np.ndarray  # (R - 1,) after adaptation
    swap_accepts: np.ndarray  # (R - 1,)
    move_attempts: np.ndarray  # (R,) after adaptation
    move_accepts: np.ndarray  # (R,)
    reference: float  # the all-ones value (sample 0)
    target_rung: int = 0  # the rung at inverse temperature 1 (after the edge rungs)

    @property
    def swap_rate(self) -> np.ndarray:
        return self.swap_accepts / np.maximum(self.swap_attempts, 1)

    @property
    def acceptance(self) -> np.ndarray:
        """Move acceptance per rung (after adaptation)."""
        return self.move_accepts / np.maximum(self.move_attempts, 1)

    def cold_trace(self, values: np.ndarray | None = None, burn: bool = True) -> np.ndarray:
        """(C, T') of ``values`` (default: the statistic) along each chain's target rung (b = 1)."""
        values = self.value if values is None else values
        first = self.adapt_steps + 1 if burn else 0
        return np.asarray(values)[self.state[first:, :, self.target_rung].T]

    def provenance(self) -> dict[str, np.ndarray]:
        """Columns of ``RUN/sampler/trial=<t>/draws.parquet`` (besides ``sample``)."""
        return {"step": self.step.astype(np.int64), "chain": self.chain.astype(np.int32),
                "rung": self.rung.astype(np.int32), "beta": self.beta, "temperature": 1.0 / self.beta,
                "accepted": self.accepted, "log_target": self.log_target, "value": self.value}


@dataclass
class ReplicaExchange:
    """Replica exchange on {levels}^m; see the module docstring."""

    n_muscles: int
    evaluate: Evaluator
    target: LinearTarget = field(default_factory=LinearTarget)
    levels: tuple[float, ...] = (1.0, 10.0, 100.0)
    seed: int = 0
    chains: int = 8
    rungs: int = DEFAULTS.rungs
    edge_rungs: int = DEFAULTS.edge_rungs  # colder than the target (see TemperingSettings)
    beta_max: float = DEFAULTS.beta_max
    k: int = 3
    swap_every: int = DEFAULTS.swap_every
    beta_min: float = DEFAULTS.beta_min
    ladder: Literal["adaptive", "geometric"] = DEFAULTS.ladder
    adapt_steps: int = 50
    #: Robbins-Monro gain kappa_n = adapt_gain / (1 + n / adapt_decay) over swap rounds n
    adapt_gain: float = 1.0
    adapt_decay: float = 10.0
    #: "uniform": a changed muscle takes one of its other levels, uniformly (symmetric); "marginal":
    #: it draws its level from the rung's per-muscle level frequencies learned while adapting,
    #: mixed with ``floor`` of the uniform (frozen after, Hastings-corrected). Near-additive
    #: statistics make the target close to a product of marginals, which this proposal matches.
    #: "surrogate": the same move, its level probabilities from ``additive_surrogate`` fitted to
    #: every solved proposal (not only the states: at high beta the states stay put while
    #: adapting, so their frequencies say little).
    proposal: Literal["uniform", "marginal", "surrogate"] = DEFAULTS.proposal
    floor: float = 0.2
    #: "surrogate" only: the learned level probabilities are pi~^{tilt * b_r}, so with tilt > 1 the
    #: proposals reach past the rung's own target (every one is solved and kept, and the
    #: Hastings term keeps the chain exact), while the cold chain's beta stays low enough to mix
    proposal_tilt: float = DEFAULTS.proposal_tilt
    #: None: one ``evaluate(step, weights)`` per step from this process; else the chain runs in
    #: blocks of steps inside ``blocks.map_fn``'s tasks and ``evaluate`` is a ``BlockEvaluator``
    blocks: Blocks | None = None

    def __post_init__(self):
        if not 1 <= self.k <= self.n_muscles:
            raise SamplerError(f"proposal size k={self.k} must be between 1 and {self.n_muscles}")
        if self.chains < 1 or self.rungs < 1 or self.swap_every < 1 or self.adapt_steps < 0:
            raise SamplerError("tempering needs chains >= 1, rungs >= 1, swap_every >= 1, adapt_steps >= 0")
        if not 0 < self.beta_min < 1 and self.rungs > 1:
            raise SamplerError(f"beta_min={self.beta_min} must be in (0, 1)")
        if len(self.levels) < 2:
            raise SamplerError("tempering needs at least two weight levels")
        if self.edge_rungs < 0 or (self.edge_rungs and not self.beta_max > 1):
            raise SamplerError(f"edge_rungs={self.edge_rungs} must be >= 0, and beta_max={self.beta_max} > 1 with any")

    @property
    def ladder_size(self) -> int:
        """Replicas per chain: the edge rungs, the target, the hot rungs."""
        return self.edge_rungs + self.rungs

    @property
    def batch(self) -> int:
        return self.chains * self.ladder_size

    def steps_for(self, solves: int) -> int:
        """Steps after the initial one that ``solves`` evaluations pay for (a whole batch each)."""
        if solves % self.batch:
            raise SamplerError(f"{solves} solves is not a multiple of chains x (edge_rungs + rungs) = {self.batch}")
        return solves // self.batch - 1

    def run(self, steps: int) -> TemperingDraws:
        """The initial states (step 0) and ``steps`` steps: (steps + 1) x batch solves."""
        rng = np.random.default_rng(self.seed)
        run = _Run(self, steps)
        if self.blocks is not None:
            return _run_in_blocks(self, run, rng, steps)
        run.evaluator = lambda t, first_row, weights: self.evaluate(t, weights)
        run.advance(0, steps, rng)
        return run.draws()


@dataclass(frozen=True)
class _BlockTask:
    """``task((run, rng, first, last, group, chains, part), *context)``: steps first..last of
    ``chains`` on copies of the state (an in-process map hands every group the same objects)."""

    def __call__(self, item, *context):
        run, rng, first, last, group, chains, part = item
        run, rng = copy.deepcopy(run), copy.deepcopy(rng)
        run.own(chains)
        run.evaluator = lambda t, first_row, weights: part(t, first_row, weights, *context)
        run.advance(first, last, rng)
        run.evaluator = None
        _finish(part, context)
        return group, run, rng, part


@dataclass(frozen=True)
class _GroupsTask:
    """``task(items, *context)``: the groups of a block (each item a ``_BlockTask`` item) in one
    task, run by ``group_map`` (side by side: no group waits for another's steps); their outputs
    in item order."""

    group_map: Callable

    def __call__(self, items, *context):
        task = _BlockTask()
        return list(self.group_map(lambda item: task(item, *context), items))


def _finish(part, context: tuple) -> None:
    """A part's optional ``finish(*context)``, in the task after its steps, before it travels back."""
    finish = getattr(part, "finish", None)
    if finish is not None:
        finish(*context)


def _run_in_blocks(s: ReplicaExchange, run: _Run, rng: np.random.Generator, steps: int) -> TemperingDraws:
    """``ReplicaExchange.run`` in blocks of steps inside ``s.blocks.map_fn``'s tasks."""
    blocks, C, R = s.blocks, s.chains, s.ladder_size
    run.s = replace(s, evaluate=None, blocks=None)  # the settings travel, the executor stays here
    groups = np.array_split(np.arange(C), min(blocks.groups, C))
    t = 0
    while t <= steps:
        coupled = t <= s.adapt_steps  # the ladder and the proposal learn from every chain
        if coupled and blocks.coupled_steps and len(groups) > 1:
            run.own(np.arange(C))
            run.evaluator = _StepTasks(s.evaluate, blocks.map_fn, [_rows(chains, R) for chains in groups])
            last = min(steps, s.adapt_steps)
            run.advance(t, last, rng)
            run.evaluator = None
            t = last + 1
            continue
        # blocks end at multiples of blocks.steps (a run's chunks), and the coupled ones at adapt_steps
        last = min(steps, (t // blocks.steps + 1) * blocks.steps - 1, s.adapt_steps if coupled else steps)
        parts = [np.arange(C)] if coupled else groups
        items = [(run, rng, t, last, g, chains, s.evaluate.part(t, last, _rows(chains, R)))
                 for g, chains in enumerate(parts)]
        if len(items) > 1 and blocks.group_map is not None:  # one task, its groups side by side in it
            done = [out for outs in blocks.map_fn(_GroupsTask(blocks.group_map), [items]) for out in outs]
        else:
            done = list(blocks.map_fn(_BlockTask(), items))
        done = sorted(done, key=lambda out: out[0])
        if len(done) != len(items):
            raise SamplerError(f"steps {t}-{last}: the map returned {len(done)} of {len(items)} blocks")
        run, rng = _merge(run, [(chains, out[1], out[2]) for chains, out in zip(parts, done)], t, last)
        s.evaluate.finished(last, [out[3] for out in done])
        t = last + 1
    run.s = s
    return run.draws()


@dataclass(frozen=True)
class _StepTask:
    """``task((group, part, step, first_row, weights), *context)``: one part of one step."""

    def __call__(self, item, *context):
        group, part, step, first_row, weights = item
        values = np.asarray(part(step, first_row, weights, *context), dtype=float)
        _finish(part, context)
        return group, values, part


@dataclass(frozen=True)
class _StepTasks:
    """An evaluator of every row of a step, from this process: the rows' ``parts`` (whole chains,
    whole pieces) as parallel tasks of ``map_fn``, each a ``BlockEvaluator`` part of that step."""

    evaluate: BlockEvaluator
    map_fn: Callable
    parts: list  # batch rows of each task

    def __call__(self, t: int, first_row: int, weights: np.ndarray) -> np.ndarray:
        items = [(g, self.evaluate.part(t, t, rows), t, int(rows[0]), weights[rows - first_row])
                 for g, rows in enumerate(self.parts)]
        done = sorted(self.map_fn(_StepTask(), items), key=lambda out: out[0])
        if len(done) != len(items):
            raise SamplerError(f"step {t}: the map returned {len(done)} of {len(items)} parts")
        self.evaluate.finished(t, [out[2] for out in done])
        return np.concatenate([out[1] for out in done])


def _rows(chains: np.ndarray, R: int) -> np.ndarray:
    """Batch rows of ``chains`` (chain-major)."""
    return (chains[:, None] * R + np.arange(R)).reshape(-1)


def _merge(before: _Run, results: list, first: int, last: int) -> tuple[_Run, np.random.Generator]:
    """The state after a block from its groups' states: each group's own chains' rows of steps
    first..last, their counts added (every group drew the same random numbers: one generator)."""
    if len(results) == 1:
        _, run, rng = results[0]
        return run, rng
    states = [rng.bit_generator.state for _, _, rng in results]
    if any(st != states[0] for st in states[1:]):
        raise SamplerError(f"steps {first}-{last}: the groups' random streams diverged")
    merged = copy.deepcopy(before)
    B, R = before.s.batch, before.s.ladder_size
    for chains, run, _ in results:
        samples = (np.arange(first, last + 1)[:, None] * B + _rows(chains, R)).reshape(-1)
        for name in ("idx", "value", "logp", "beta_of", "accepted"):
            getattr(merged, name)[samples] = getattr(run, name)[samples]
        merged.state[first:last + 1, chains] = run.state[first:last + 1, chains]
        merged.current[chains] = run.current[chains]
        for name in ("swap_attempts", "swap_accepts", "move_attempts", "move_accepts"):
            setattr(merged, name, getattr(merged, name) + getattr(run, name) - getattr(before, name))
    merged.rounds = results[0][1].rounds
    return merged, results[0][2]


def geometric_ladder(rungs: int, beta_min: float) -> np.ndarray:
    """Inverse temperatures 1 .. beta_min, equally spaced in log temperature."""
    if rungs == 1:
        return np.ones(1)
    return beta_min ** (np.arange(rungs) / (rungs - 1))


def edge_ladder(edge_rungs: int, beta_max: float) -> np.ndarray:
    """Inverse temperatures of the edge rungs: beta_max .. just above 1, equally spaced in log
    temperature (1 itself, the target, is not among them)."""
    return beta_max ** (1.0 - np.arange(edge_rungs) / edge_rungs) if edge_rungs else np.zeros(0)


def ladder_from_gaps(log_gaps: np.ndarray, beta_min: float) -> np.ndarray:
    """Inverse temperatures whose log-temperature gaps are proportional to exp(log_gaps), from 1
    down to beta_min exactly (softmax: the gaps stay positive and sum to -log beta_min)."""
    g = np.exp(log_gaps - log_gaps.max())
    log_t = np.concatenate([[0.0], np.cumsum(-np.log(beta_min) * g / g.sum())])
    return np.exp(-log_t)


def surrogate_design(idx: np.ndarray, levels: int) -> np.ndarray:
    """(n, 1 + m (levels - 1)) design of ``additive_surrogate``: an intercept, then per level above
    the first one indicator column per muscle."""
    idx = np.asarray(idx, dtype=np.int64)
    n, m = idx.shape
    X = np.ones((n, 1 + m * (levels - 1)))
    for level in range(1, levels):
        X[:, 1 + (level - 1) * m: 1 + level * m] = idx == level
    return X


def surrogate_gram(idx: np.ndarray, levels: int) -> np.ndarray:
    """``X^T X`` of ``surrogate_design``: counts (X holds zeros and ones), so exact in floating
    point however summed; the gram of rows a..c is that of a..b plus that of b..c, bit for bit."""
    X = surrogate_design(idx, levels)
    return X.T @ X


def additive_surrogate(idx: np.ndarray, y: np.ndarray, levels: int, ridge: float = 1.0,
                       gram: np.ndarray | None = None) -> np.ndarray:
    """(m, levels) theta of y ~ c + sum_i theta_i[idx_i] (theta_i[0] = 0), ridge least squares.

    On the Uhlrich subject this explains 85 % of the knee impulse's variance over held-out uniform
    draws (pairwise terms among the ten strongest muscles add 7 points, at 3x the parameters). ``ridge``
    (on the log-target's scale) keeps a level no proposal has tried yet at zero effect. ``gram``:
    ``surrogate_gram(idx, levels)``, when the caller keeps it up to date row by row (the same
    values as computed here: exact counts), instead of its n x p^2 product on every fit."""
    X = surrogate_design(idx, levels)
    m = np.asarray(idx).shape[1]
    penalty = ridge * np.eye(X.shape[1])
    penalty[0, 0] = 0.0  # the intercept is free
    coef = np.linalg.solve((X.T @ X if gram is None else gram) + penalty, X.T @ np.asarray(y, dtype=float))
    return np.concatenate([np.zeros((m, 1)), coef[1:].reshape(levels - 1, m).T], axis=1)


class _Run:
    """The mutable state of one ``ReplicaExchange.run`` (kept out of the settings dataclass)."""

    def __init__(self, s: ReplicaExchange, steps: int):
        self.s, self.steps = s, steps
        C, R, m = s.chains, s.ladder_size, s.n_muscles
        B = C * R
        N = (steps + 1) * B
        self.idx = np.zeros((N, m), dtype=np.int8)  # level indices of every solved proposal
        self.value = np.zeros(N)
        self.logp = np.zeros(N)
        self.beta_of = np.ones(N)
        self.accepted = np.zeros(N, dtype=bool)
        self.current = np.zeros((C, R), dtype=np.int64)  # sample number of each replica's state
        self.state = np.zeros((steps + 1, C, R), dtype=np.int64)
        self.edge = edge_ladder(s.edge_rungs, s.beta_max)  # fixed: only the target's side adapts
        self.betas = np.concatenate([self.edge, geometric_ladder(s.rungs, s.beta_min)])
        self.log_gaps = np.zeros(max(s.rungs - 1, 1))
        self.smoothed = np.full(max(R - 1, 0), np.nan)  # swap acceptance estimate per pair while adapting
        self.history = [self.betas.copy()]
        self.rounds = 0
        self.swap_attempts, self.swap_accepts = np.zeros(max(R - 1, 0)), np.zeros(max(R - 1, 0))
        self.move_attempts, self.move_accepts = np.zeros(R), np.zeros(R)
        self.reference = np.nan
        self.level_counts = np.zeros((R, m, len(s.levels)))  # states seen per rung while adapting
        self.q = np.full((R, m, len(s.levels)), 1.0 / len(s.levels))  # the marginal proposal
        # the surrogate's ``surrogate_gram`` of samples 0 .. gram_rows - 1, grown by each fit's new rows
        self.gram, self.gram_rows = np.zeros((1 + m * (len(s.levels) - 1),) * 2), 0
        self.evaluator: Callable | None = None  # (step, first_row, weights) -> values
        self.own(np.arange(C))

    def own(self, chains: np.ndarray) -> None:
        """Advance only ``chains`` (contiguous; a block task's group), drawing every chain's random
        numbers all the same, so that the stream stays the ensemble's."""
        self.chains = np.asarray(chains)
        self.rows = _rows(self.chains, self.s.ladder_size)

    def advance(self, first: int, last: int, rng: np.random.Generator) -> None:
        """Steps first..last (step 0: the initial states)."""
        for t in range(first, last + 1):
            if t == 0:
                self.initialise(rng)
                continue
            self.move(t, rng)
            if t % self.s.swap_every == 0 and self.s.ladder_size > 1:
                self.swap(t, rng)
            self.state[t] = self.current

    def _evaluate(self, t: int, idx: np.ndarray) -> np.ndarray:
        B, rows = self.s.batch, self.rows
        weights = np.asarray(self.s.levels, dtype=float)[idx]
        values = np.asarray(self.evaluator(t, int(rows[0]), weights), dtype=float)
        if values.shape != (rows.size,):
            raise SamplerError(f"step {t}: the evaluator returned shape {values.shape}, expected ({rows.size},)")
        samples = t * B + rows
        self.idx[samples], self.value[samples] = idx, values
        self.beta_of[samples] = np.tile(self.betas, self.s.chains)[rows]
        return values

    def initialise(self, rng: np.random.Generator) -> None:
        s = self.s
        if self.rows.size != s.batch:
            raise SamplerError("the initial step evaluates every chain (sample 0 is the reference)")
        idx = rng.integers(0, len(s.levels), size=(s.batch, s.n_muscles)).astype(np.int8)
        idx[0] = 0  # sample 0: all weights at the lowest level (1: the classic static optimisation)
        values = self._evaluate(0, idx)
        self.reference = float(values[0])
        self.logp[: s.batch] = s.target.log_density(values, self.reference)
        self.accepted[: s.batch] = True
        self.current[:] = np.arange(s.batch).reshape(s.chains, s.ladder_size)
        self.state[0] = self.current

    def move(self, t: int, rng: np.random.Generator) -> None:
        # every random array is drawn for the whole ensemble and indexed by this run's rows, so
        # that a group of chains sees the numbers (and the stream position) of the full run
        s = self.s
        C, R, m, L = s.chains, s.ladder_size, s.n_muscles, len(s.levels)
        rows = self.rows
        flat = self.current.reshape(-1)[rows]
        proposal = self.idx[flat].copy()
        which = np.argsort(rng.random((C * R, m))[rows], axis=1)[:, : s.k]
        local = np.arange(rows.size)[:, None]
        old = proposal[local, which].astype(np.int64)
        if s.proposal == "uniform":
            # shift by 1 .. L-1 (mod L): every other level equally likely, and the reverse move
            # (shift by L - that) just as likely, so the proposal is symmetric
            new_levels = (old + rng.integers(1, L, size=(C * R, s.k))[rows]) % L
            log_hastings = np.zeros(rows.size)
        else:
            q = self.q[np.tile(np.arange(R), C)[rows][:, None], which]  # (n, k, L)
            new_levels = (rng.random((C * R, s.k, 1))[rows] > np.cumsum(q, axis=-1)).sum(axis=-1).clip(0, L - 1)
            # q(w' -> w) / q(w -> w'): the muscles are chosen alike both ways, only the levels differ
            pick = lambda lv: np.take_along_axis(q, lv[..., None], axis=-1)[..., 0]  # noqa: E731
            log_hastings = (np.log(pick(old)) - np.log(pick(new_levels))).sum(axis=1)
        proposal[local, which] = new_levels
        values = self._evaluate(t, proposal)
        new = t * C * R + rows
        self.logp[new] = s.target.log_density(values, self.reference)
        betas = np.tile(self.betas, C)[rows]
        accept = np.log(rng.random(C * R))[rows] < betas * (self.logp[new] - self.logp[flat]) + log_hastings
        self.accepted[new] = accept
        current = self.current.reshape(-1).copy()
        current[rows] = np.where(accept, new, flat)
        self.current = current.reshape(C, R)
        if t > s.adapt_steps:
            self.move_attempts += self.chains.size
            self.move_accepts += accept.reshape(-1, R).sum(axis=0)
        elif self.rows.size != s.batch:
            raise SamplerError(f"step {t}: a group of chains cannot adapt (steps 0-{s.adapt_steps} hold every chain)")
        elif s.proposal == "marginal":
            self._learn_marginals()
        elif s.proposal == "surrogate":
            self._fit_surrogate(t)

    def _learn_marginals(self) -> None:
        """Per rung, the level frequencies of each muscle among the states so far, mixed with the
        uniform (``floor``) so that no level becomes unreachable."""
        s = self.s
        L = len(s.levels)
        held = self.idx[self.current]  # (C, R, m)
        self.level_counts += (held[..., None] == np.arange(L)).sum(axis=0)
        freq = self.level_counts / self.level_counts.sum(axis=-1, keepdims=True)
        self.q = (1 - s.floor) * freq + s.floor / L

    def _fit_surrogate(self, t: int) -> None:
        """Per rung, level probabilities proportional to pi~(w)^{tilt * b_r} of the additive
        surrogate fitted to every proposal solved so far (accepted or not, every rung), mixed with
        the uniform (``floor``) so that no level becomes unreachable."""
        s = self.s
        n = (t + 1) * s.batch
        self.gram = self.gram + surrogate_gram(self.idx[self.gram_rows:n], len(s.levels))
        self.gram_rows = n
        theta = additive_surrogate(self.idx[:n], self.logp[:n], len(s.levels), gram=self.gram)
        logits = s.proposal_tilt * self.betas[:, None, None] * theta[None]
        q = np.exp(logits - logits.max(axis=-1, keepdims=True))
        self.q = (1 - s.floor) * q / q.sum(axis=-1, keepdims=True) + s.floor / len(s.levels)

    def swap(self, t: int, rng: np.random.Generator) -> None:
        s = self.s
        pairs = np.arange(self.rounds % 2, s.ladder_size - 1, 2)  # even pairs, then odd pairs, alternating
        self.rounds += 1
        u = np.log(rng.random((s.chains, pairs.size)))[self.chains]
        if not pairs.size:
            return
        own = self.current[self.chains]
        lo, hi = own[:, pairs], own[:, pairs + 1]
        log_alpha = (self.betas[pairs] - self.betas[pairs + 1]) * (self.logp[hi] - self.logp[lo])
        accept = u < log_alpha
        own[:, pairs] = np.where(accept, hi, lo)
        own[:, pairs + 1] = np.where(accept, lo, hi)
        self.current[self.chains] = own
        if t <= s.adapt_steps:
            self._adapt(pairs, np.minimum(1.0, np.exp(np.minimum(log_alpha, 0.0))).mean(axis=0))
        else:
            self.swap_attempts[pairs] += self.chains.size
            self.swap_accepts[pairs] += accept.sum(axis=0)

    def _adapt(self, pairs: np.ndarray, alpha: np.ndarray) -> None:
        """Robbins-Monro step toward equal swap acceptance: a pair that swaps more often than the
        average gets a wider gap. The acceptance probabilities (not the 0/1 outcomes) are used:
        the same expectation, less noise."""
        s = self.s
        if s.ladder != "adaptive" or s.rungs < 3:
            return
        seen = np.isnan(self.smoothed[pairs])
        self.smoothed[pairs] = np.where(seen, alpha, self.smoothed[pairs] + 0.3 * (alpha - self.smoothed[pairs]))
        hot = self.smoothed[s.edge_rungs:]  # pairs from the target down; the edge rungs stay fixed
        if not np.isnan(hot).any():
            gain = s.adapt_gain / (1.0 + self.rounds / s.adapt_decay)
            self.log_gaps += gain * (hot - hot.mean())
            self.betas = np.concatenate([self.edge, ladder_from_gaps(self.log_gaps, s.beta_min)])
            self.history.append(self.betas.copy())

    def draws(self) -> TemperingDraws:
        s = self.s
        C, R = s.chains, s.ladder_size
        n = np.arange(self.idx.shape[0])
        within = n % (C * R)
        return TemperingDraws(
            weights=np.asarray(s.levels, dtype=float)[self.idx], value=self.value, log_target=self.logp,
            step=n // (C * R), chain=within // R, rung=within % R, beta=self.beta_of, accepted=self.accepted,
            state=self.state, ladder=self.betas, ladder_history=np.array(self.history), adapt_steps=s.adapt_steps,
            swap_attempts=self.swap_attempts, swap_accepts=self.swap_accepts, move_attempts=self.move_attempts,
            move_accepts=self.move_accepts, reference=self.reference, target_rung=s.edge_rungs)


@dataclass(frozen=True)
class _Indexed:
    """``(index, weights) -> (index, statistic)``: the index survives any map's ordering."""

    statistic: Callable

    def __call__(self, item, *context):
        index, weights = item
        return index, self.statistic(weights, *context)


@dataclass
class MapEvaluator:
    """An ``Evaluator`` on any ``map_fn(task, items)`` (builtin ``map``, a cluster's map that
    yields in completion order): the batch is cut into ``pieces`` evaluated in parallel and put
    back in order by their index. ``statistic(weights (b, m), *context) -> (b,)``."""

    statistic: Callable
    map_fn: Callable | None = None
    pieces: int = 1

    def __call__(self, step: int, weights: np.ndarray) -> np.ndarray:
        parts = list(enumerate(np.array_split(weights, min(self.pieces, weights.shape[0]))))
        done = dict((self.map_fn or map)(_Indexed(self.statistic), parts))
        return np.concatenate([np.asarray(done[i], dtype=float) for i, _ in parts])
