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
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterable

import numpy as np

from .conditions import SolverConditions
from .datasets import ensure_inside
from .errors import PreparedTrialError, RunError
from .solve import require_optimal, simulate
from .store import (ChunkKey, RunLayout, arrow_table, claim_run_folder, plan_key, read_chunk_file, record_file,
                    result_columns, verify_chunk, weights_table, write_atomic, write_json_atomic, write_manifest)
from .trial import PreparedTrial


@dataclass(frozen=True)
class ChunkSpec:
    """One chunk of a run: its samples and weights, and the run's solver conditions (report mode,
    reserve weight, activation bounds, EMG ties, contact term, calibrated strengths)."""
    run: str
    condition: str
    index: int
    samples: np.ndarray  # sample numbers
    weights: np.ndarray  # (n, M) per-muscle weights
    conditions: SolverConditions = SolverConditions()
    #: result columns handed back with the record (``record["columns"]``, numpy), so that the
    #: run's diagnostics need not read the files back
    keep: tuple[str, ...] = ()

    def key(self, trial_name: str) -> ChunkKey:
        return ChunkKey(trial_name, self.condition, self.index)


def compute_chunk(spec: ChunkSpec, trial: PreparedTrial) -> dict:
    """The task every executor runs, ``task(item, trial)``: solve one chunk, check that every
    solution is optimal (moments matched and KKT stationarity, not only "converged"), write its
    results and weights. Returns the manifest record, with the solver's residuals and fallbacks."""
    return write_chunk(spec, trial)[0]


def write_chunk(spec: ChunkSpec, trial: PreparedTrial):
    """``compute_chunk``'s work, returning (record, the results table as written): a caller that
    needs statistics of the results takes them from the table instead of reading the file back."""
    t0 = time.perf_counter()
    sim = require_optimal(simulate(trial, spec.conditions.problem(spec.weights)), f"chunk {spec.index}")
    key = spec.key(trial.name)
    columns = result_columns(trial, spec.samples, sim.solution, sim.loads, spec.conditions.report)
    table = arrow_table(columns)
    res = write_atomic(table, key.results_path(Path(spec.run)))
    wts = write_atomic(weights_table(trial, spec.samples, spec.weights), key.weights_path(Path(spec.run)))
    record = {"index": spec.index, "trial": trial.name, "condition": spec.condition,
              "first_sample": int(spec.samples[0]), "samples": int(spec.samples.size),
              "results": res, "weights": wts, "seconds": round(time.perf_counter() - t0, 3), **sim.residuals()}
    if spec.keep:  # copies: a column may be a row of a bigger transposed block
        record["columns"] = {name: np.array(columns[name]) for name in spec.keep}
    return record, table


def solved_columns(manifest: dict, trial_name: str, condition: str, kept: dict,
                   names: tuple[str, ...] | None = None) -> dict | None:
    """The columns the chunks handed back (``kept``: chunk index -> its ``ChunkSpec.keep``
    columns; ``names``: those to join, default all), joined in chunk order as the files are read,
    when every chunk of the (trial, condition) was solved by this call; None when some were done
    before (a resumed run reads its files)."""
    indices = sorted(int(r["index"]) for r in manifest["chunks"].values()
                     if (r["trial"], r["condition"]) == (trial_name, condition))
    if not indices or sorted(kept) != indices:
        return None
    names = tuple(kept[indices[0]]) if names is None else names
    return {name: np.concatenate([kept[i][name] for i in indices]) for name in names} if names else None


def inline_map(trial: PreparedTrial) -> Callable:
    """An executor without a cluster: ``task(item, trial)`` for each item, in this process."""
    def map_fn(task, items):
        for item in items:
            yield task(item, trial)
    return map_fn


@dataclass(frozen=True)
class TrialRef:
    """Where a worker finds the run's trial without the client: the prepare-cache entry (an
    absolute path on a filesystem the workers share), its cache key, and the effects the client
    applied after prepare. Small and picklable, unlike the trial itself; used when the scattered
    copy is lost (every worker holding it left) or cannot reach a worker."""

    folder: str  # absolute prepared-trial folder in the cache
    cache_key: str
    name: str  # the trial's name after effects: a check that the same effects were applied
    effects: object = None  # config.EffectSpec, applied after loading; None: no effects
    knee_intercondylar_m: float | None = None  # [reactions] knee_intercondylar_m when not the default

    def load(self) -> PreparedTrial:
        from .effects import apply_effects

        try:
            trial = PreparedTrial.load(self.folder)
        except PreparedTrialError as exc:
            raise PreparedTrialError(f"{exc} (the cache must be on a filesystem every worker sees at the "
                                     "same absolute path)") from None
        if trial.cache_key != self.cache_key:
            raise PreparedTrialError(f"{self.folder} holds another preparation of {trial.name} than the run's "
                                     f"(cache key {trial.cache_key[:16]} != {self.cache_key[:16]})")
        trial = apply_effects(trial, self.effects) if self.effects is not None else trial
        if self.knee_intercondylar_m is not None:  # recorded by workflows.prepare, not in the cache entry
            trial.meta["knee_intercondylar_m"] = self.knee_intercondylar_m
        if trial.name != self.name:
            raise PreparedTrialError(f"{self.folder}: loaded as {trial.name}, the run's trial is {self.name}")
        return trial


_LOADED: dict[tuple, PreparedTrial] = {}


def loaded_trial(ref: TrialRef) -> PreparedTrial:
    """The referenced trial, read once per process (a worker runs many chunks of one trial)."""
    key = (ref.folder, ref.cache_key, ref.name)
    found = _LOADED.get(key)  # one lookup: a local cluster's threads share the dictionary
    if found is None:
        found = ref.load()
        _LOADED.clear()  # runs (cohort members) follow each other: keep only the current trial
        _LOADED[key] = found
    return found


def with_trial(item, task: Callable, trial: PreparedTrial | None = None, ref: TrialRef | None = None):
    """A task as a cluster runs it: ``task(item, trial)`` with the scattered trial when the
    scheduler handed one over, else with the trial ``ref`` points to."""
    if trial is None:
        if ref is None:
            raise RunError("a task reached a worker without its trial and without a cache reference")
        trial = loaded_trial(ref)
    return task(item, trial)


def weights_digest(weights: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(weights, dtype=np.float64).tobytes()).hexdigest()


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@dataclass(frozen=True)
class RunSettings:
    """What a run folder records of its configuration: the plan's values (dataset, chunk size,
    report mode, reserve weight, every setting that can change a result) and the configuration
    itself for the manifest. ``workflows.run.run_settings`` makes it from a ``RunConfig``."""

    dataset: str
    chunk_size: int
    report: str
    reserve_weight: float
    config: dict = field(default_factory=dict)  # the configuration as a table (``RunConfig.to_dict``)

    @property
    def settings(self) -> dict:
        return plan_settings(self.config)


def plan_settings(config: dict) -> dict:
    """Every configuration value that can change a result, as dotted keys (``emg.tolerance``),
    from the configuration's table. Only its name and file location are left out: a renamed or
    moved copy of the same settings resumes."""
    import json

    raw = {k: v for k, v in config.items() if k not in ("name", "source")}
    # JSON round trip: tuples become lists, as they read back from the manifest
    flat = json.loads(json.dumps(_flatten(raw), default=str))
    flat.pop("run.reserve_threshold", None)  # flags solutions, changes none
    return flat


def plan(run_settings: RunSettings, trial: PreparedTrial, weights: np.ndarray, condition: str, sampler_info: dict,
         conditions: SolverConditions | None = None) -> dict:
    """What a run folder's (trial, condition) holds. A resume must match it exactly: the weights,
    the activation bounds (EMG file content and tolerance, floors), the EMG ties, the prepared
    trial and every setting (the contact term and calibrated strengths are settings)."""
    bounds, ties = (None, None) if conditions is None else (conditions.bounds, conditions.ties)
    bounds_digest = "" if bounds is None else hashlib.sha256(
        b"".join(np.ascontiguousarray(b, dtype=np.float64).tobytes() for b in bounds)).hexdigest()
    extra = {}
    if ties is not None:  # EMG-derived ratios depend on the EMG file's content, like the bounds
        extra["ties_sha256"] = hashlib.sha256(np.ascontiguousarray(ties.ratio, dtype=np.float64).tobytes()).hexdigest()
    if trial.meta.get("calibrated"):  # the calibrated configuration's file and SHA-256 (workflows.prepare)
        extra["calibrated"] = trial.meta["calibrated"]
    return {**extra,
        "trial": trial.name, "dataset": run_settings.dataset, "condition": condition,
        "samples": int(weights.shape[0]), "chunk_size": run_settings.chunk_size, "report": run_settings.report,
        "reserve_weight": run_settings.reserve_weight, "weights_sha256": weights_digest(weights),
        "bounds_sha256": bounds_digest,
        "trial_cache_key": trial.cache_key, "sampler": sampler_info,
        "effects": trial.effects, "settings": run_settings.settings,
    }


def plan_differences(old: dict, new: dict) -> list[str]:
    """The plan keys (and dotted settings) in which two plans differ."""
    keys = sorted(k for k in set(old) | set(new) if k != "settings" and old.get(k) != new.get(k))
    a, b = old.get("settings", {}), new.get("settings", {})
    return keys + sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def grows(old: dict, new: dict, weights: np.ndarray) -> bool:
    """Whether plan ``new`` only adds samples to ``old`` (``--samples`` raised, nothing else
    changed): every other key equal, and ``old``'s weights the first rows of ``new``'s, i.e. the
    sampler's seeded stream continued. The added samples then extend the run in its folder."""
    return (set(plan_differences(old, new)) <= {"samples", "weights_sha256", "run.samples"}
            and new["samples"] > old["samples"]
            and weights_digest(weights[:old["samples"]]) == old["weights_sha256"])


def chunk_specs(run: Path, weights: np.ndarray, condition: str, chunk_size: int, conditions: SolverConditions,
                first_index: int = 0, first_sample: int = 0, keep: tuple[str, ...] = ()) -> list[ChunkSpec]:
    """``weights`` cut into chunks of ``chunk_size``, numbered from ``first_index``, their samples
    from ``first_sample`` (a tempered run's step is a slice of the run); ``keep``: result columns
    each chunk hands back (``ChunkSpec.keep``)."""
    run = os.path.abspath(run)  # workers write the chunks: a relative path would land in their cwd
    specs = []
    for k, start in enumerate(range(0, weights.shape[0], chunk_size)):
        rows = np.arange(start, min(start + chunk_size, weights.shape[0]))
        specs.append(ChunkSpec(run, condition, first_index + k, first_sample + rows, weights[rows], conditions, keep))
    return specs


def pending_chunks(run: Path, manifest: dict | None, specs: list[ChunkSpec], trial_name: str) -> list[ChunkSpec]:
    """Chunks without a verified file (missing, truncated or corrupted ones are redone).

    Files are looked for where this folder's layout puts them, never at a path stored in the
    manifest: a copied run folder is verified against its own files."""
    done = {}
    if manifest:
        for rec in manifest.get("chunks", {}).values():
            done[(rec["trial"], rec["condition"], rec["index"])] = rec
    todo = []
    for spec in specs:
        rec = done.get((trial_name, spec.condition, spec.index))
        key = spec.key(trial_name)
        if rec and rec["samples"] == spec.samples.size and verify_chunk(key.results_path(run), rec["results"]["rows"], rec["results"]["sha256"]) \
                and verify_chunk(key.weights_path(run), rec["weights"]["rows"], rec["weights"]["sha256"]):
            continue
        todo.append(spec)
    return todo


#: plan entries that decide a trial's weight vectors and how they are cut into chunk files
WEIGHT_KEYS = ("samples", "chunk_size", "weights_sha256", "sampler")


def refuse_other_weights(run: Path, manifest: dict, todo: list[ChunkSpec], trial_name: str, condition: str,
                         this_plan: dict) -> None:
    """A weights chunk is one file per (trial, index), shared by the trial's conditions, and the
    readers pair two conditions sample by sample (``analysis.compare``): a pending chunk whose
    weights differ from the ones another condition recorded at that index is a ``RunError``,
    raised before anything is written. Rewriting it would break the other condition's SHA-256
    check and pair results of different weight vectors."""
    others = {}
    for rec in manifest.get("chunks", {}).values():
        if rec["trial"] == trial_name and rec["condition"] != condition:
            others.setdefault(int(rec["index"]), rec)
    for spec in todo:
        rec = others.get(spec.index)
        if rec is None:
            continue
        try:
            table = read_chunk_file(run, rec, "weights")
        except RunError:
            continue  # already damaged: that condition recomputes it on its own rerun
        stored = np.column_stack([table[c].to_numpy() for c in table.column_names if c.startswith("w_")])
        if np.array_equal(table["sample"].to_numpy(), spec.samples) and stored.shape == spec.weights.shape \
                and np.array_equal(stored, spec.weights):
            continue
        old = manifest.get("plans", {}).get(plan_key(trial_name, rec["condition"]), {})
        diff = [k for k in plan_differences(old, this_plan)
                if k in WEIGHT_KEYS or (k.startswith("run.") and k != "run.condition")]
        raise RunError(f"{run} holds {trial_name} under condition {rec['condition']} with other weight vectors "
                       f"(differs in: {', '.join(diff) or 'weights'}); a trial's conditions share theirs, sample by "
                       f"sample: run {condition} with the same seed, samples and chunk size, or into another --out")


def relative_record(run: Path, record: dict) -> dict:
    """A chunk record with its file paths relative to the run folder (the folder can move)."""
    record = dict(record)
    for part in ("results", "weights"):
        entry = dict(record[part])
        path = Path(entry["path"])
        if path.is_absolute() and path.is_relative_to(run.resolve()):
            entry["path"] = path.relative_to(run.resolve()).as_posix()
        record[part] = entry
    return record


def write_draws(run: Path, trial_name: str, draws, manifest: dict | None = None) -> Path:
    """Chain provenance of every sample, for the diagnostics: chain, step, log target; a
    replica-exchange run adds rung, inverse temperature, temperature, accepted and the statistic
    (``draws.provenance()``)."""
    table = arrow_table({"sample": np.arange(draws.chain.size, dtype=np.int32),
                         **{k: np.asarray(v) for k, v in draws.provenance().items()}})
    path = RunLayout(run).draws(trial_name)
    write_atomic(table, path)
    if manifest is not None:  # recorded, so readers verify it
        record_file(run, manifest, path)
    return path


def write_trial_info(run: Path, trial: PreparedTrial, manifest: dict, emg: dict | None = None,
                     condition: str = "") -> Path:
    """What analysis needs of the trial besides the results (time, GRF, body weight, names), and
    per EMG-constrained condition its EMG record (``emg``: route, scales), kept across rewrites;
    recorded with its SHA-256 in ``manifest`` (readers verify it like a chunk)."""
    import json

    path = RunLayout(run).trial_info(trial.name)
    kept = {}
    if path.is_file():
        try:
            kept = json.loads(path.read_text()).get("emg", {})
        except (OSError, ValueError):
            kept = {}
    if emg is not None:
        kept[condition] = emg
    info = {"name": trial.name, "leg": trial.leg, "body_weight_n": trial.body_weight_n, "time": trial.time.tolist(),
            "grf_vertical": trial.grf_vertical.tolist(), "muscles": list(trial.muscles),
            "coordinates": list(trial.coordinates), "joints": list(trial.joints), "tendon": trial.tendon,
            # every model coordinate's value per frame (rad, m): an exported states file plays in the GUI
            "all_coordinates": list(trial.all_coordinates), "q": np.asarray(trial.q, dtype=float).tolist(),
            "max_isometric_force": trial.max_isometric_force.tolist(), "effects": trial.effects,
            "cache_key": trial.cache_key}
    if kept:
        info["emg"] = kept
    if trial.meta.get("calibrated"):  # a calibrated configuration's (uncalibrated trial infos are unchanged)
        info["calibrated"] = trial.meta["calibrated"]
    path = write_json_atomic(path, info)
    record_file(run, manifest, path)
    return path


def emg_record(emg_info: dict | None) -> dict | None:
    """The EMG record (route, scales) of an EMG-constrained run as plain JSON values, as the plan
    and the trial info keep it (None for other runs)."""
    import json

    return None if emg_info is None else json.loads(json.dumps(emg_info, default=str))


def remove_stale_temporaries(run: Path) -> None:
    """Temporary files of a killed run (never valid results: they were not renamed)."""
    layout = RunLayout(run)
    for tmp in list(layout.results_folder.glob("**/.chunk-*.tmp")) + list(layout.weights_folder.glob("**/.chunk-*.tmp")):
        tmp.unlink(missing_ok=True)


def open_run_plan(run: Path, trial_name: str, condition: str, this_plan: dict, config: dict,
                  grown: Callable[[dict], bool] = lambda old: False) -> dict:
    """The manifest of the claimed run folder ``run`` (never another tool's folder, nor one with
    links or stale chunks) with ``this_plan`` as the (trial, condition)'s plan and ``config`` as
    the run's configuration table, in memory: the caller writes it. A different stored plan with
    chunks is a ``RunError`` (never two settings in one folder), unless ``grown(old)`` says the new
    plan only continues it (``grows``: its completion mark is dropped, its last chunk may be
    redone). A plan that failed before its first chunk holds nothing: the new one replaces it."""
    manifest = claim_run_folder(run) or {}
    plans = manifest.setdefault("plans", {})
    key = plan_key(trial_name, condition)
    old = plans.get(key)
    if old is not None and old != this_plan and any(
            (r["trial"], r["condition"]) == (trial_name, condition) for r in manifest.get("chunks", {}).values()):
        if not grown(old):
            raise RunError(f"{run} already holds a different {key} run (differs in: "
                           f"{', '.join(plan_differences(old, this_plan))}); use another --out folder, or remove that one")
        manifest.setdefault("complete", {}).pop(key, None)
    plans[key] = this_plan
    manifest.setdefault("chunks", {})
    manifest["config"] = config
    return manifest


def execute(run_settings: RunSettings, trial: PreparedTrial, weights: np.ndarray, run: Path, *, condition: str,
            sampler_info: dict, map_fn: Callable[[Callable, Iterable], Iterable] | None = None,
            conditions: SolverConditions | None = None, progress=None, extra_manifest: dict | None = None,
            emg_info: dict | None = None, keep: tuple[str, ...] = (), kept: dict | None = None) -> dict:
    """Run (or resume) every chunk; returns the final manifest. ``conditions``: the solver
    conditions (``workflows.inputs.solver_conditions``); default the settings' report mode and
    reserve weight with nothing else. ``keep``: result columns of each chunk computed here that go
    into ``kept`` (chunk index -> {column: values}) instead of being read back from its file.

    ``map_fn(task, specs)`` yields ``task(spec, trial)`` records as chunks finish, in any order
    (default: in this process); a distributed executor finds the trial already on its workers.
    """
    run = Path(run)
    trials = RunLayout(run).trials
    ensure_inside(trials, trials / trial.name / condition, "trial/condition name")  # all paths below
    conditions = conditions or SolverConditions(run_settings.report, run_settings.reserve_weight)
    this_plan = plan(run_settings, trial, weights, condition, sampler_info, conditions)
    emg_info = emg_record(emg_info)
    if emg_info is not None:  # the scales and EMG route of this (trial, condition), in its plan
        this_plan["emg"] = emg_info
    manifest = open_run_plan(run, trial.name, condition, this_plan, run_settings.config,
                             grown=lambda old: grows(old, this_plan, weights))
    specs = chunk_specs(run, weights, condition, run_settings.chunk_size, conditions, keep=keep)
    todo = pending_chunks(run, manifest, specs, trial.name)
    refuse_other_weights(run, manifest, todo, trial.name, condition, this_plan)  # before anything is written
    manifest.update(extra_manifest or {})
    write_manifest(run, manifest)  # first: from here on the folder is a run folder
    write_trial_info(run, trial, manifest, emg_info, condition)
    write_manifest(run, manifest)
    map_fn = map_fn or inline_map(trial)
    remove_stale_temporaries(run)
    finished = len(specs) - len(todo)
    if progress:
        progress(finished, len(specs), weights.shape[0] * finished // max(len(specs), 1))
    for record in map_fn(compute_chunk, todo):
        columns = record.pop("columns", None)
        if columns is not None and kept is not None:
            kept[record["index"]] = columns
        record = relative_record(run, record)
        manifest["chunks"][ChunkKey(record["trial"], record["condition"], record["index"]).manifest_key] = record
        write_manifest(run, manifest)
        finished += 1
        if progress:
            progress(finished, len(specs), sum(r["samples"] for r in manifest["chunks"].values()
                                               if r["trial"] == trial.name and r["condition"] == condition))
    manifest["complete"] = {**manifest.get("complete", {}), plan_key(trial.name, condition): True}
    write_manifest(run, manifest)
    return manifest
