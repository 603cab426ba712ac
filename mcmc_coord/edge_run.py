"""A replica-exchange run (``run.sampler = "tempering"``): the chain's solves are the run's chunks.

Every step of ``tempering.ReplicaExchange`` evaluates every replica's proposal in one batch. Here
that batch is cut into ``run.pieces`` chunks (``runner.write_chunk`` solves each under the run's
``SolverConditions`` and writes its Parquet results and weights; the target's statistic is taken
from the float32 table it wrote). So every solved proposal, accepted or not, is a result of the
run, flagged in ``RUN/sampler/trial=<t>/draws.parquet`` by step, chain, rung, temperature,
acceptance and log target; nothing is solved twice.

The chain runs in blocks of ``BLOCK_STEPS`` steps inside the executor's tasks
(``tempering.Blocks``): no round trip per step. While the ladder adapts a block holds every chain
(one task); after that ``gcd(chains, pieces)`` tasks of whole chains run side by side, each
solving its own chunks of every step. The chunks are the same as a step-by-step run's (one
``write_chunk`` per piece), so the chain and every stored value are too, whatever the executor.
The manifest is written once per block, from this process.

Resume: the sampler is deterministic given the seed and the statistics. On a rerun a chunk that
verifies against the manifest (row count, SHA-256) is read back from Parquet instead of solved:
the same float32 columns give the same statistic bit for bit, so the chain retraces its path
and continues where the killed run stopped (a killed run's last, unfinished block is solved
again). The stored weights are compared with the chain's proposals, so a folder that does not
match the chain is an error, never mixed in.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conditions import SolverConditions
from .config import RunSpec
from .errors import RunError
from .runner import (ChunkSpec, RunSettings, chunk_specs, open_run_plan, pending_chunks, plan, relative_record,
                     emg_record, remove_stale_temporaries, write_chunk, write_draws, write_trial_info)
from .samplers import expand_weights, leg_muscles
from .store import ChunkKey, RunLayout, plan_key, record_file, write_atomic, write_manifest
from .targets import TargetStatistic, resolve
from .target_spec import parse_target
from .tempering import Blocks, LinearTarget, ReplicaExchange, TemperingDraws

#: steps per block task: a killed run redoes at most this many steps; each block is one round
#: trip (its state, about N x 60 bytes, travels both ways)
BLOCK_STEPS = 20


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
class PieceSolver:
    """A block task's evaluator (``tempering.BlockPart``), called there with the trial: the
    chunks of the given batch rows of a step, read back when they verify against ``records``
    (the manifest's, sent along), else solved and written; new records are kept for the caller."""

    run: str
    condition: str
    statistic: TargetStatistic
    sampled: tuple[str, ...]
    batch: int
    pieces: int
    conditions: SolverConditions
    records: dict  # manifest key -> record, of this block's chunks
    new: list = field(default_factory=list)
    solved: int = 0
    read_back: int = 0

    def __call__(self, step: int, first_row: int, leg_weights: np.ndarray, trial) -> np.ndarray:
        size = self.batch // self.pieces
        weights = expand_weights(trial.muscles, self.sampled, leg_weights)
        specs = chunk_specs(Path(self.run), weights, self.condition, size, self.conditions,
                            first_index=step * self.pieces + first_row // size, first_sample=step * self.batch + first_row)
        todo = {s.index for s in pending_chunks(Path(self.run), {"chunks": self.records}, specs, trial.name)}
        values = []
        for spec in specs:
            if spec.index not in todo:
                values.append(self._read_back(spec, trial))
                self.read_back += 1
                continue
            record, table = write_chunk(spec, trial)
            self.new.append(relative_record(Path(self.run), record))
            values.append(self.statistic.from_table(table))  # the file's columns, not re-read
            self.solved += 1
        return np.concatenate(values)

    def _read_back(self, spec: ChunkSpec, trial) -> np.ndarray:
        import pyarrow.parquet as pq

        run = Path(self.run)
        key = spec.key(trial.name)
        stored = pq.read_table(key.weights_path(run))
        names = [f"w_{m}" for m in trial.muscles]
        held = np.column_stack([stored[n].to_numpy() for n in names])
        if not np.array_equal(stored["sample"].to_numpy(), spec.samples) or not np.array_equal(held, spec.weights):
            raise RunError(f"{key.weights_path(run)} holds other weight vectors than the chain proposes at this "
                           "step (the folder was changed, or the run is not the same); use another --out folder")
        return piece_values(self.statistic, key.results_path(run))


@dataclass
class ChunkBlocks:
    """The sampler's ``BlockEvaluator``: a ``PieceSolver`` per block task, with the manifest's
    records of its chunks; the new records go into the manifest once per block."""

    run: Path
    trial_name: str
    condition: str
    statistic: TargetStatistic
    sampled: tuple[str, ...]
    manifest: dict
    batch: int
    pieces: int
    conditions: SolverConditions = SolverConditions()
    total_steps: int = 0
    progress: Callable | None = None
    solved: int = field(default=0)  # chunks solved (the rest were read back)
    read_back: int = field(default=0)

    def part(self, first: int, last: int, rows: np.ndarray) -> PieceSolver:
        size = self.batch // self.pieces
        if rows[0] % size or rows.size % size:
            raise RunError(f"a block's rows {rows[0]}..{rows[-1]} are not whole chunks of {size}")
        chunks = {ChunkKey(self.trial_name, self.condition, t * self.pieces + p).manifest_key
                  for t in range(first, last + 1) for p in range(rows[0] // size, (rows[-1] + 1) // size)}
        records = {k: r for k, r in self.manifest["chunks"].items() if k in chunks}
        return PieceSolver(str(self.run), self.condition, self.statistic, self.sampled, self.batch, self.pieces,
                           self.conditions, records)

    def finished(self, last: int, parts: list) -> None:
        for part in parts:
            for record in part.new:
                self.manifest["chunks"][ChunkKey(record["trial"], record["condition"], record["index"]).manifest_key] = record
            self.solved += part.solved
            self.read_back += part.read_back
        if any(part.new for part in parts):
            write_manifest(self.run, self.manifest)  # once per block: its chunks are one unit of work
        if self.progress:
            self.progress((last + 1) * self.pieces, (self.total_steps + 1) * self.pieces, (last + 1) * self.batch)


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
    """``RUN/sampler/trial=<t>/states.parquet``: the sample each replica holds after each step."""
    import pyarrow as pa

    T, C, R = draws.state.shape
    step, chain, rung = np.meshgrid(np.arange(T), np.arange(C), np.arange(R), indexing="ij")
    table = pa.table({"step": step.reshape(-1).astype(np.int64), "chain": chain.reshape(-1).astype(np.int32),
                      "rung": rung.reshape(-1).astype(np.int32), "sample": draws.state.reshape(-1).astype(np.int64)})
    path = RunLayout(run).states(trial_name)
    write_atomic(table, path)
    return path


def run_tempering(settings: RunSettings, run: RunSpec, trial, out: Path, map_fn, conditions: SolverConditions | None = None, log=print,
                  progress=None, extra_manifest: dict | None = None,
                  block_steps: int = BLOCK_STEPS, emg_info: dict | None = None) -> tuple[TemperingDraws, dict, dict]:
    """Run (or resume) a replica-exchange run into ``out``: (draws, manifest, diagnostics).
    ``conditions``: the run's solver conditions (default: report mode and reserve weight only).
    ``emg_info``: an EMG-constrained run's EMG record (route, scales) for its plan and trial info.
    ``map_fn(task, items)`` yields ``task(item, trial)``; the chain runs in blocks of
    ``block_steps`` steps inside its tasks. ``settings``: the run's, with a chunk size of one
    piece of a step's batch (``run.tempering_batch // run.pieces``); ``run``: the sampler's
    settings. The caller holds the run folder's lock."""
    from .diagnostics import run_threshold, tempering_diagnostics

    out = Path(out)
    batch = run.tempering_batch
    if settings.chunk_size != batch // run.pieces:
        raise RunError(f"a tempered run's chunk is one piece of a step's batch ({batch // run.pieces}), "
                       f"not {settings.chunk_size}")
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
    evaluate = ChunkBlocks(out, trial.name, run.condition, stat, sampled, manifest, batch, run.pieces, conditions,
                           steps, progress)
    # after adaptation: tasks of whole chains that hold whole chunks
    blocks = Blocks(map_fn, block_steps, math.gcd(run.chains, run.pieces))
    sampler = make_replica_exchange(run, len(sampled), evaluate, blocks)
    rungs = f"({run.edge_rungs} edge + {run.rungs})" if run.edge_rungs else f"{run.rungs}"
    log(f"replica exchange on {stat.spec.name}: {run.chains} chains x {rungs} rungs, {steps} steps "
        f"after the initial one ({run.samples} solves in chunks of {batch // run.pieces}) -> {out}")
    draws = sampler.run(steps)
    if evaluate.read_back:
        log(f"resumed: {evaluate.read_back} chunks read back from the folder, {evaluate.solved} solved")
    write_draws(out, trial.name, draws, manifest)
    record_file(out, manifest, write_states(out, trial.name, draws))
    manifest["complete"] = {**manifest.get("complete", {}), plan_key(trial.name, run.condition): True}
    write_manifest(out, manifest)
    diag = tempering_diagnostics(out, trial, run.condition, draws, stat.spec.name,
                                 run_threshold(out, trial, run.condition, run.reserve_threshold)[0])
    for w in diag["warnings"]:
        log(f"warning: {w}")
    return draws, manifest, diag
