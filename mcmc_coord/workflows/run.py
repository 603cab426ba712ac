"""One configured run end to end: prepare -> effects -> weights -> chunks on an executor -> diagnostics.

The CLI and the cohort runner call ``run_config``; everything it does is a call into the
library with plain data, in the order of the data flow.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..conditions import SolverConditions
from ..config import RunConfig, RunSpec
from ..diagnostics import diagnostic_columns, leg_reserve_per_solution, run_diagnostics, run_threshold
from ..effects import apply_effects
from ..lock import RunLock
from ..runner import RunSettings, TrialRef, execute, solved_columns, write_draws
from ..samplers import MetropolisSampler, expand_weights
from ..store import claim_run_folder, mark_run_folder, record_files, write_manifest
from .inputs import check_inputs, solver_conditions
from .paths import config_path


@dataclass
class RunSummary:
    """What one ``run_config`` did: the folder, the (trial, condition), its size and time, and the
    run's diagnostics (``RUN/diagnostics/<trial>-<condition>.json``)."""

    out: Path
    trial: str
    condition: str
    samples: int
    chunks: int
    seconds: float
    diagnostics: dict
    #: the result columns the chunks handed back (``run_config(keep_bands=True)``: the bands' too),
    #: over every sample in chunk order; None for a resumed run, whose chunks are read
    columns: dict | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"out": str(self.out), "trial": self.trial, "condition": self.condition, "samples": self.samples,
                "chunks": self.chunks, "seconds": round(self.seconds, 3), "diagnostics": self.diagnostics}


def make_sampler(cfg: RunConfig, trial, map_fn=None, data_root=None, conditions: SolverConditions | None = None):
    """The configured sampler over the analysed leg's muscles, and those muscles' names. A
    Markov chain's target solves under ``conditions`` (the run's), like its results."""
    from ..samplers import IIDSampler, ReplaySampler, leg_muscles, read_weight_file
    from ..targets import make_target

    sampled = leg_muscles(trial.muscles, trial.leg)
    run = cfg.run
    if run.sampler == "iid":
        return IIDSampler(len(sampled), run.levels, run.seed), sampled
    if run.sampler == "replay":
        rows, names = read_weight_file(config_path(cfg, cfg.run.weight_file, "run.weight_file", data_root))
        return ReplaySampler(rows, names, sampled, run.levels), sampled
    target = make_target(run.target, run.beta, trial, sampled, conditions)
    return MetropolisSampler(len(sampled), run.levels, run.seed, run.chains, run.burn_in, run.thin,
                             run.proposal_size, target, map_fn, batches=2), sampled


def run_settings(cfg: RunConfig) -> RunSettings:
    """What the run folder records of ``cfg`` (its plan's values and the configuration)."""
    return RunSettings(cfg.trial.dataset, cfg.run.chunk_size, cfg.run.report, cfg.reserves.weight, cfg.to_dict())


def tempering_settings(cfg: RunConfig) -> tuple[RunSettings, RunSpec]:
    """A tempered run's settings (a chunk is a block of steps: ``edge_run.tempered_chunk_size``) and its sampler's."""
    from ..edge_run import tempered_chunk_size

    return run_settings(cfg.with_run(chunk_size=tempered_chunk_size(cfg.run))), cfg.run


def sampler_info(cfg: RunConfig, sampled, draws) -> dict:
    """The sampler's settings and, for a Markov chain, its acceptance rates (for the plan and the report)."""
    run = cfg.run
    info = {"name": run.sampler, "seed": run.seed, "levels": list(run.levels), "sampled_muscles": list(sampled)}
    if run.sampler == "replay":
        info["weight_file"] = run.weight_file
    if run.sampler == "mcmc":
        info.update({"chains": run.chains, "burn_in": run.burn_in, "thin": run.thin,
                     "proposal_size": run.proposal_size, "target": run.target, "beta": run.beta,
                     "acceptance": [round(float(a), 4) for a in draws.acceptance]})
    return info


def run_config(cfg: RunConfig, out: Path, executor, cache: Path | None = None, log=print, progress=None,
               verbose: bool = False, keep_bands: bool = False) -> RunSummary:
    """Run (or resume) one configured (trial, condition) into the run folder ``out``.
    ``keep_bands``: the summary carries the columns ``analysis.bands.load_bands`` reads too."""
    from .prepare import prepare

    t0 = time.perf_counter()
    # workers may run in other working directories (PBS starts jobs in $HOME): every path they
    # are given is absolute (lexically; symlinks are kept, they may be how nodes share a disk)
    out = Path(os.path.abspath(out))
    cache = Path(os.path.abspath(cache)) if cache is not None else None
    claim_run_folder(out)  # another tool's folder, links, stale chunks: refused before any work
    check_inputs(cfg, log=log)  # EMG, weight file, time series, model file: fail before OpenSim, not after it
    trial, folder = prepare(cfg, cache=cache, log=log if verbose else None)
    trial = apply_effects(trial, cfg.effects)
    # a worker without the scattered trial reads it from the cache and applies the same effects
    ref = TrialRef(os.path.abspath(folder), trial.cache_key, trial.name,
                   cfg.effects if cfg.effects.active else None, trial.meta.get("knee_intercondylar_m"))
    log(f"trial {trial.name}: {trial.n_frames} frames x {trial.n_muscles} muscles "
        f"({time.perf_counter() - t0:.1f} s; cache {folder})")
    from ..solve.kernels import warm_up

    # numba compiles (or loads its cache) here once, while a local cluster still starts, rather
    # than in every worker at its first chunk; a bad MCMC_COORD_KERNEL stops the run before any work
    warm_up()
    map_fn = executor.bind(trial, ref)
    emg_info = None
    if cfg.run.condition == "emg_constrained":  # fixed scales for the whole run, fitted once if asked
        from .emg_scales import resolve_scales, scales_path
        from .inputs import emg_route

        fitted = cfg.emg.scale == "fit"  # the fit is kept in the run folder: a marked one, recorded in it
        if fitted:
            mark_run_folder(out)
        cfg, emg_info = resolve_scales(cfg, trial, out, cache, log=log)
        if fitted:
            record_files(out, scales_path(out, trial.name))
        emg_info = {"scales": emg_info, "processing": emg_route(cfg)}
    conditions = solver_conditions(cfg, trial, log=log)  # every solve below, the samplers' too
    if cfg.run.sampler == "tempering":  # its solves are the run's chunks, made as the chain runs
        from ..edge_run import run_tempering

        with RunLock(out):
            draws, manifest, diag = run_tempering(*tempering_settings(cfg), trial, out, map_fn, conditions, log,
                                                  progress, {"versions": trial.versions, "input_sha256": trial.input_sha256},
                                                  emg_info=emg_info)
        chunks = sum((r["trial"], r["condition"]) == (trial.name, cfg.run.condition) for r in manifest["chunks"].values())
        return RunSummary(Path(out), trial.name, cfg.run.condition, int(draws.value.size), chunks,
                          time.perf_counter() - t0, diag)
    sampler, sampled = make_sampler(cfg, trial, map_fn, conditions=conditions)
    sampled_draws = sampler.sample(cfg.run.samples)  # every sampler: sample(n) -> Draws
    draws = sampled_draws if sampled_draws.provenance() is not None else None  # a chain's record
    weights = expand_weights(trial.muscles, sampled, sampled_draws.weights)
    with RunLock(out):
        log(f"running {weights.shape[0]} samples in chunks of {cfg.run.chunk_size} -> {out}")
        extra = {"versions": trial.versions, "input_sha256": trial.input_sha256}
        kept: dict = {}  # the diagnostics' columns of every chunk solved now, so a fresh run is not read back
        keep = diagnostic_columns(trial)
        if keep_bands:
            from ..analysis.bands import band_columns

            keep = tuple(dict.fromkeys(keep + tuple(band_columns(trial.leg, trial.joints, trial.muscles,
                                                                 trial.coordinates))))
        manifest = execute(run_settings(cfg), trial, weights, out, condition=cfg.run.condition,
                           sampler_info=sampler_info(cfg, sampled, draws), map_fn=map_fn, progress=progress,
                           extra_manifest=extra, conditions=conditions, emg_info=emg_info, keep=keep, kept=kept)
        columns = solved_columns(manifest, trial.name, cfg.run.condition, kept)
        if draws is not None:
            write_draws(out, trial.name, draws, manifest)
            write_manifest(out, manifest)
        diag = run_diagnostics(out, trial, cfg.run.condition,
                               run_threshold(out, trial, cfg.run.condition, cfg.run.reserve_threshold)[0], draws,
                               columns=columns)
    diag["feasibility"] = run_feasibility(cfg, out, trial, log, columns=columns)
    chunks = sum(1 for r in manifest["chunks"].values()
                 if r["trial"] == trial.name and r["condition"] == cfg.run.condition)
    return RunSummary(Path(out), trial.name, cfg.run.condition, int(weights.shape[0]), chunks,
                      time.perf_counter() - t0, diag, columns)


def run_feasibility(cfg: RunConfig, out: Path, trial, log=print, columns: dict | None = None) -> dict:
    """The run's reserve verdict (``feasibility.verdict``) against ``[run] reserve_threshold``,
    written to ``RUN/diagnostics/<trial>-<condition>-feasibility.json``; said loudly when flagged.
    ``columns``: the run's ``diagnostics.diagnostic_columns`` as its chunks handed them back."""
    from ..feasibility import verdict
    from ..store import RunLayout, write_json_atomic

    threshold, unconstrained = run_threshold(out, trial, cfg.run.condition, cfg.run.reserve_threshold)
    nm, pct = leg_reserve_per_solution(out, trial, cfg.run.condition, columns)
    layout = RunLayout(out)
    result = verdict(nm, pct, threshold)
    result["unconstrained_max_nm"] = unconstrained
    path = layout.diagnostics(trial.name, cfg.run.condition)
    write_json_atomic(path.with_name(path.stem + "-feasibility.json"), result)
    if result["flagged"]:  # "warning" lines: --quiet keeps them
        bar = "warning: " + "!" * 69
        for line in (bar, f"warning: {result['message']}", bar):
            log(line)
    else:
        log(f"reserves: {result['above']} of {result['solutions']} solutions above {result['threshold']} "
            f"(largest {result['max_nm']:.2f} N.m on the {trial.leg} leg)")
    return result


def trial_label(cfg: RunConfig) -> str:
    """The trial name a configuration's results carry (with its effects label)."""
    return f"{cfg.trial.name}+{cfg.effects.label}" if cfg.effects.active else cfg.trial.name


# --- several runs on one executor (cohorts, `run` with several configurations) -------------------

#: Runs in flight at once on a cluster: one finishing (its diagnostics, on this process), one
#: streaming chunks, one setting up (load, sample, scatter), so the workers never wait for this process.
RUNS_IN_FLIGHT = 3


def side_by_side(tasks: list, executor, in_flight: int = RUNS_IN_FLIGHT) -> list:
    """The results of the callables ``tasks``, in their order. With a cluster, ``in_flight`` of
    them run at once in threads of this process, so the chunks they submit share the workers (both
    executors take submissions from any thread), an earlier task's chunks first: tasks finish one by one and
    each one's own work here (diagnostics) overlaps the next ones' chunks. Inline, one after another.
    The first error stops the tasks not started yet; the ones running finish (their folders stay
    resumable) and the error is raised."""
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    if not getattr(executor, "has_workers", False) or len(tasks) < 2:
        return [task() for task in tasks]
    from ..cluster import submission_priority

    stopped = threading.Event()  # set by the failing thread itself: its pool thread starts nothing more

    def first_come_first_served(task, rank: int):
        if stopped.is_set():
            return None
        try:
            with submission_priority(len(tasks) - rank):
                return task()
        except BaseException:
            stopped.set()
            raise

    pool = ThreadPoolExecutor(max_workers=min(in_flight, len(tasks)), thread_name_prefix="mcmc-coord-run")
    futures = [pool.submit(first_come_first_served, task, k) for k, task in enumerate(tasks)]
    try:
        done, _ = wait(futures, return_when=FIRST_EXCEPTION)
    except BaseException:  # an interrupt: the running tasks end with the cluster; their chunks are kept
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    failed = [f for f in futures if f in done and f.exception() is not None]
    pool.shutdown(wait=True, cancel_futures=True)  # after an error: the queued never start
    if failed:
        raise failed[0].exception()
    return [f.result() for f in futures]


def _prepare_on_worker(cfg: RunConfig, cache: Path | None, data_root: Path | None) -> str:
    """A worker's task: prepare ``cfg``'s trial into the cache (OpenSim in the worker's process)."""
    from ..opensim_io.model import quiet_opensim
    from .prepare import prepare

    quiet_opensim()
    return str(prepare(cfg, cache=cache, data_root=data_root)[1])


def cache_entry(cfg: RunConfig, cache: Path | None) -> Path:
    """The prepare-cache folder of ``cfg``'s trial (its key made from the inputs' contents, as
    ``prepare`` does; with calibrated lengths, the entry they are re-tabulated from)."""
    from ..opensim_io import cache as trial_cache
    from .prepare import prepare_spec, trial_files

    spec = prepare_spec(cfg)
    return trial_cache.entry(spec, trial_cache.cache_key(spec, trial_files(cfg)), cache)


def prepare_all(cfgs: list[RunConfig], executor, cache: Path | None = None, log=print) -> int:
    """Prepare the trials of ``cfgs`` missing from the cache before any run starts: side by side on
    the workers of a local cluster (one OpenSim extraction per worker process; they run this
    environment), else here one after another (batch and joined workers need no OpenSim). Each
    trial once (cohort units of one trial, a unit's conditions). Returns how many were made."""
    from ..cluster import Executor, local_workers, map_on_workers
    from ..datasets import data_root
    from ..opensim_io.cache import cache_root

    # workers may run elsewhere: the cache and the data as absolute paths, as the client resolves them
    cache = Path(os.path.abspath(cache if cache is not None else cache_root()))
    root = Path(os.path.abspath(data_root()))
    missing = {}
    for cfg in cfgs:
        folder = cache_entry(cfg, cache)
        # calibrated lengths: a second entry made from this one; its prepare is quick when both exist
        if cfg.calibrated.lengths or not (folder / "trial.json").is_file():
            missing.setdefault((folder, repr(cfg.calibrated.lengths)), cfg)
    if missing:
        from functools import partial

        where = executor if local_workers(executor) else Executor()  # Executor(): in this process
        names = ", ".join(cfg.trial.name for cfg in missing.values())
        log(f"preparing {len(missing)} trial{'s' * (len(missing) != 1)} with OpenSim ({names}), "
            f"{min(len(missing), where.n_workers)} at a time")
        list(map_on_workers(where, partial(_prepare_on_worker, cache=cache, data_root=root), list(missing.values())))
    return len(missing)


def run_configs(jobs: list[tuple[RunConfig, Path]], executor, cache: Path | None = None, log=print,
                verbose: bool = False, in_flight: int = RUNS_IN_FLIGHT) -> list[RunSummary]:
    """Several configured runs ``(configuration, run folder)`` on one executor, each folder as
    ``run_config`` makes it alone: the missing trials prepared first (``prepare_all``), then the
    runs side by side (``side_by_side``), their chunks streaming through the same workers. Runs
    into one folder (a trial's conditions) follow each other. Summaries in the order of ``jobs``."""
    if not jobs:
        return []
    prepare_all([cfg for cfg, _ in jobs], executor, cache, log=log)
    by_folder: dict[str, list[int]] = {}
    for k, (_, out) in enumerate(jobs):
        by_folder.setdefault(os.path.abspath(out), []).append(k)

    def folder_task(indices):
        return lambda: [(k, run_config(jobs[k][0], jobs[k][1], executor, cache=cache, log=log, verbose=verbose))
                        for k in indices]

    done = dict(pair for pairs in side_by_side([folder_task(ix) for ix in by_folder.values()], executor, in_flight)
                for pair in pairs)
    return [done[k] for k in range(len(jobs))]
