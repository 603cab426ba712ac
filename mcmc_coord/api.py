"""The library's workflows, as a notebook calls them (the CLI is a thin layer over these).

Each takes a configuration (a ``RunConfig`` or the path of a TOML file) and plain options, and
returns a typed result with ``to_dict()``::

    import mcmc_coord as mc
    cfg = mc.load_config("configs/uhlrich2022_sub1.toml", overrides={"run.samples": 500})
    run = mc.run(cfg, "runs/small", executor="local")      # or "inline", or "tcp://host:8786"
    bands = run.bands()                                     # knee/hip/ankle bands over stance
    run.report()
    gap = mc.diagnose("bicer2022_gc5", "all", "eTibia_data.mat")
    gap.verdict, gap.ranking[0]
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

from .config import RunConfig, load_config
from .errors import ConfigError, MainGuardError
from .run_folder import Run, open_run

__all__ = ["Diagnosis", "calibrate", "cohort", "diagnose", "load_config", "modes", "open_run", "prepare", "run",
           "run_many"]


def _quiet_opensim() -> None:
    """These functions are entry points: OpenSim's log goes to "error" unless its user chose a
    level (``opensim_io.model.quiet_opensim``); the package sets nothing on import."""
    from .opensim_io import quiet_opensim

    quiet_opensim()


def _config(config: RunConfig | str | Path, overrides: dict | None = None) -> RunConfig:
    if isinstance(config, RunConfig):
        if overrides:
            raise ConfigError("overrides apply to a configuration file; change a RunConfig with dataclasses.replace")
        return config
    return load_config(config, overrides)


def prepare(config: RunConfig | str | Path, cache: Path | None = None, force: bool = False, log=None):
    """The prepared trial of a configuration (OpenSim once, then the cache): a
    ``trial.PreparedTrial`` of plain arrays (moment arms, muscle tables, ID moments, contact maps)."""
    _quiet_opensim()
    from .workflows.prepare import prepare as prepare_trial

    return prepare_trial(_config(config), cache=cache, force=force, log=log)[0]


def _unguarded_script() -> str | None:
    """The running script's path when this call comes from its top level outside
    ``if __name__ == "__main__":``, else None (a notebook, ``python -c``, a guarded call).

    Local dask workers start by spawning, which re-imports the main script in every worker: an
    unguarded ``mc.run`` there would start a cluster inside each worker (dask then fails with
    hundreds of lines ending "Nanny failed to start")."""
    import ast
    import sys

    frame = sys._getframe(1)
    while frame is not None and not (frame.f_code.co_name == "<module>"
                                     and frame.f_globals.get("__name__") in ("__main__", "__mp_main__")):
        frame = frame.f_back
    script = frame.f_globals.get("__file__") if frame is not None else None
    if not script or not Path(script).is_file():
        return None
    try:
        tree = ast.parse(Path(script).read_text())
    except (SyntaxError, UnicodeDecodeError, OSError):
        return None

    def is_guard(node) -> bool:
        if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare) or len(node.test.comparators) != 1:
            return False
        sides = [node.test.left, node.test.comparators[0]]
        return (any(isinstance(s, ast.Name) and s.id == "__name__" for s in sides)
                and any(isinstance(s, ast.Constant) and s.value == "__main__" for s in sides))

    line = frame.f_lineno
    guarded = any(is_guard(n) and n.lineno <= line <= n.end_lineno for n in tree.body)
    return None if guarded else script


def _local_processes(spec, several: bool = False) -> bool:
    """Whether a ClusterSpec starts processes on this machine by spawning them (each re-imports
    the main script): local worker processes (the numpy kernel, ``local_workers="processes"``),
    dask-jobqueue's local jobs, and, for ``several`` runs (``run_many``, a cohort's missing
    members), the prepares, which a cluster of threads runs in spawned processes
    (``cluster.map_on_workers``). A single run on worker threads (the numba kernel) starts none."""
    if spec.scheduler is not None or spec.scheduler_file is not None or spec.cluster not in ("local", "jobqueue-local"):
        return False
    if spec.cluster == "local" and spec.threaded():
        return several
    import dask

    return dask.config.get("distributed.worker.multiprocessing-method", "spawn") != "fork"


@contextlib.contextmanager
def _executor(executor, log, several: bool = False):
    """An open executor from ``"inline"``, ``"local"``, a scheduler address, a
    ``mcmc_coord.cluster.ClusterSpec``, or an executor already open (anything with ``bind``);
    ``several``: for more than one run (their prepares may start processes)."""
    if hasattr(executor, "bind"):
        yield executor
        return
    from .cluster import ClusterSpec, open_executor

    if isinstance(executor, ClusterSpec):
        spec = executor
    elif executor in (None, "local"):
        spec = ClusterSpec()
    else:
        spec = ClusterSpec(scheduler=str(executor))
    if _local_processes(spec, several) and (script := _unguarded_script()):
        # its line is printed here: an exit status of 2 (a usage error) is an integer SystemExit code,
        # which Python ends the script with silently
        raise MainGuardError(f'executor="local" can start worker processes (workers with the numpy kernel, the prepares of several runs) that re-run {script}: put the code that '
                             'calls mcmc_coord under `if __name__ == "__main__":` (or use executor="inline")').report()
    with open_executor(spec, log=log or (lambda msg: None)) as ex:
        yield ex


def run(config: RunConfig | str | Path, out: str | Path | None = None, *, executor="inline",
        overrides: dict | None = None, cache: Path | None = None, log=None, progress=None,
        verbose: bool = False) -> Run:
    """Solve the configured weight vectors and write the run folder ``out`` (default
    ``runs/<config name>``); the same folder again resumes. Returns the folder as a ``Run``
    whose ``summary`` holds the timing and diagnostics.

    executor: ``"inline"`` (this process, no dask; the default in a notebook), ``"local"`` (a worker
    per core of this machine: threads of this process without dask with the compiled kernel, a
    dask cluster of processes with numpy's; ``cluster.LOCAL_WORKERS``), a scheduler address, a
    ``ClusterSpec`` or an open executor.
    overrides: dotted configuration keys, e.g. ``{"run.samples": 500, "run.condition": "emg_constrained"}``.
    log: a callable for progress lines (``print``); verbose: also log each OpenSim step of prepare.
    """
    _quiet_opensim()
    from .datasets import dataset_dir
    from .workflows.run import run_config

    if out is not None and not str(out).strip():
        raise ConfigError("the run folder (out) must not be empty (an unset variable?); give a path")
    cfg = _config(config, overrides)
    out = Path(out) if out is not None else Path("runs") / cfg.name
    log = log or (lambda msg: None)
    dataset_dir(cfg.trial.dataset)  # missing data: one error naming `mcmc-coord data fetch`; never a download
    with _executor(executor, log) as ex:
        log(f"executor: {ex.description}")
        summary = run_config(cfg, out, ex, cache=cache, log=log, progress=progress, verbose=verbose)
    result = open_run(out)
    result.summary = summary
    return result


def run_many(configs: list, out: str | Path | None = None, *, executor="inline", overrides: dict | None = None,
             cache: Path | None = None, log=None, verbose: bool = False) -> list[Run]:
    """``run`` of several configurations on one executor (one cluster for all), each into
    ``<out>/<config name>`` (default ``runs/``), every folder as ``run`` makes it alone. The missing
    trials are prepared first (on the workers, side by side), then the runs' chunks stream through
    the same workers (``workflows.run.run_configs``). Returns the folders, in the order given."""
    _quiet_opensim()
    from .datasets import dataset_dir
    from .workflows.run import run_configs

    if out is not None and not str(out).strip():
        raise ConfigError("the runs folder (out) must not be empty (an unset variable?); give a path")
    cfgs = [_config(c, overrides) for c in configs]
    seen = {}
    for c in cfgs:
        if c.name in seen:
            raise ConfigError(f"two configurations are named {c.name!r} ({seen[c.name]}, {c.source or 'given'}): "
                              "their runs would share one folder; rename one")
        seen[c.name] = c.source or "given"
    parent = Path(out) if out is not None else Path("runs")
    for c in cfgs:
        dataset_dir(c.trial.dataset)  # missing data: one error naming `mcmc-coord data fetch`
    log = log or (lambda msg: None)
    from .cluster import several_runs

    with several_runs(), _executor(executor, log, several=True) as ex:
        log(f"executor: {ex.description}")
        summaries = run_configs([(c, parent / c.name) for c in cfgs], ex, cache=cache, log=log, verbose=verbose)
    runs = []
    for summary in summaries:
        result = open_run(summary.out)
        result.summary = summary
        runs.append(result)
    return runs


@dataclass
class Diagnosis:
    """The sim-to-real gap diagnosis: ``verdict``, the ``ranking`` of effects (each with
    ``effect``, ``params``, ``shrink_pct``), ``where`` the gap is; everything else in ``result``."""

    result: dict

    @property
    def verdict(self) -> str:
        return self.result["verdict"]

    @property
    def ranking(self) -> list[dict]:
        return self.result["ranking"]

    @property
    def where(self) -> list[dict]:
        return self.result["where"]

    def report(self, out: str | Path) -> Path:
        from .report.diagnosis import build_diagnosis

        return build_diagnosis(self.result, Path(out))

    def to_dict(self) -> dict:
        return self.result


def diagnosis_configs(dataset: str, trials: str | list[str] = "all", strides: int | None = None,
                      configs: Path | None = None) -> list[RunConfig]:
    """The shipped configurations of a dataset's trials (``"all"``: every one), or one trial cut
    into ``strides`` consecutive stances."""
    from .datasets import CONFIG_DIR
    from .workflows.diagnose import find_configs
    from .workflows.inputs import stride_configs

    cfgs = []
    for trial in [trials] if isinstance(trials, str) else trials:
        cfgs += find_configs(dataset, trial, configs or CONFIG_DIR)
    if strides:
        if len(cfgs) != 1:
            raise ConfigError("strides needs exactly one trial")
        cfgs = stride_configs(cfgs[0], strides)
    return cfgs


def diagnose(dataset: str, trials: str | list[str] = "all", measured: str | list[str] = "emg", *,
             preset: str | None = None, strides: int | None = None, mc_samples: int = 200,
             configs: Path | None = None, cache: Path | None = None, log=None) -> Diagnosis:
    """Where the simulation leaves a measurement, which unmodelled effect explains it, and how
    much the gap shrinks with it, held out across trials (or strides).

    measured: one file for all trials (``{trial}`` is replaced by each trial's name), one per
    trial, or ``"emg"`` (the configuration's EMG). Files are recognised by content: eTibia
    ``.mat``, an OpenSim JointReaction storage, or a curve (``FILE:knee=COLUMN``)."""
    _quiet_opensim()
    from .workflows.diagnose import run_diagnosis

    cfgs = diagnosis_configs(dataset, trials, strides, configs)
    if isinstance(measured, list) and len(measured) == 1:
        measured = measured[0]
    if isinstance(measured, list) and len(measured) != len(cfgs):
        raise ConfigError(f"{len(measured)} measured files for {len(cfgs)} trials")
    log = log or (lambda msg: None)
    log(f"diagnosing {len(cfgs)} trial(s): {', '.join(c.trial.name for c in cfgs)}"
        f"{' (leave-one-trial-out)' if len(cfgs) > 1 else ' (one trial: fits are in-sample)'}")
    return Diagnosis(run_diagnosis(cfgs, measured, preset, mc_samples, cache=cache, log=log))


def calibrate(config: RunConfig | str | Path, strides: int = 6, calibrate_on: int = 4, *, cache: Path | None = None,
              log=None, **options):
    """Calibrate strengths (``dynamics=True``: activation dynamics; ``lengths=True``: fibre and
    tendon slack lengths) of the EMG-mapped muscles on the first strides and evaluate every mode on
    the rest: a ``calibration.CalibrationReport``. Options: ``objective`` ("minMoments" | "minJCF"),
    ``mode`` ("emg_driven" | "emg_hybrid" | "emg_assisted"), ``length_grid``, ``maxiter``, ``seed``,
    ``groups`` ("none" | "anatomical": muscles without EMG calibrated through their anatomical group)."""
    _quiet_opensim()
    from .workflows.calibrate import calibrate_config

    return calibrate_config(_config(config), strides, calibrate_on, cache=cache, log=log, **options)


def modes(config: RunConfig | str | Path, cache: Path | None = None, log=None, *, strides: int | None = None,
          compare=()):
    """EMG-driven, -hybrid, -assisted and static optimisation on one trial (``strides`` N: on the
    recording's first N stances), with moment and EMG R^2/RMSE and contact peaks; ``compare``: more
    configurations (e.g. calibrated ones) side by side. A ``workflows.modes.ModesStudy``: ``.metrics``
    (the first trial's), ``.runs`` (label -> one ``emg_modes.ModesReport`` per stride), ``.report(out)``
    (the page with figures and mean +- SD tables)."""
    _quiet_opensim()
    from .workflows.modes import config_labels, modes_study

    configs = config_labels([_config(config)] + [_config(c) for c in compare])
    return modes_study(configs, strides=strides, cache=cache, log=log)


def cohort(cohort_file: str | Path, out: str | Path | None = None, *, configs: Path | None = None,
           run_missing: bool = False, samples: int | None = None, executor="local", cache: Path | None = None,
           log=None, reserve_threshold: float | None = None) -> Path:
    """Tables and figures comparing groups of runs (``configs/cohorts/*.toml``); with
    ``run_missing`` the members without a complete run are run first. Returns the HTML page."""
    from .analysis.cohorts import load_cohort
    from .workflows.cohort import run_cohort
    from .datasets import CONFIG_DIR

    c = load_cohort(cohort_file)
    if reserve_threshold is not None:
        import dataclasses

        c = dataclasses.replace(c, reserve_threshold=float(reserve_threshold))
    out = Path(out) if out is not None else Path("runs") / f"cohort-{c.name}"
    log = log or (lambda msg: None)
    if run_missing:
        _quiet_opensim()
    from .cluster import several_runs

    ctx = _executor(executor, log, several=True) if run_missing else contextlib.nullcontext(None)
    with several_runs() if run_missing else contextlib.nullcontext(), ctx as ex:
        return run_cohort(c, configs or CONFIG_DIR, out, ex, run_missing, samples, cache, log=log)
