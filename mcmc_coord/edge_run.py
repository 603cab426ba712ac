"""A replica-exchange run (``run.sampler = "tempering"``): the chain's solves are the run's chunks.

Every step of ``tempering.ReplicaExchange`` evaluates every replica's proposal in one batch, cut
into ``run.pieces`` pieces: each piece is one batched solve under the run's ``SolverConditions``
(the target's statistic is taken from the float32 result table it makes). So every solved
proposal, accepted or not, is a result of the run, flagged in ``RUN/sampler/trial=<t>/draws.parquet``
by step, chain, rung, temperature, acceptance and log target; nothing is solved twice.

The chain runs in blocks of ``BLOCK_STEPS`` steps inside the executor's tasks
(``tempering.Blocks``): no round trip per step. While the ladder adapts a block holds every chain
(one task, its pieces solved side by side on threads, one per usable core: the compiled solver
releases the GIL); after that by default (``ONE_TASK``) one task too, its ``gcd(chains, pieces)``
groups of whole chains side by side on threads (``GroupThreads``), each solving its own pieces of
every step, or a task per group. The pieces are the same batches as a step-by-step run's, so
the chain and every stored value are too, whatever the executor.

A chunk (one results and one weights Parquet file, one manifest record) is a block of
``BLOCK_STEPS`` whole steps, every chain and rung: samples ``j * BLOCK_STEPS * batch`` onwards,
contiguous like an iid run's chunk. Each task builds one result table of the pieces it solved
once its steps are done (not one per piece and step: the statistic inside the block is taken from
the solution's float32 values, what the table stores) and sends it back with the block (a task
in this process, a thread cluster's, leaves its solutions to the chunk writer, which builds one
table per chunk from them, in the chunk's order: no slices joined again); this process writes a
chunk once all of its steps are solved, and the manifest once per block, both in its chunk-writer
thread while the next block runs, and keeps the columns its diagnostics need from the tables
(a fresh run is not read back). (One file per piece and step, as before, was 2,000 small files per 10,000 solves, each
written with an fsync and read back by the diagnostics: a fifth of the run's time.)

Resume: the sampler is deterministic given the seed and the statistics. On a rerun a chunk that
verifies against the manifest (row count, SHA-256) is read back from Parquet instead of solved:
the same float32 columns give the same statistic bit for bit, so the chain retraces its path
and continues where the killed run stopped (the steps of a chunk that was not finished are
solved again). The stored weights are compared with the chain's proposals, so a folder that does
not match the chain is an error, never mixed in.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .conditions import SolverConditions
from .config import RunSpec
from .errors import RunError
from .runner import (ChunkSpec, RunSettings, open_run_plan, pending_chunks, plan, relative_record, emg_record,
                     remove_stale_temporaries, solved_columns, write_draws, write_trial_info)
from .samplers import expand_weights, leg_muscles
from .solve import require_optimal, simulate
from .store import (RunLayout, arrow_table, plan_key, record_file, result_columns, result_table, weights_table,
                    write_atomic, write_manifest)
from .targets import TargetStatistic, resolve
from .target_spec import parse_target
from .tempering import Blocks, LinearTarget, ReplicaExchange, TemperingDraws

#: steps per block task and per chunk: a killed run redoes at most this many steps; each block is
#: one round trip (its state, about N x 60 bytes, and its result tables travel back)
BLOCK_STEPS = 20
#: while the ladder adapts, a round trip per step with the step's groups as parallel tasks
#: (``tempering.Blocks.coupled_steps``; with groups of chains, ``one_task=False``), rather than one
#: task solving every piece (before the pieces went on threads it was one piece after another).
#: Off: on the loaded 2-core machine it measured slower (``bench/tempering_coupled.py``: 76 and 58 s
#: against 68 and 54 s for 600 solves that all adapt, load average 25-30); the chain is the same
COUPLED_STEPS = False
#: after adaptation too, a block is one task of every chain, rather than ``gcd(chains, pieces)``
#: tasks of whole chains: on the local cluster dask often queued a block's two group tasks on one
#: worker, one after the other (the other idle; its first task also loads the compiled solver,
#: 2-4 s), and 4,000 solves took 18.1 and 19.3 s against 20.6 and 20.5 (2 workers, load average
#: 7). Inside the task the groups of chains run side by side on threads (``GroupThreads``, one per
#: usable core of its worker), each solving its own piece of every step, so that no group waits
#: for the other's step (a step of every chain, its pieces on threads, waited for the slower piece
#: and left a core idle during the sampler's own work). The chain is the same either way; False
#: suits workers of one core each, many of them
ONE_TASK = True


def tempered_chunk_size(run: RunSpec, block_steps: int = BLOCK_STEPS) -> int:
    """Samples per chunk of a tempered run: ``block_steps`` whole steps (the last may be shorter)."""
    return run.tempering_batch * block_steps


def piece_values(stat: TargetStatistic, path: Path) -> np.ndarray:
    """The statistic of every sample of a chunk file (its stored float32 columns)."""
    import pyarrow.parquet as pq

    return stat.from_table(pq.read_table(path, columns=list(stat.columns)))


def make_replica_exchange(run: RunSpec, n_muscles: int, evaluate, blocks: Blocks | None = None) -> ReplicaExchange:
    """The configured sampler (``[run]``), its evaluator (and blocks, if any) given."""
    spec = parse_target(run.target)
    sampler = ReplicaExchange(n_muscles, evaluate, target=LinearTarget(spec.sign, run.beta), levels=run.levels,
                              seed=run.seed, chains=run.chains, rungs=run.rungs, edge_rungs=run.edge_rungs,
                              beta_max=run.beta_max, k=run.proposal_size,
                              swap_every=run.swap_every, beta_min=run.beta_min, ladder=run.ladder,
                              proposal=run.proposal, proposal_tilt=run.proposal_tilt, blocks=blocks)
    sampler.adapt_steps = int(round(run.adapt_fraction * sampler.steps_for(run.samples)))  # raises if not whole steps
    return sampler


@dataclass
class SolvedPiece:
    """One piece of one step, solved in a block task: its result table (as a chunk stores it),
    its per-muscle weights and the solver's residuals (``Simulation.residuals``)."""

    table: object  # pyarrow.Table
    weights: np.ndarray
    residuals: dict
    seconds: float


@dataclass
class _Solved:
    """A piece solved in this task, its table not built yet (``PieceSolver.finish``, or in this
    process the chunk writer's ``_chunk_table``)."""

    samples: np.ndarray
    sim: object  # solve.Simulation
    weights: np.ndarray
    seconds: float


def _pool(threads: int, name: str = "piece"):
    """The worker's thread pool for the pieces of one call, or (``name`` "group") for the groups of
    chains of one block task (made once per process; two pools, as a group's thread calls pieces)."""
    from concurrent.futures import ThreadPoolExecutor

    if (name, threads) not in _POOLS:
        _POOLS[name, threads] = ThreadPoolExecutor(threads, thread_name_prefix=f"mcmc-coord-{name}")
    return _POOLS[name, threads]


_POOLS: dict = {}


def usable_cores() -> int:
    """Cores this process may run on (its affinity: a batch job's share of a node, not the node)."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def in_turn(fn: Callable, items: list, threads: int) -> list:
    """``[fn(item) for item in items]``, the items taken in turn by this thread and ``threads - 1``
    of the piece pool's (this thread works instead of waiting: one thread fewer to wake and wait
    for per step). An error is raised once the other threads are done."""
    if threads <= 1 or len(items) <= 1:
        return [fn(item) for item in items]
    import threading

    out, lock, taken = [None] * len(items), threading.Lock(), iter(range(len(items)))

    def work():
        while True:
            with lock:
                i = next(taken, None)
            if i is None:
                return
            out[i] = fn(items[i])

    helpers = [_pool(threads - 1).submit(work) for _ in range(threads - 1)]
    try:
        work()
    finally:
        for h in helpers:
            h.exception()  # waits; a helper's error is raised below, after all are done
    for h in helpers:
        h.result()
    return out


@dataclass(frozen=True)
class GroupThreads:
    """``tempering.Blocks.group_map``: a block task's groups of chains side by side on threads of
    the process the task runs in, at most one per usable core (one after the other on one core)."""

    def __call__(self, task, items) -> list:
        threads = min(len(items), usable_cores())
        return list(_pool(threads, "group").map(task, items)) if threads > 1 else [task(item) for item in items]


@dataclass
class PieceSolver:
    """A block task's evaluator (``tempering.BlockPart``), called there with the trial: each piece
    of the given batch rows of a step solved as one batch; steps of chunks the folder already
    holds (``stored``: step -> (statistic (B,), per-muscle weights (B, M)), verified by the
    caller) are read from there instead.

    The pieces of one call (while the ladder adapts a task holds every chain, so all the step's
    pieces) are solved side by side on up to ``threads`` threads (``in_turn``: the task's own
    and the piece pool's), at most one per usable core (the compiled solver releases the GIL;
    while adapting, the block task is the only task of the run, so the other workers' cores are
    idle). Each piece is the same batch whatever the threads, so the values are too. The
    statistic is taken from the solution's stored (float32) values
    (``targets.statistic_of_solution``, what the result table holds); the result table of every
    piece is built once at the end of the block (``finish``: one table for the task, its pieces
    rows of it; in this process by the chunk writer, one per chunk), not once per piece and step."""

    condition: str
    statistic: TargetStatistic
    sampled: tuple[str, ...]
    batch: int
    pieces: int
    conditions: SolverConditions
    stored: dict = field(default_factory=dict)
    threads: int = 1
    #: the process that made the part (``ChunkBlocks``): a task there (a thread cluster's, an
    #: inline map's) sends nothing, so ``finish`` is left to the chunk writer there
    home: int = 0
    solved: dict = field(default_factory=dict)  # (step, piece) -> (first row, rows, weights, residuals, seconds)
    table: object = None  # the task's result table (pyarrow), after ``finish``
    _pending: dict = field(default_factory=dict)  # (step, piece) -> _Solved

    def __call__(self, step: int, first_row: int, leg_weights: np.ndarray, trial) -> np.ndarray:
        weights = expand_weights(trial.muscles, self.sampled, leg_weights)
        rows = slice(first_row, first_row + weights.shape[0])
        if step in self.stored:
            values, held = self.stored[step]
            if not np.array_equal(held[rows], weights):
                raise RunError(f"the folder's chunk of step {step} holds other weight vectors than the chain "
                               "proposes there (the folder was changed, or the run is not the same); use another --out folder")
            return values[rows]
        size = self.batch // self.pieces
        starts = range(0, weights.shape[0], size)
        solve = lambda start: self._piece(step, (first_row + start) // size, weights[start:start + size], trial)  # noqa: E731
        threads = min(self.threads, len(starts), usable_cores())
        return np.concatenate(in_turn(solve, list(starts), threads))

    def _piece(self, step: int, piece: int, w: np.ndarray, trial) -> np.ndarray:
        from .targets import statistic_of_solution

        size = w.shape[0]
        t0 = time.perf_counter()
        sim = require_optimal(simulate(trial, self.conditions.problem(w)), f"step {step}, piece {piece}")
        samples = step * self.batch + piece * size + np.arange(size)
        self._pending[(step, piece)] = _Solved(samples, sim, w, time.perf_counter() - t0)
        return statistic_of_solution(self.statistic, trial, sim)

    def finish(self, trial) -> None:
        """In the task, after its steps: the result table of every piece it solved (one table, in
        (step, piece) order), and the pieces' residuals; the solutions are dropped, so that the
        part travels back with its table only. In a task of the ``home`` process nothing travels:
        the chunk writer takes the solutions (``take_unbuilt``) and builds each chunk's table
        from them, off the chain's critical path."""
        import os

        if not self._pending or os.getpid() == self.home:
            return
        keys = sorted(self._pending)
        done = [self._pending.pop(key) for key in keys]
        sim = _stacked([d.sim for d in done])
        self.table = result_table(trial, self.condition, np.concatenate([d.samples for d in done]), sim.solution,
                                  sim.loads, self.conditions.report)
        F, at = trial.n_frames, 0
        for key, d in zip(keys, done):
            self.solved[key] = (at, d.samples.size * F, d.weights, d.sim.residuals(), d.seconds)
            at += d.samples.size * F

    def take_unbuilt(self) -> dict:
        """(step, piece) -> ``_Solved`` of the pieces whose table was not built (a task in the
        ``home`` process), handed over to the caller and dropped here."""
        unbuilt, self._pending = self._pending, {}
        return unbuilt

    def pieces_solved(self) -> dict:
        """(step, piece) -> ``SolvedPiece`` of every piece this part solved (after ``finish``):
        each table a zero-copy slice of the task's table, made here, after the part travelled
        (a pickled slice would carry the whole table)."""
        return {key: SolvedPiece(self.table.slice(at, rows), weights, residuals, seconds)
                for key, (at, rows, weights, residuals, seconds) in self.solved.items()}


def _stacked(sims: list):
    """One ``Simulation`` of several (their samples one after the other): the arrays concatenated,
    none computed again (a batch's BLAS products may differ in the last bits with its size)."""
    from dataclasses import fields

    from .contact import JointLoads
    from .solve import Simulation, SOSolution

    if len(sims) == 1:
        return sims[0]
    join = lambda objs, name: None if getattr(objs[0], name) is None else np.concatenate(  # noqa: E731
        [getattr(o, name) for o in objs])
    sols, loads = [s.solution for s in sims], [s.loads for s in sims]
    solution = SOSolution(**{f.name: join(sols, f.name) for f in fields(SOSolution) if f.name != "info"},
                          info=sols[0].info)
    first = loads[0]
    joint = JointLoads(first.joints, join(loads, "forces"), join(loads, "moments"), first.body_weight_n,
                       first.intercondylar_m)
    return Simulation(sims[0].problem, solution, joint)


@dataclass
class ChunkBlocks:
    """The sampler's ``BlockEvaluator``, in this process: a ``PieceSolver`` per block task, with the
    stored values of the steps of verified chunks; the solved pieces come back with the block and
    each chunk is written once all its steps are in, the manifest once per block."""

    run: Path
    trial: object  # the PreparedTrial (names for the weight files; never sent to the tasks)
    condition: str
    statistic: TargetStatistic
    sampled: tuple[str, ...]
    manifest: dict
    batch: int
    pieces: int
    block_steps: int
    conditions: SolverConditions = SolverConditions()
    total_steps: int = 0
    progress: Callable | None = None
    solved: int = field(default=0)  # chunks solved and written (the rest were read back)
    read_back: int = field(default=0)
    #: (step, piece) -> the piece of a chunk not written yet: a ``SolvedPiece`` (its table built in
    #: the task) or, from a task in this process, a ``_Solved`` (its table built with the chunk's)
    pending: dict = field(default_factory=dict)
    verified: dict = field(default_factory=dict)  # chunk index -> (values, weights) read back, or None
    writing: object = None  # the chunk writer's block (a Future, ``_record``)
    #: result columns of each chunk written here kept in ``kept`` (chunk index -> {column: values},
    #: ``diagnostics.diagnostic_columns``), so that the run's diagnostics need not read it back
    keep: tuple[str, ...] = ()
    kept: dict = field(default_factory=dict)

    def __post_init__(self):
        # the chunks the folder held at the start, the ones a resumed run verifies (``_stored``
        # asks once per chunk, before this run can have written it); the writer thread adds to
        # the manifest while the sampler's thread runs
        self.at_start = {"chunks": dict(self.manifest.get("chunks", {}))}

    def chunk_steps(self, index: int) -> range:
        return range(index * self.block_steps, min((index + 1) * self.block_steps, self.total_steps + 1))

    def _spec(self, index: int) -> ChunkSpec:
        steps = self.chunk_steps(index)
        samples = np.arange(steps.start * self.batch, steps.stop * self.batch)
        return ChunkSpec(str(self.run), self.condition, index, samples, np.zeros((samples.size, 0)), self.conditions)

    def _stored(self, index: int):
        """(statistic, per-muscle weights) of chunk ``index`` when the folder holds it verified, else None."""
        if index not in self.verified:
            spec = self._spec(index)
            held = None
            if not pending_chunks(self.run, self.at_start, [spec], self.trial.name):
                import pyarrow.parquet as pq

                key = spec.key(self.trial.name)
                stored = pq.read_table(key.weights_path(self.run))
                if not np.array_equal(stored["sample"].to_numpy(), spec.samples):
                    raise RunError(f"{key.weights_path(self.run)} holds other samples than the chain's chunk {index}; "
                                   "use another --out folder")
                weights = np.column_stack([stored[f"w_{m}"].to_numpy() for m in self.trial.muscles])
                held = (piece_values(self.statistic, key.results_path(self.run)), weights)
                self.read_back += 1
            self.verified[index] = held
        return self.verified[index]

    def part(self, first: int, last: int, rows: np.ndarray) -> PieceSolver:
        size = self.batch // self.pieces
        if rows[0] % size or rows.size % size:
            raise RunError(f"a block's rows {rows[0]}..{rows[-1]} are not whole pieces of {size}")
        stored = {}
        for index in range(first // self.block_steps, last // self.block_steps + 1):
            held = self._stored(index)
            if held is not None:
                start = self.chunk_steps(index).start
                for t in self.chunk_steps(index):
                    if first <= t <= last:
                        at = slice((t - start) * self.batch, (t - start + 1) * self.batch)
                        stored[t] = (held[0][at], held[1][at])
        # a task of every chain is the block's only task: its pieces side by side on the cores
        threads = self.pieces if rows.size == self.batch else 1
        import os

        return PieceSolver(self.condition, self.statistic, self.sampled, self.batch, self.pieces, self.conditions,
                           stored, threads, os.getpid())

    def finished(self, last: int, parts: list) -> None:
        """The block's parts handed to the chunk writer (``_record``), which works while the next
        block runs: the sampler's thread only waits for the block before's (at most one block
        behind, its error raised here) and goes on (the workers would wait for it otherwise)."""
        self.flush()
        self.writing = _writer().submit(self._record, parts)
        if self.progress:
            self.progress(last + 1, self.total_steps + 1, (last + 1) * self.batch)

    def _record(self, parts: list) -> None:
        """In the writer thread: the parts' pieces; every chunk whose steps are all in written,
        recorded and the manifest written (once per block: a block's chunks are one unit of work),
        so a chunk is recorded once its files are complete. During the blocks only this thread
        touches ``pending``, ``kept`` and the manifest (``_stored`` reads the one at the start)."""
        for part in parts:
            self.pending.update(part.take_unbuilt())  # a task in this process: its solutions, no table
            self.pending.update(part.pieces_solved())
        jobs = [(index, [self.pending.pop((t, p)) for t in self.chunk_steps(index) for p in range(self.pieces)])
                for index in sorted({t // self.block_steps for t, _ in self.pending})
                if all((t, p) in self.pending for t in self.chunk_steps(index) for p in range(self.pieces))]
        if not jobs:
            return
        for index, key, record, columns in [self._write(index, done) for index, done in jobs]:
            self.manifest["chunks"][key] = record
            self.kept[index] = columns
            self.solved += 1
        write_manifest(self.run, self.manifest)

    def flush(self) -> None:
        """Wait for the chunk writer's block (its chunks recorded, the manifest written)."""
        if self.writing is None:
            return
        writing, self.writing = self.writing, None
        writing.result()

    def solved_columns(self) -> dict | None:
        """The ``keep`` columns of every chunk, joined in chunk order as the files are read, when
        this run solved and wrote them all; None when some were read back (a resumed run reads
        its files)."""
        if not self.keep:
            return None
        return solved_columns(self.manifest, self.trial.name, self.condition, self.kept, self.keep)

    def _write(self, index: int, done: list) -> tuple[int, str, dict, dict]:
        """Chunk ``index`` from its solved pieces: results, weights; its index, manifest key and
        record, and its ``keep`` columns (numpy, the values the file holds). In the writer thread:
        it reads nothing the sampler's thread changes."""
        spec = self._spec(index)
        key = spec.key(self.trial.name)
        table, columns = self._chunk_table(done)
        res = write_atomic(table, key.results_path(self.run))
        wts = write_atomic(weights_table(self.trial, spec.samples, np.concatenate([d.weights for d in done])),
                           key.weights_path(self.run))
        solved = [d.sim.residuals() if isinstance(d, _Solved) else d.residuals for d in done]
        residuals = {name: max(r[name] for r in solved)
                     for name in ("max_moment_residual", "max_dual_residual", "max_iterations")}
        record = {"index": index, "trial": self.trial.name, "condition": self.condition,
                  "first_sample": int(spec.samples[0]), "samples": int(spec.samples.size), "results": res,
                  "weights": wts, "seconds": round(sum(d.seconds for d in done), 3), **residuals,
                  "qp_fallbacks": sum(r["qp_fallbacks"] for r in solved)}
        return index, key.manifest_key, relative_record(self.run, record), columns


    def _chunk_table(self, done: list) -> tuple[object, dict]:
        """The result table of a chunk's pieces, in their order, and its ``keep`` columns (numpy,
        the values the table holds): built once from the solutions of the pieces solved in this
        process (``_Solved``: one table, its columns the arrays ``store.result_columns`` made, so
        the kept ones are those arrays, not copies), joined with the tables of pieces solved
        elsewhere (their columns read out of Arrow chunk by chunk: a chunked column's
        ``to_numpy`` imports pandas, 0.6 s of CPU in the writer while the chain runs). The same
        rows and values either way."""
        import pyarrow as pa

        tables, run = [], []
        for d in done + [None]:
            if isinstance(d, _Solved):
                run.append(d)
                continue
            if run:  # the pieces solved here since the last table: one table of them
                sim = _stacked([r.sim for r in run])
                tables.append(result_columns(self.trial, np.concatenate([r.samples for r in run]), sim.solution,
                                             sim.loads, self.conditions.report))
                run = []
            if d is not None:
                tables.append(d.table)
        if len(tables) == 1 and isinstance(tables[0], dict):
            return arrow_table(tables[0]), {name: tables[0][name] for name in self.keep}
        table = pa.concat_tables([arrow_table(t) if isinstance(t, dict) else t for t in tables])
        return table, {name: np.concatenate([c.to_numpy() for c in table.column(name).chunks]) for name in self.keep}


def _writer():
    """The thread that writes a tempered run's chunk files (one per process, made once)."""
    global _WRITER
    if _WRITER is None:
        from concurrent.futures import ThreadPoolExecutor

        _WRITER = ThreadPoolExecutor(1, thread_name_prefix="mcmc-coord-chunks")
    return _WRITER


_WRITER = None


def tempering_info(run: RunSpec, sampled) -> dict:
    """The plan's sampler entry (settings only: the plan must be the same before and after)."""
    spec = parse_target(run.target)
    return {"name": "tempering", "seed": run.seed, "levels": list(run.levels), "sampled_muscles": list(sampled),
            "target": run.target, "target_name": spec.name, "beta": run.beta, "chains": run.chains,
            "rungs": run.rungs, "edge_rungs": run.edge_rungs, "beta_max": run.beta_max,
            "proposal_size": run.proposal_size, "swap_every": run.swap_every,
            "ladder": run.ladder, "beta_min": run.beta_min, "adapt_fraction": run.adapt_fraction, "pieces": run.pieces,
            "proposal": run.proposal, "proposal_tilt": run.proposal_tilt}


def open_plan(settings: RunSettings, sampler: RunSpec, trial, run: Path, info: dict, conditions: SolverConditions,
              emg_info: dict | None = None) -> dict:
    """The manifest with this run's plan, as ``runner.execute`` keeps it: a folder holding
    chunks of a different plan is refused. The weight vectors are the chain's (seed, settings,
    trial), not known before the run: the plan records that instead of their hash. ``emg_info``:
    an EMG-constrained run's EMG record (route, scales), in the plan as ``execute`` keeps it."""
    condition = sampler.condition
    this_plan = plan(settings, trial, np.zeros((sampler.samples, 0)), condition, info, conditions)
    this_plan["weights_sha256"] = "replica exchange: determined by seed, settings and trial"
    if emg_info is not None:
        this_plan["emg"] = emg_info
    manifest = open_run_plan(run, trial.name, condition, this_plan, settings.config)
    other = next((r["condition"] for r in manifest.get("chunks", {}).values()
                  if r["trial"] == trial.name and r["condition"] != condition), None)
    if other is not None:  # the chain follows this condition's solutions: its weights, chunks and
        # sampler files (one per trial) would replace the other condition's
        raise RunError(f"{run} holds {trial.name} under condition {other}: a replica-exchange run of another "
                       f"condition draws other weight vectors than the ones the trial's conditions share; "
                       "give it another --out")
    return manifest


def write_states(run: Path, trial_name: str, draws: TemperingDraws) -> Path:
    """``RUN/sampler/trial=<t>/states.parquet``: the sample each replica holds after each step
    (``store.arrow_table``, the table ``pa.table`` makes of these numeric columns, without
    importing pandas: 0.6 s at the end of the run)."""
    T, C, R = draws.state.shape
    step, chain, rung = np.meshgrid(np.arange(T), np.arange(C), np.arange(R), indexing="ij")
    table = arrow_table({"step": step.reshape(-1).astype(np.int64), "chain": chain.reshape(-1).astype(np.int32),
                         "rung": rung.reshape(-1).astype(np.int32), "sample": draws.state.reshape(-1).astype(np.int64)})
    path = RunLayout(run).states(trial_name)
    write_atomic(table, path)
    return path


def run_tempering(settings: RunSettings, run: RunSpec, trial, out: Path, map_fn, conditions: SolverConditions | None = None, log=print,
                  progress=None, extra_manifest: dict | None = None,
                  block_steps: int = BLOCK_STEPS, emg_info: dict | None = None,
                  coupled_steps: bool = COUPLED_STEPS, one_task: bool = ONE_TASK) -> tuple[TemperingDraws, dict, dict]:
    """Run (or resume) a replica-exchange run into ``out``: (draws, manifest, diagnostics).
    ``conditions``: the run's solver conditions (default: report mode and reserve weight only).
    ``emg_info``: an EMG-constrained run's EMG record (route, scales) for its plan and trial info.
    ``map_fn(task, items)`` yields ``task(item, trial)``; the chain runs in blocks of
    ``block_steps`` steps inside its tasks, and a chunk is a block (``tempered_chunk_size``: the
    plan records it, whatever ``settings.chunk_size`` says). ``settings``: the run's; ``run``: the
    sampler's settings. ``one_task``: every block one task of every chain, after adaptation its
    groups of chains on threads (``ONE_TASK``). The
    caller holds the run folder's lock."""
    from .diagnostics import diagnostic_columns, run_threshold, tempering_diagnostics

    out = Path(out)
    batch = run.tempering_batch
    if block_steps < 1:
        raise RunError(f"a tempered run's blocks need at least one step (got {block_steps})")
    settings = replace(settings, chunk_size=tempered_chunk_size(run, block_steps))
    sampled = leg_muscles(trial.muscles, trial.leg)
    stat = resolve(parse_target(run.target), trial)
    conditions = conditions or SolverConditions(run.report, settings.reserve_weight)
    emg_info = emg_record(emg_info)
    manifest = open_plan(settings, run, trial, out, tempering_info(run, sampled), conditions, emg_info)
    manifest.update(extra_manifest or {})
    write_manifest(out, manifest)  # first: from here on the folder is a run folder
    write_trial_info(out, trial, manifest, emg_info, run.condition)
    write_manifest(out, manifest)
    remove_stale_temporaries(out)
    steps = run.samples // batch - 1  # make_replica_exchange refuses a partial last step
    evaluate = ChunkBlocks(out, trial, run.condition, stat, sampled, manifest, batch, run.pieces, block_steps,
                           conditions, steps, progress, keep=diagnostic_columns(trial))
    # after adaptation: groups of whole chains that hold whole pieces, in one task or a task each
    blocks = Blocks(map_fn, block_steps, math.gcd(run.chains, run.pieces), coupled_steps,
                    GroupThreads() if one_task else None)
    sampler = make_replica_exchange(run, len(sampled), evaluate, blocks)
    rungs = f"({run.edge_rungs} edge + {run.rungs})" if run.edge_rungs else f"{run.rungs}"
    log(f"replica exchange on {stat.spec.name}: {run.chains} chains x {rungs} rungs, {steps} steps "
        f"after the initial one ({run.samples} solves in {run.pieces} pieces a step, chunks of {block_steps} steps) -> {out}")
    try:
        draws = sampler.run(steps)
    finally:  # a killed run keeps (and records) the chunks finished before
        evaluate.flush()
    if evaluate.read_back:
        log(f"resumed: {evaluate.read_back} chunks read back from the folder, {evaluate.solved} solved")
    write_draws(out, trial.name, draws, manifest)
    record_file(out, manifest, write_states(out, trial.name, draws))
    manifest["complete"] = {**manifest.get("complete", {}), plan_key(trial.name, run.condition): True}
    write_manifest(out, manifest)
    diag = tempering_diagnostics(out, trial, run.condition, draws, stat.spec.name,
                                 run_threshold(out, trial, run.condition, run.reserve_threshold)[0],
                                 columns=evaluate.solved_columns())
    for w in diag["warnings"]:
        log(f"warning: {w}")
    return draws, manifest, diag
