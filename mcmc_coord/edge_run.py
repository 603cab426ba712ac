"""A replica-exchange run (``run.sampler = "tempering"``): the chain's solves are the run's chunks.

Every step of ``tempering.ReplicaExchange`` evaluates every replica's proposal in one batch. Here
that batch is cut into ``run.pieces`` chunks, each one task on the executor (``PieceTask``:
``runner.write_chunk`` solves it under the run's ``SolverConditions`` and writes its Parquet
results and weights; the target's statistic is taken from the float32 table it wrote). So every solved proposal, accepted or not, is a
result of the run, flagged in ``RUN/sampler/trial=<t>/draws.parquet`` by step, chain, rung,
temperature, acceptance and log target; nothing is solved twice.

Resume: the sampler is deterministic given the seed and the statistics. On a rerun a step whose
chunks verify against the manifest (row count, SHA-256) is read back from Parquet instead of
solved: the same float32 columns give the same statistic bit for bit, so the chain retraces
its path and continues where the killed run stopped. The stored weights are compared with the
chain's proposals, so a folder that does not match the chain is an error, never mixed in.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conditions import SolverConditions
from .config import RunConfig
from .errors import RunError
from .runner import (ChunkSpec, chunk_specs, pending_chunks, plan, plan_differences, relative_record,
                     remove_stale_temporaries, write_chunk, write_draws, write_trial_info)
from .samplers import expand_weights, leg_muscles
from .store import RunLayout, claim_run_folder, record_file, write_atomic, write_manifest
from .targets import TargetStatistic, parse_target, resolve
from .tempering import LinearTarget, ReplicaExchange, TemperingDraws


def piece_values(stat: TargetStatistic, path: Path) -> np.ndarray:
    """The statistic of every sample of a chunk file (its stored float32 columns)."""
    import pyarrow.parquet as pq

    return stat.from_table(pq.read_table(path, columns=list(stat.columns)))


@dataclass(frozen=True)
class PieceTask:
    """``task(spec, trial)``: solve and write one chunk, return its record and statistic."""

    statistic: TargetStatistic

    def __call__(self, spec: ChunkSpec, trial) -> dict:
        record, table = write_chunk(spec, trial)
        return {"record": record, "values": self.statistic.from_table(table)}  # the file's columns, not re-read


def make_replica_exchange(cfg: RunConfig, n_muscles: int, evaluate) -> ReplicaExchange:
    """The configured sampler (``run.*``), its evaluator given."""
    run = cfg.run
    spec = parse_target(run.target)
    sampler = ReplicaExchange(n_muscles, evaluate, target=LinearTarget(spec.sign, run.beta), levels=run.levels,
                              seed=run.seed, chains=run.chains, rungs=run.rungs, edge_rungs=run.edge_rungs,
                              beta_max=run.beta_max, k=run.proposal_size,
                              swap_every=run.swap_every, beta_min=run.beta_min, ladder=run.ladder,
                              proposal=run.proposal, proposal_tilt=run.proposal_tilt)
    sampler.adapt_steps = int(round(run.adapt_fraction * sampler.steps_for(run.samples)))  # raises if not whole steps
    return sampler


@dataclass
class ChunkEvaluator:
    """The sampler's ``evaluate(step, weights)``: a step's batch as ``pieces`` chunks of the run,
    read back when they verify, else solved through ``map_fn`` (results in any order)."""

    run: Path
    trial: object
    condition: str
    statistic: TargetStatistic
    sampled: tuple[str, ...]
    manifest: dict
    pieces: int
    map_fn: Callable
    conditions: SolverConditions = SolverConditions()
    total_steps: int = 0
    progress: Callable | None = None
    solved: int = field(default=0)  # chunks solved by this process (the rest were read back)
    read_back: int = field(default=0)

    def specs(self, step: int, weights: np.ndarray) -> list[ChunkSpec]:
        B = weights.shape[0]
        return chunk_specs(self.run, weights, self.condition, B // self.pieces, self.conditions,
                           first_index=step * self.pieces, first_sample=step * B)

    def __call__(self, step: int, leg_weights: np.ndarray) -> np.ndarray:
        weights = expand_weights(self.trial.muscles, self.sampled, leg_weights)
        specs = self.specs(step, weights)
        todo = pending_chunks(self.run, self.manifest, specs, self.trial.name)
        pending = {s.index for s in todo}
        values = {s.index: self._read_back(s) for s in specs if s.index not in pending}
        for out in self.map_fn(PieceTask(self.statistic), todo):
            record = relative_record(self.run, out["record"])
            self.manifest["chunks"][f"{record['trial']}/{record['condition']}/{record['index']:05d}"] = record
            values[record["index"]] = np.asarray(out["values"], dtype=float)
        if todo:
            write_manifest(self.run, self.manifest)  # once per step: the step's chunks are one unit of work
        self.solved += len(todo)
        self.read_back += len(specs) - len(todo)
        if self.progress:
            self.progress((step + 1) * self.pieces, (self.total_steps + 1) * self.pieces, (step + 1) * weights.shape[0])
        return np.concatenate([values[s.index] for s in specs])  # by chunk index, not completion order

    def _read_back(self, spec: ChunkSpec) -> np.ndarray:
        import pyarrow.parquet as pq

        key = spec.key(self.trial.name)
        stored = pq.read_table(key.weights_path(self.run))
        names = [f"w_{m}" for m in self.trial.muscles]
        held = np.column_stack([stored[n].to_numpy() for n in names])
        if not np.array_equal(stored["sample"].to_numpy(), spec.samples) or not np.array_equal(held, spec.weights):
            raise RunError(f"{key.weights_path(self.run)} holds other weight vectors than the chain proposes at this "
                           "step (the folder was changed, or the run is not the same); use another --out folder")
        return piece_values(self.statistic, key.results_path(self.run))


def tempering_info(cfg: RunConfig, sampled) -> dict:
    """The plan's sampler entry (settings only: the plan must be the same before and after)."""
    run = cfg.run
    spec = parse_target(run.target)
    return {"name": "tempering", "seed": run.seed, "levels": list(run.levels), "sampled_muscles": list(sampled),
            "target": run.target, "target_name": spec.name, "beta": run.beta, "chains": run.chains,
            "rungs": run.rungs, "edge_rungs": run.edge_rungs, "beta_max": run.beta_max,
            "proposal_size": run.proposal_size, "swap_every": run.swap_every,
            "ladder": run.ladder, "beta_min": run.beta_min, "adapt_fraction": run.adapt_fraction, "pieces": run.pieces,
            "proposal": run.proposal, "proposal_tilt": run.proposal_tilt}


def open_plan(cfg: RunConfig, trial, run: Path, info: dict, conditions: SolverConditions) -> dict:
    """The manifest with this run's plan, as ``runner.execute`` keeps it: a folder holding
    chunks of a different plan is refused. The weight vectors are the chain's (seed, settings,
    trial), not known before the run: the plan records that instead of their hash."""
    manifest = claim_run_folder(run) or {}
    this_plan = plan(cfg, trial, np.zeros((cfg.run.samples, 0)), cfg.run.condition, info, conditions)
    this_plan["weights_sha256"] = "replica exchange: determined by seed, settings and trial"
    key = f"{trial.name}/{cfg.run.condition}"
    plans = manifest.setdefault("plans", {})
    old = plans.get(key)
    if old is not None and old != this_plan and any(
            (r["trial"], r["condition"]) == (trial.name, cfg.run.condition) for r in manifest.get("chunks", {}).values()):
        raise RunError(f"{run} already holds a different {key} run (differs in: "
                       f"{', '.join(plan_differences(old, this_plan))}); use another --out folder, or remove that one")
    plans[key] = this_plan
    manifest.setdefault("chunks", {})
    manifest["config"] = cfg.to_dict()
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


def run_tempering(cfg: RunConfig, trial, out: Path, map_fn, conditions: SolverConditions | None = None, log=print,
                  progress=None, extra_manifest: dict | None = None) -> tuple[TemperingDraws, dict, dict]:
    """Run (or resume) a replica-exchange run into ``out``: (draws, manifest, diagnostics).
    ``conditions``: the run's solver conditions (default: report mode and reserve weight only).
    The caller holds the run folder's lock."""
    from .diagnostics import tempering_diagnostics

    run = cfg.run
    out = Path(out)
    batch = run.tempering_batch
    cfg = cfg.with_run(chunk_size=batch // run.pieces)  # a chunk is one piece of one step's batch
    sampled = leg_muscles(trial.muscles, trial.leg)
    stat = resolve(parse_target(run.target), trial)
    conditions = conditions or SolverConditions(run.report, cfg.reserves.weight)
    manifest = open_plan(cfg, trial, out, tempering_info(cfg, sampled), conditions)
    manifest.update(extra_manifest or {})
    write_manifest(out, manifest)  # first: from here on the folder is a run folder
    write_trial_info(out, trial, manifest)
    write_manifest(out, manifest)
    remove_stale_temporaries(out)
    steps = run.samples // batch - 1  # make_replica_exchange refuses a partial last step
    evaluate = ChunkEvaluator(out, trial, run.condition, stat, sampled, manifest, run.pieces, map_fn, conditions,
                              steps, progress)
    sampler = make_replica_exchange(cfg, len(sampled), evaluate)
    rungs = f"({run.edge_rungs} edge + {run.rungs})" if run.edge_rungs else f"{run.rungs}"
    log(f"replica exchange on {stat.spec.name}: {run.chains} chains x {rungs} rungs, {steps} steps "
        f"after the initial one ({run.samples} solves in chunks of {batch // run.pieces}) -> {out}")
    draws = sampler.run(steps)
    if evaluate.read_back:
        log(f"resumed: {evaluate.read_back} chunks read back from the folder, {evaluate.solved} solved")
    write_draws(out, trial.name, draws, manifest)
    record_file(out, manifest, write_states(out, trial.name, draws))
    manifest["complete"] = {**manifest.get("complete", {}), f"{trial.name}/{run.condition}": True}
    write_manifest(out, manifest)
    diag = tempering_diagnostics(out, trial, run.condition, draws, stat.spec.name)
    for w in diag["warnings"]:
        log(f"warning: {w}")
    return draws, manifest, diag
