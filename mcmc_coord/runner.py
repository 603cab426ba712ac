"""A Monte Carlo run: weight vectors -> chunks of batched solves -> Parquet, resumable.

The run is cut into chunks of samples. Each chunk is one pure computation
(``compute_chunk``: solve, contact forces, two Parquet files written atomically) that any
``map``-like executor can run: the builtin ``map`` in-process, or a dask cluster (``workers/``).
The manifest records the plan (trial, condition, sampler, seed, sample count, chunking, a hash
of the weights) and each finished chunk with its row count and SHA-256. Running the same command
on the same folder again skips chunks that verify and recomputes the rest, so an interrupted
run ends with every sample exactly once.
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .config import RunConfig
from .contact import joint_loads
from .errors import RunError
from .solve import solve_window
from .store import ChunkKey, read_manifest, result_table, verify_chunk, weights_table, write_atomic, write_manifest
from .trial import PreparedTrial



@dataclass(frozen=True)
class ChunkSpec:
    run: str
    condition: str
    index: int
    samples: np.ndarray  # sample numbers
    weights: np.ndarray  # (n, M) per-muscle weights
    report: str = "consistent"
    reserve_weight: float = 1.0
    lower: np.ndarray | None = None  # (F, M) activation bounds (EMG constraints)
    upper: np.ndarray | None = None

    def key(self, trial_name: str) -> ChunkKey:
        return ChunkKey(trial_name, self.condition, self.index)


def compute_chunk(trial: PreparedTrial, spec: ChunkSpec) -> dict:
    """Solve one chunk and write its results and weights. Returns the manifest record."""
    t0 = time.perf_counter()
    bounds = None if spec.lower is None else (spec.lower, spec.upper)
    sol = solve_window(trial, spec.weights, reserve_weight=spec.reserve_weight, bounds=bounds, report=spec.report)
    if not sol.converged.all():
        bad = int((~sol.converged).sum())
        raise RuntimeError(f"chunk {spec.index}: {bad} (sample, frame) problems did not converge")
    loads = joint_loads(trial, sol.actuator_forces(spec.report))
    key = spec.key(trial.name)
    res = write_atomic(result_table(trial, spec.condition, spec.samples, sol, loads, spec.report), key.results_path(Path(spec.run)))
    wts = write_atomic(weights_table(trial, spec.samples, spec.weights), key.weights_path(Path(spec.run)))
    return {"index": spec.index, "trial": trial.name, "condition": spec.condition,
            "first_sample": int(spec.samples[0]), "samples": int(spec.samples.size),
            "results": res, "weights": wts, "seconds": round(time.perf_counter() - t0, 3),
            "max_moment_residual": float(sol.moment_residual.max()),
            "max_iterations": int(sol.iterations.max())}


def run_chunk(spec: ChunkSpec, trial: PreparedTrial) -> dict:
    """The task form ``(item, trial)`` every executor runs."""
    return compute_chunk(trial, spec)


def inline_map(trial: PreparedTrial) -> Callable:
    """An executor without a cluster: ``task(item, trial)`` for each item, in this process."""
    def map_fn(task, items):
        for item in items:
            yield task(item, trial)
    return map_fn


def weights_digest(weights: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(weights, dtype=np.float64).tobytes()).hexdigest()


def plan(cfg: RunConfig, trial: PreparedTrial, weights: np.ndarray, condition: str, sampler_info: dict) -> dict:
    return {
        "trial": trial.name, "dataset": cfg.trial.dataset, "condition": condition,
        "samples": int(weights.shape[0]), "chunk_size": cfg.run.chunk_size, "report": cfg.run.report,
        "reserve_weight": cfg.reserves.weight, "weights_sha256": weights_digest(weights),
        "trial_cache_key": trial.meta.get("cache_key", ""), "sampler": sampler_info,
        "effects": trial.meta.get("effects", []),
    }


def chunk_specs(run: Path, weights: np.ndarray, condition: str, chunk_size: int, report: str,
                reserve_weight: float, bounds=None) -> list[ChunkSpec]:
    specs = []
    for index, start in enumerate(range(0, weights.shape[0], chunk_size)):
        samples = np.arange(start, min(start + chunk_size, weights.shape[0]))
        lower, upper = (None, None) if bounds is None else bounds
        specs.append(ChunkSpec(str(run), condition, index, samples, weights[samples], report, reserve_weight,
                               lower, upper))
    return specs


def pending_chunks(run: Path, manifest: dict | None, specs: list[ChunkSpec], trial_name: str) -> list[ChunkSpec]:
    """Chunks without a verified file (missing, truncated or corrupted ones are redone)."""
    done = {}
    if manifest:
        for rec in manifest.get("chunks", {}).values():
            done[(rec["trial"], rec["condition"], rec["index"])] = rec
    todo = []
    for spec in specs:
        rec = done.get((trial_name, spec.condition, spec.index))
        if rec and verify_chunk(Path(rec["results"]["path"]), rec["results"]["rows"], rec["results"]["sha256"]) \
                and verify_chunk(Path(rec["weights"]["path"]), rec["weights"]["rows"], rec["weights"]["sha256"]):
            continue
        todo.append(spec)
    return todo


class RunLock:
    """One run at a time per folder: ``RUN/.lock`` holds the owner's pid; a dead owner's lock is taken over."""

    def __init__(self, run: Path):
        self.path = Path(run) / ".lock"

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            owner = int(self.path.read_text().strip() or 0)
        except (FileNotFoundError, ValueError):
            owner = 0
        if owner and owner != os.getpid() and _alive(owner):
            raise RunError(f"{self.path.parent} is in use by another run (pid {owner}); wait for it or use another --out")
        self.path.write_text(str(os.getpid()))
        return self

    def __exit__(self, *exc):
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def write_draws(run: Path, trial_name: str, draws) -> Path:
    """Chain provenance of every sample (chain, step, log target), for the diagnostics."""
    import pyarrow as pa

    table = pa.table({"sample": np.arange(draws.chain.size, dtype=np.int32), "chain": draws.chain.astype(np.int32),
                      "step": draws.step.astype(np.int64), "log_target": draws.log_target})
    path = Path(run) / "sampler" / f"trial={trial_name}" / "draws.parquet"
    write_atomic(table, path)
    return path


def write_trial_info(run: Path, trial: PreparedTrial) -> Path:
    """What analysis needs of the trial besides the results (time, GRF, body weight, names)."""
    import json

    info = {"name": trial.name, "leg": trial.leg, "body_weight_n": trial.body_weight_n, "time": trial.time.tolist(),
            "grf_vertical": trial.grf_vertical.tolist(), "muscles": list(trial.muscles),
            "coordinates": list(trial.coordinates), "joints": list(trial.joints), "tendon": trial.tendon,
            "max_isometric_force": trial.max_isometric_force.tolist(), "effects": trial.meta.get("effects", []),
            "cache_key": trial.meta.get("cache_key", "")}
    path = Path(run) / "trials" / f"{trial.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(info))
    tmp.replace(path)
    return path


def _remove_stale_temporaries(run: Path) -> None:
    """Temporary files of a killed run (never valid results: they were not renamed)."""
    for tmp in list(run.glob("results/**/.chunk-*.tmp")) + list(run.glob("weights/**/.chunk-*.tmp")):
        tmp.unlink(missing_ok=True)


def execute(cfg: RunConfig, trial: PreparedTrial, weights: np.ndarray, run: Path, *, condition: str,
            sampler_info: dict, map_fn: Callable[[Callable, Iterable], Iterable] | None = None,
            task: Callable | None = None, bounds=None, progress=None, extra_manifest: dict | None = None) -> dict:
    """Run (or resume) every chunk; returns the final manifest.

    ``map_fn(task, specs)`` yields ``task(spec, trial)`` records as chunks finish, in any order
    (default: in this process); a distributed executor finds the trial already on its workers.
    """
    run = Path(run)
    this_plan = plan(cfg, trial, weights, condition, sampler_info)
    manifest = read_manifest(run) or {}
    runs = manifest.setdefault("plans", {})
    plan_key = f"{trial.name}/{condition}"
    if plan_key in runs and runs[plan_key] != this_plan:
        diff = sorted(k for k in this_plan if runs[plan_key].get(k) != this_plan[k])
        raise RunError(f"{run} already holds a different {plan_key} run (differs in: {', '.join(diff)}); "
                       "use another --out folder, or remove that one")
    runs[plan_key] = this_plan
    manifest.setdefault("chunks", {})
    manifest.update(extra_manifest or {})
    manifest["config"] = cfg.to_dict()
    write_trial_info(run, trial)
    specs = chunk_specs(run, weights, condition, cfg.run.chunk_size, cfg.run.report, cfg.reserves.weight, bounds)
    todo = pending_chunks(run, manifest, specs, trial.name)
    write_manifest(run, manifest)
    map_fn = map_fn or inline_map(trial)
    task = task or run_chunk
    _remove_stale_temporaries(run)
    finished = len(specs) - len(todo)
    if progress:
        progress(finished, len(specs), weights.shape[0] * finished // max(len(specs), 1))
    for record in map_fn(task, todo):
        manifest["chunks"][f"{record['trial']}/{record['condition']}/{record['index']:05d}"] = record
        write_manifest(run, manifest)
        finished += 1
        if progress:
            progress(finished, len(specs), sum(r["samples"] for r in manifest["chunks"].values()
                                               if r["trial"] == trial.name and r["condition"] == condition))
    manifest["complete"] = {**manifest.get("complete", {}), plan_key: True}
    write_manifest(run, manifest)
    return manifest
