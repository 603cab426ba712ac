"""The ``mcmc-coord`` command line: thin wrappers over the library."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from .config import RunConfig, load_config
from .errors import ConfigError, McmcCoordError


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _length_grid(text: str) -> tuple[int, int]:
    try:
        n_fibre, n_tendon = (int(n) for n in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIBRExTENDON grid points, e.g. 7x25; got {text!r}") from None
    if min(n_fibre, n_tendon) < 3:
        raise argparse.ArgumentTypeError("at least 3 grid points per axis (cubic interpolation)")
    return n_fibre, n_tendon


def _headless() -> None:
    """Commands that draw only write files: no display needed."""
    import matplotlib

    matplotlib.use("Agg")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Progress:
    """A one-line terminal progress bar with ETA (quiet when stderr is not a terminal)."""

    def __init__(self, label: str, unit: str = "samples"):
        self.label, self.unit = label, unit
        self.t0 = time.perf_counter()
        self.start_units: int | None = None
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int, units: int) -> None:
        if self.start_units is None:
            self.start_units = units
        elapsed = time.perf_counter() - self.t0
        rate = (units - self.start_units) / elapsed if elapsed > 0 else 0.0
        left = (total - done) * (units / max(done, 1)) if done else 0
        eta = left / rate if rate > 0 else float("nan")
        width = 28
        bar = "#" * int(width * done / max(total, 1))
        line = (f"{self.label} [{bar:<{width}}] {done}/{total} chunks, {units} {self.unit}, "
                f"{rate:,.0f} {self.unit}/s, ETA {eta:5.0f} s" if done < total else
                f"{self.label} [{bar:<{width}}] {done}/{total} chunks, {units} {self.unit} in {elapsed:.1f} s")
        if self.tty:
            print("\r" + line, end="" if done < total else "\n", file=sys.stderr, flush=True)
        elif done == total or done % max(total // 10, 1) == 0:
            print(line, file=sys.stderr, flush=True)


def cmd_prepare(args) -> int:
    from .opensim_io.prepare import prepare

    cfg = load_config(args.config)
    trial, folder = prepare(cfg, cache=args.cache, force=args.force, log=_log if args.verbose else None)
    _log(f"prepared {trial.name}: {trial.n_frames} frames, {trial.n_muscles} muscles, "
         f"{len(trial.coordinates)} reserves, joints {', '.join(trial.joints)}")
    print(folder)
    return 0


def _apply_overrides(cfg: RunConfig, args) -> RunConfig:
    changes = {}
    for key in ("samples", "sampler", "seed", "condition", "report", "target"):
        value = getattr(args, key, None)
        if value is not None:
            changes[key] = value
    if getattr(args, "chunk_size", None):
        changes["chunk_size"] = args.chunk_size
    cfg = cfg.with_run(**changes)
    from .config import validate

    validate(cfg)
    return cfg


def cmd_run(args) -> int:
    from workers.cluster import open_executor

    from .datasets import ensure_data
    from .pipeline import run_config

    cfg = _apply_overrides(load_config(args.config), args)
    out = Path(args.out or Path("runs") / cfg.name)
    ensure_data([cfg.trial.dataset], log=_log)
    with open_executor(args.scheduler, args.workers) as executor:
        _log(f"executor: {executor.description}")
        summary = run_config(cfg, out, executor, cache=args.cache, log=_log, verbose=args.verbose,
                             progress=Progress(f"{cfg.trial.name}/{cfg.run.condition}"))
    diag = summary.diagnostics
    _log(f"done in {summary.seconds:.1f} s: {summary.samples} samples, {summary.chunks} chunks; knee peak "
         f"ESS {diag['knee_peak']['ess']:.0f}, R-hat {diag['knee_peak']['rhat']:.3f}")
    carried = diag["reserves"]["frames_carried"]
    if carried:
        _log(f"warning: in {len(carried)} frame(s) the analysed leg's reserves carry more than "
             f"{diag['reserves']['threshold']} (max {diag['reserves']['max']:.1f}); see {out}/diagnostics/")
    print(out.resolve() / "results")
    return 0


def cmd_report(args) -> int:
    _headless()
    from .report import build

    out = build(args.run, args.out)
    _log(f"report written: {out} (numbers in {out.with_suffix('.json')})")
    print(out)
    return 0


def cmd_cohort(args) -> int:
    _headless()
    import contextlib

    from workers.cluster import open_executor

    from .analysis.cohorts import load_cohort
    from .datasets import CONFIG_DIR
    from .pipeline import run_cohort

    cohort = load_cohort(args.cohort)
    out = Path(args.out or Path("runs") / f"cohort-{cohort.name}")
    ctx = open_executor(args.scheduler, args.workers) if args.run_missing else contextlib.nullcontext(None)
    with ctx as executor:
        page = run_cohort(cohort, args.configs or CONFIG_DIR, out, executor, args.run_missing, args.samples,
                          args.cache, log=_log)
    _log(f"cohort report: {page} (tables: {page.with_name('cohort.md')})")
    print(page)
    return 0


def cmd_modes(args) -> int:
    import json

    from .modes import MODES, mode_metrics, run_mode
    from .opensim_io.prepare import prepare
    from .pipeline import emg_for, emg_targets_for

    cfg = load_config(args.config)
    emg_for(cfg)  # before OpenSim: a config without EMG fails at once
    _log(f"preparing {cfg.trial.name} (OpenSim, unless cached)")
    trial, _ = prepare(cfg, cache=args.cache)
    e = cfg.emg
    targets = emg_targets_for(cfg, trial)
    results = {}
    weights = {"alpha": e.assisted_alpha, "beta": e.assisted_beta, "gamma": e.assisted_gamma}
    for mode in MODES:
        res = run_mode(mode, trial, targets.values, **weights)
        results[mode] = mode_metrics(trial, res, targets.values)
    _print_modes(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


def _print_modes(results: dict) -> None:
    coords = list(next(iter(results.values()))["moments"])
    print(f"{'mode':20s} " + " ".join(f"{c[:14]:>16s}" for c in coords) + "  EMG R2 (median) max reserve")
    for mode, m in results.items():
        cells = " ".join(f"{m['moments'][c]['r2']:7.3f}/{m['moments'][c]['rmse_nm_per_kg']:.3f}" for c in coords)
        exc = m.get("excitations", {})
        med = float(__import__("numpy").median([v["r2"] for v in exc.values()])) if exc else float("nan")
        print(f"{mode:20s} {cells}   {med:8.3f}   {m['max_reserve_nm']:8.2f}")
    print("(cells: moment R2 / RMSE in N.m/kg, muscles only, vs inverse dynamics; EMG R2: median over channels)")


def cmd_calibrate(args) -> int:
    import json

    import numpy as np

    from .calibration import CalibrationTrial, calibrate, objective_at
    from .emg import ActivationDynamics, emg_targets
    from .modes import MODES, mode_metrics, run_mode
    from .opensim_io.prepare import prepare
    from .pipeline import emg_for, stride_configs

    cfg = load_config(args.config)
    if not 0 < args.calibrate_on < args.strides:
        raise ConfigError(f"--calibrate-on must be between 1 and --strides - 1 ({args.strides - 1}) so that "
                          "strides are left to evaluate on")
    strides = stride_configs(cfg, args.strides)
    table, mapping = emg_for(cfg)
    prepared = []
    for k, c in enumerate(strides):
        _log(f"preparing stride {k + 1}/{len(strides)} ({c.trial.start:.2f}-{c.trial.end:.2f} s; OpenSim, unless cached)")
        prepared.append(prepare(c, cache=args.cache))
    trials = [t for t, _ in prepared]
    cal, held = trials[: args.calibrate_on], trials[args.calibrate_on:]
    muscles = tuple(m for ms in mapping.channels.values() for m in ms)
    lengths = [None] * len(cal)
    if args.lengths:
        from .opensim_io.lengths import length_tables

        lengths = [length_tables(c, t, muscles, points=args.length_grid, log=_log, cache=folder)
                   for c, (t, folder) in zip(strides[: args.calibrate_on], prepared[: args.calibrate_on])]
    what = ["strengths"] + (["activation dynamics"] if args.dynamics else []) + (["lengths"] if args.lengths else [])
    _log(f"calibrating {', '.join(what)} of {len(muscles)} muscles on {len(cal)} stride(s) ({args.objective}, "
         f"{args.mode}); evaluating on {len(held)}")
    result = calibrate([CalibrationTrial(t, table, mapping, lengths=lt) for t, lt in zip(cal, lengths)], muscles,
                       mode=args.mode, calibrate_dynamics=args.dynamics, objective=args.objective,
                       maxiter=args.maxiter, seed=args.seed, calibrate_lengths=args.lengths, log=_log)
    if result.lengths:
        # the search read the tables off a grid; re-tabulate the calibrated lengths with OpenSim
        from .opensim_io.lengths import with_lengths

        cal = [with_lengths(c, t, result.lengths) for c, t in zip(strides, cal)]
        held = [with_lengths(c, t, result.lengths) for c, t in zip(strides[args.calibrate_on:], held)]
        result.objective_after_exact = objective_at([CalibrationTrial(t, table, mapping) for t in cal], result,
                                                    mode=args.mode, objective=args.objective)
        _log(f"objective at the calibrated lengths: {result.objective_after:.4g} on the grid, "
             f"{result.objective_after_exact:.4g} with OpenSim's tables")
    factors = np.ones(trials[0].n_muscles)
    for m, f in result.strength.items():
        factors[trials[0].muscles.index(m)] = f
    dyn = ActivationDynamics(**result.dynamics) if result.dynamics else None
    evaluation = {}
    for t, t_after in zip(trials[args.calibrate_on:], held):
        before_emg = emg_targets(table, mapping, t.muscles, t.time).values
        after_emg = emg_targets(table, mapping, t.muscles, t.time, dyn).values if dyn else before_emg
        evaluation[t.name] = {
            mode: {"before": mode_metrics(t, run_mode(mode, t, before_emg), before_emg),
                   "after": mode_metrics(t_after, run_mode(mode, t_after, after_emg, strength=factors[None]),
                                         after_emg)}
            for mode in MODES}
    out = {"calibration": result.to_dict(), "calibration_trials": [t.name for t in cal],
           "held_out": evaluation, "objective": args.objective, "mode": args.mode}
    _log(f"objective {result.objective_before:.4g} -> {result.objective_after:.4g} in {result.seconds:.1f} s "
         f"({result.evaluations} evaluations)")
    print(json.dumps({k: v for k, v in out["calibration"].items()}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def cmd_diagnose(args) -> int:
    _headless()
    import json

    from .datasets import CONFIG_DIR
    from .pipeline import find_configs, run_diagnosis, stride_configs

    cfgs = []
    for trial in args.trial:
        cfgs += find_configs(args.dataset, trial, args.configs or CONFIG_DIR)
    if args.strides:
        if len(cfgs) != 1:
            raise ConfigError("--strides needs exactly one trial")
        cfgs = stride_configs(cfgs[0], args.strides)
    measured = args.measured if len(args.measured) > 1 else args.measured[0]
    if isinstance(measured, list) and len(measured) != len(cfgs):
        raise ConfigError(f"{len(measured)} --measured files for {len(cfgs)} trials")
    _log(f"diagnosing {len(cfgs)} trial(s): {', '.join(c.trial.name for c in cfgs)}"
         f"{' (leave-one-trial-out)' if len(cfgs) > 1 else ' (one trial: fits are in-sample)'}")
    result = run_diagnosis(cfgs, measured, args.preset, args.mc_samples, cache=args.cache, log=_log)
    _log(f"verdict: {result['verdict']} {result['verdict_params']} ({result['seconds']} s)")
    for r in result["ranking"][:5]:
        _log(f"  {r['effect']:45s} {r['gap_before']:.3f} -> {r['gap_after']:.3f}  shrink {r['shrink_pct']:5.1f} %  {r['params']}")
    text = json.dumps(result, indent=1, default=float)
    if args.json:
        Path(args.json).write_text(text)
    if args.report:
        from .report import build_diagnosis

        build_diagnosis(result, Path(args.report))
        _log(f"report: {args.report}")
    if not args.json:
        print(text)
    return 0


def cmd_data(args) -> int:
    from .datasets import data_root, fetch

    if args.action == "where":
        root = data_root(required=False)
        print(root if root else "no data root (run `make data`)")
        return 0 if root else 1
    fetch(args.names or None, root=args.root, log=_log)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mcmc-coord", description=__doc__)
    p.add_argument("--version", action="version", version=f"mcmc-coord {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    pp = sub.add_parser("prepare", help="run OpenSim once on a trial and cache the arrays")
    pp.add_argument("config")
    pp.add_argument("--cache", type=Path, help="cache folder (default: $MCMC_COORD_CACHE or ./cache)")
    pp.add_argument("--force", action="store_true", help="prepare again even when cached")
    pp.add_argument("-v", "--verbose", action="store_true")
    pp.set_defaults(func=cmd_prepare)

    pr = sub.add_parser("run", help="solve N weight vectors and write Parquet results")
    pr.add_argument("config")
    pr.add_argument("--samples", type=int)
    pr.add_argument("--sampler", choices=["iid", "mcmc", "replay"])
    pr.add_argument("--target", help="mcmc target: uniform, knee_impulse_high|low, knee_peak_high|low")
    pr.add_argument("--seed", type=int)
    pr.add_argument("--condition")
    pr.add_argument("--report", choices=["consistent", "reference"])
    pr.add_argument("--chunk-size", type=int, dest="chunk_size")
    pr.add_argument("--scheduler", help="address of a running dask scheduler (default: a local cluster; "
                    "'inline': no dask)")
    pr.add_argument("--workers", type=int, help="local cluster size (default: one per core)")
    pr.add_argument("--out", type=Path, help="run folder (default: runs/<config name>)")
    pr.add_argument("--cache", type=Path)
    pr.add_argument("-v", "--verbose", action="store_true")
    pr.set_defaults(func=cmd_run)

    pp2 = sub.add_parser("report", help="one HTML page with the bands, tables and diagnostics of a run")
    pp2.add_argument("run", type=Path)
    pp2.add_argument("--out", type=Path, help="default: RUN/report.html")
    pp2.set_defaults(func=cmd_report)

    pc = sub.add_parser("cohort", help="tables and figures comparing groups of runs")
    pc.add_argument("cohort", type=Path, help="cohort file, e.g. configs/cohorts/kainz_td_vs_pa.toml")
    pc.add_argument("--run-missing", action="store_true", help="run members without a complete run first")
    pc.add_argument("--samples", type=int, help="samples per member (default: each configuration's)")
    pc.add_argument("--configs", type=Path, help="folder of the member configurations (default: configs/)")
    pc.add_argument("--scheduler")
    pc.add_argument("--workers", type=int)
    pc.add_argument("--cache", type=Path)
    pc.add_argument("--out", type=Path, help="default: runs/cohort-<name>")
    pc.set_defaults(func=cmd_cohort)

    pm = sub.add_parser("modes", help="EMG-driven, -hybrid, -assisted and SO on one trial, with R2/RMSE")
    pm.add_argument("config")
    pm.add_argument("--json", type=Path)
    pm.add_argument("--cache", type=Path)
    pm.set_defaults(func=cmd_modes)

    pk = sub.add_parser("calibrate", help="calibrate strengths (activation dynamics, lengths) on strides of a trial")
    pk.add_argument("config")
    pk.add_argument("--strides", type=_positive_int, default=6, help="consecutive stances from the configured window")
    pk.add_argument("--calibrate-on", type=int, default=4, dest="calibrate_on")
    pk.add_argument("--objective", choices=["minMoments", "minJCF"], default="minMoments")
    pk.add_argument("--mode", choices=["emg_driven", "emg_hybrid", "emg_assisted"], default="emg_hybrid")
    pk.add_argument("--dynamics", action="store_true", help="also calibrate A, C1, C2")
    pk.add_argument("--lengths", action="store_true",
                    help="also calibrate optimal fibre and tendon slack lengths (OpenSim tabulates a grid first)")
    pk.add_argument("--length-grid", default=(7, 25), type=_length_grid, dest="length_grid",
                    help="grid points on the fibre x tendon factor axes (default 7x25)")
    pk.add_argument("--maxiter", type=int, default=40)
    pk.add_argument("--seed", type=int, default=0)
    pk.add_argument("--json", type=Path)
    pk.add_argument("--cache", type=Path)
    pk.set_defaults(func=cmd_calibrate)

    pg = sub.add_parser("diagnose", help="where the simulation leaves a measurement, and which effect explains it")
    pg.add_argument("--dataset", required=True)
    pg.add_argument("--trial", action="append", required=True, help="trial name (repeatable), or 'all'")
    pg.add_argument("--measured", action="append", required=True,
                    help="measured file (per trial, or one with a {trial} placeholder, or 'emg')")
    pg.add_argument("--preset", choices=["opensim-so"], help="reproduce OpenSim's StaticOptimization tool")
    pg.add_argument("--strides", type=int, help="split one trial into this many consecutive stances")
    pg.add_argument("--mc-samples", type=_positive_int, default=200, dest="mc_samples",
                    help="Monte Carlo weight vectors for the band and the coordination effect")
    pg.add_argument("--json", type=Path)
    pg.add_argument("--report", type=Path)
    pg.add_argument("--configs", type=Path)
    pg.add_argument("--cache", type=Path)
    pg.set_defaults(func=cmd_diagnose)

    pd = sub.add_parser("data", help="where the data is, or fetch it")
    pd.add_argument("action", choices=["where", "fetch"])
    pd.add_argument("names", nargs="*")
    pd.add_argument("--root", type=Path, help="fetch into this folder (default: the project's data/)")
    pd.set_defaults(func=cmd_data)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except McmcCoordError as exc:
        _log(f"mcmc-coord {args.command}: error: {exc}")
        return 2
    except KeyboardInterrupt:
        _log("interrupted; finished chunks are kept, run the same command again to resume")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
