"""The ``mcmc-coord`` command line: thin wrappers over the library."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from .config import RunConfig, load_config
from .errors import ConfigError, McmcCoordError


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


def make_sampler(cfg: RunConfig, trial, map_fn=None, data_root=None):
    """The configured sampler over the analysed leg's muscles, and those muscles' names."""
    from .datasets import dataset_dir
    from .samplers import IIDSampler, MetropolisSampler, ReplaySampler, leg_muscles, read_weight_file
    from .targets import make_target

    sampled = leg_muscles(trial.muscles, trial.leg)
    run = cfg.run
    if run.sampler == "iid":
        return IIDSampler(len(sampled), run.levels, run.seed), sampled
    if run.sampler == "replay":
        path = Path(run.weight_file)
        if not path.is_absolute():
            path = (Path(data_root) / cfg.trial.dataset if data_root else dataset_dir(cfg.trial.dataset)) / path
        rows, names = read_weight_file(path)
        return ReplaySampler(rows, names, sampled, run.levels), sampled
    target = make_target(run.target, run.beta, trial, sampled)
    return MetropolisSampler(len(sampled), run.levels, run.seed, run.chains, run.burn_in, run.thin,
                             run.proposal_size, target, map_fn, batches=2), sampled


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
    from .diagnostics import run_diagnostics
    from .effects import apply_effects
    from .opensim_io.prepare import prepare
    from .runner import RunLock, execute, write_draws
    from .samplers import expand_weights

    cfg = _apply_overrides(load_config(args.config), args)
    out = Path(args.out or Path("runs") / cfg.name)
    ensure_data([cfg.trial.dataset], log=_log)
    t0 = time.perf_counter()
    with open_executor(args.scheduler, args.workers) as executor:
        _log(f"executor: {executor.description}")
        trial, folder = prepare(cfg, cache=args.cache, log=_log if args.verbose else None)
        trial = apply_effects(trial, cfg.effects)
        _log(f"trial {trial.name}: {trial.n_frames} frames x {trial.n_muscles} muscles "
             f"({time.perf_counter() - t0:.1f} s; cache {folder})")
        map_fn = executor.bind(trial)
        sampler, sampled = make_sampler(cfg, trial, map_fn)
        draws = sampler.run(cfg.run.samples) if hasattr(sampler, "run") else None
        leg = draws.weights if draws is not None else sampler.draw(cfg.run.samples)
        weights = expand_weights(trial.muscles, sampled, leg)
        info = sampler_info(cfg, sampled, draws)
        bounds = condition_bounds(cfg, trial)
        with RunLock(out):
            _log(f"running {weights.shape[0]} samples in chunks of {cfg.run.chunk_size} -> {out}")
            extra = {"versions": trial.meta.get("versions", {}), "input_sha256": trial.meta.get("input_sha256", {})}
            manifest = execute(cfg, trial, weights, out, condition=cfg.run.condition, sampler_info=info,
                               map_fn=map_fn, progress=Progress(f"{trial.name}/{cfg.run.condition}"),
                               extra_manifest=extra, bounds=bounds)
            if draws is not None:
                write_draws(out, trial.name, draws)
            diag = run_diagnostics(out, trial, cfg.run.condition, draws)
    wall = time.perf_counter() - t0
    n_chunks = sum(1 for r in manifest["chunks"].values() if r["trial"] == trial.name)
    _log(f"done in {wall:.1f} s: {weights.shape[0]} samples, {n_chunks} chunks; knee peak "
         f"ESS {diag['knee_peak']['ess']:.0f}, R-hat {diag['knee_peak']['rhat']:.3f}")
    carried = diag["reserves"]["frames_carried"]
    if carried:
        _log(f"warning: in {len(carried)} frame(s) the analysed leg's reserves carry more than "
             f"{diag['reserves']['threshold']} (max {diag['reserves']['max']:.1f}); see {out}/diagnostics/")
    print(out.resolve() / "results")
    return 0


def condition_bounds(cfg: RunConfig, trial, data_root=None):
    """Activation bounds of the run's condition: None (unconstrained) or the EMG tolerance band."""
    if cfg.run.condition == "unconstrained":
        return None
    from .datasets import dataset_dir
    from .emg import ActivationDynamics, EMGMapping, emg_targets, read_emg, tracking_bounds

    e = cfg.emg
    base = Path(data_root) / cfg.trial.dataset if data_root else dataset_dir(cfg.trial.dataset)
    table = read_emg(base / (e.file or cfg.trial.emg))
    dynamics = ActivationDynamics(e.c1, e.c2, e.shape, e.delay_s) if e.activation_dynamics else None
    mapping = EMGMapping({c: tuple(ms) for c, ms in e.channels.items()}, dict(e.scale))
    targets = emg_targets(table, mapping, trial.muscles, trial.time, dynamics)
    for w in targets.warnings:
        _log(f"warning: {w}")
    return tracking_bounds(targets, e.tolerance)


def sampler_info(cfg: RunConfig, sampled, draws) -> dict:
    run = cfg.run
    info = {"name": run.sampler, "seed": run.seed, "levels": list(run.levels), "sampled_muscles": list(sampled)}
    if run.sampler == "replay":
        info["weight_file"] = run.weight_file
    if run.sampler == "mcmc":
        info.update({"chains": run.chains, "burn_in": run.burn_in, "thin": run.thin,
                     "proposal_size": run.proposal_size, "target": run.target, "beta": run.beta,
                     "acceptance": [round(float(a), 4) for a in draws.acceptance]})
    return info


def cmd_report(args) -> int:
    from .report import build

    out = build(args.run, args.out)
    _log(f"report written: {out} (numbers in {out.with_suffix('.json')})")
    print(out)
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
