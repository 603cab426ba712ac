"""A cohort (``analysis.cohorts``) run: its members expanded into units (a configuration each, or
its ``[strides]`` stances), the missing runs made when asked, then the tables and the page.
"""
from __future__ import annotations

from pathlib import Path

from ..analysis.cohorts import Cohort, cohort_tables, emg_cohort_tables
from ..config import RunConfig


def unit_threshold(setting, cfg, per: dict, folder: Path | None = None) -> float | None:
    """The reserve threshold (N.m) of one unit: the cohort's number, or for ``"run"`` the unit's
    ``[run] reserve_threshold`` resolved as its report does (condition -> Bands in ``per``; the
    unit's run folder ``folder``)."""
    if setting != "run":
        return setting
    from ..report.feasibility import report_threshold, threshold_nm
    from .run import trial_label

    trial = trial_label(cfg)
    return threshold_nm(report_threshold(cfg.run.reserve_threshold, per, folder, trial), per, folder, trial)


def run_complete(out: Path, cfg: RunConfig) -> bool:
    """Whether ``out`` holds the complete run of ``cfg`` with its configured sample count."""
    from ..store import plan_key, read_manifest
    from .run import trial_label

    manifest = read_manifest(out) or {}
    key = plan_key(trial_label(cfg), cfg.run.condition)
    return bool(manifest.get("complete", {}).get(key)) and manifest["plans"][key]["samples"] == cfg.run.samples


def expand_members(cohort: Cohort, config_dir: Path, samples: int | None = None) -> dict[str, list[tuple[str, RunConfig]]]:
    """group -> [(unit name, configuration)]: each member, or its ``[strides]`` stances as units
    named ``<config>@<start>`` (every unit a configuration of its own, run into ``<runs>/<unit>``)."""
    import dataclasses

    from ..config import load_config
    from .inputs import stride_configs

    out = {}
    for group, names in cohort.groups.items():
        units = []
        for name in names:
            cfg = load_config(Path(config_dir) / f"{name}.toml")
            if samples:
                cfg = cfg.with_run(samples=samples)
            if name in cohort.strides:
                for c in stride_configs(cfg, cohort.strides[name]):
                    unit = f"{name}@{c.trial.start:.2f}"
                    units.append((unit, dataclasses.replace(c, name=unit)))
            else:
                units.append((name, cfg))
        out[group] = units
    return out


def subjects_of(units: dict[str, list[tuple[str, RunConfig]]]) -> dict[str, str]:
    """unit -> the subject (dataset/trial) it comes from, to count distinct people."""
    return {u: f"{c.trial.dataset}/{c.trial.name.split('@')[0]}" for us in units.values() for u, c in us}


def missing_runs(cohort, units: dict[str, list[tuple[str, RunConfig]]]) -> list[tuple[str, RunConfig, Path]]:
    """(unit, configuration of one condition, run folder) of every run the cohort lacks, in order."""
    out = []
    for group_units in units.values():
        for name, base in group_units:
            folder = cohort.run_folder(name)
            for condition in cohort.conditions:
                cfg = base.with_run(condition=condition)
                if not run_complete(folder, cfg):
                    out.append((name, cfg, folder))
    return out


def missing_run_error(name: str, cfg: RunConfig, folder: Path):
    from ..errors import RunError

    src, condition = name.split("@")[0], cfg.run.condition
    return RunError(f"{folder} holds no complete {cfg.run.samples}-sample {condition} run of {name}; "
                    f"run `mcmc-coord run configs/{src}.toml --condition {condition} --out {folder}`"
                    f"{' (with the stride window)' if '@' in name else ''} or pass --run-missing")


def unit_results(cohort, name: str, base: RunConfig, todo: set, executor, cache: Path | None, log) -> dict:
    """One unit's missing runs (its conditions one after another: they share its folder), then its
    bands, their summaries and, for an EMG cohort, the comparison of its two conditions."""
    from ..analysis.bands import load_bands, summarise
    from ..analysis.compare import compare_conditions
    from .run import run_config, trial_label

    folder = cohort.run_folder(name)
    per = {}
    for condition in cohort.conditions:
        cfg = base.with_run(condition=condition)
        columns = None
        if (name, condition) in todo:
            log(f"cohort {cohort.name}: running {name} ({condition})")
            # the bands from the columns the chunks hand back (same values), not read back from the files
            columns = run_config(cfg, folder, executor, cache=cache, log=log, keep_bands=True).columns
        per[condition] = load_bands(folder, trial_label(cfg), condition, columns=columns)
    result = {"bands": per["unconstrained"], "by_condition": {c: summarise(b) for c, b in per.items()}}
    if cohort.emg:
        result["comparison"] = compare_conditions(per["unconstrained"], per["emg_constrained"],
                                                  unit_threshold(cohort.reserve_threshold, base, per, folder))
    return result


def _import_in_background(module: str) -> None:
    """Import ``module`` (the page's: matplotlib, the figures) in a daemon thread while the runs
    solve, rather than on its own after them: at the end it is the only work and leaves a core
    idle; during the runs it shares the cores with the solver. An error here is left to the
    import the page makes itself."""
    import importlib
    import threading

    def target():
        try:
            importlib.import_module(module)
        except BaseException:  # noqa: BLE001 - raised again, with its traceback, where the page imports it
            pass

    threading.Thread(target=target, name="mcmc-coord-import", daemon=True).start()


def run_cohort(cohort, config_dir: Path, out_dir: Path, executor=None, run_missing: bool = False,
               samples: int | None = None, cache: Path | None = None, log=print) -> Path:
    """Tables and figures of a cohort; runs the missing members (every condition) first when asked.
    On a cluster the missing trials are prepared first, side by side on the workers, and the units
    run side by side (``workflows.run.side_by_side``): every member's chunks stream through the same
    workers, each member's folder as a run of its own makes it."""
    import dataclasses

    from ..report.cohort import build_cohort
    from .run import prepare_all, side_by_side

    units = expand_members(cohort, config_dir, samples)
    missing = missing_runs(cohort, units)
    if missing and (not run_missing or executor is None):
        raise missing_run_error(*missing[0])
    if missing:
        prepare_all([cfg for _, cfg, _ in missing], executor, cache, log=log)
    todo = {(name, cfg.run.condition) for name, cfg, _ in missing}
    if missing:
        _import_in_background("mcmc_coord.report.cohort")
    flat = [(name, base) for group_units in units.values() for name, base in group_units]
    results = dict(zip([n for n, _ in flat], side_by_side(
        [lambda n=n, b=b: unit_results(cohort, n, b, todo, executor, cache, log) for n, b in flat],
        executor if missing else None)))
    bands = {n: r["bands"] for n, r in results.items()}
    by_condition = {n: r["by_condition"] for n, r in results.items()}
    summaries = {n: r["by_condition"]["unconstrained"] for n, r in results.items()}
    comparisons = {n: r["comparison"] for n, r in results.items() if "comparison" in r}
    expanded = dataclasses.replace(cohort, groups={g: tuple(n for n, _ in us) for g, us in units.items()})
    tables = cohort_tables(expanded, summaries)
    emg = None
    if cohort.emg:
        emg = emg_cohort_tables(cohort, comparisons, by_condition, subjects_of(units),
                                {g: [n for n, _ in us] for g, us in units.items()})
        tables["emg"] = emg
    return build_cohort(expanded, bands, summaries, tables, out_dir, emg=emg)
