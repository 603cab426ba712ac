"""The ``mcmc-coord`` command line: thin wrappers over the library.

Every command reads a TOML configuration (``configs/*.toml``) or a run folder, logs to stderr
(``--quiet``: warnings and errors only) and prints its main product (a path, a table, JSON) to
stdout. Input errors exit with status 2 and one line; an interrupted run exits 130 and resumes
when the same command is given again.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from . import __version__
from .config import CONDITIONS, TARGETS, RunConfig, load_config
from .errors import ConfigError, McmcCoordError
from .store import plan_key, write_text_atomic


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _path(text: str) -> Path:
    """A path option's value; an empty one (an unset shell variable, ``--out "$OUT"``) is refused
    rather than taken as the current directory."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty (an unset shell variable?); give a path")
    return Path(text)


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, like every other input error (exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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


_QUIET = False


_BAR = None  # the live progress bar, which log lines go above


def _log(msg: str) -> None:
    """Progress and information on stderr; ``--quiet`` keeps only warnings."""
    if not _QUIET or msg.startswith("warning"):
        if _BAR is None or not _BAR.write(msg):
            print(msg, file=sys.stderr, flush=True)


def _error(msg: str) -> None:
    """Errors print whatever ``--quiet`` says."""
    print(msg, file=sys.stderr, flush=True)


class Progress:
    """The run's progress bar (tqdm): samples solved, elapsed, time left and rate.

    The runner's first call comes after the cluster started and the trial was prepared: the clock
    starts there, and chunks verified from an earlier run are the bar's starting point, not speed,
    so rate and ETA come from the chunks solved in this session (none yet: '?'). Off a terminal it
    prints the same line at every tenth instead of redrawing one; nothing with ``--quiet``.
    ``seconds`` is the bar's final elapsed time, which the "done" line repeats."""

    FORMAT = "{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt}{unit} [{elapsed}<{remaining}, {rate_fmt}]"

    def __init__(self, label: str, total: int, unit: str = " samples", file=None):
        self.label, self.total, self.unit = label, int(total), unit
        self.file = file if file is not None else sys.stderr
        self.bar = None  # the live tqdm bar, on a terminal
        self.t0: float | None = None
        self.initial = self.n = 0
        self.seconds: float | None = None
        self._printed = -1  # off a terminal: the last tenth printed

    def _start(self, units: int) -> None:
        self.t0, self.initial, self.n = time.perf_counter(), units, units
        if self.file.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=max(self.total, units), initial=units, desc=self.label, unit=self.unit,
                            file=self.file, leave=True, dynamic_ncols=True, bar_format=self.FORMAT)

    def line(self) -> str:
        """The bar as one line of text (what a log file gets): tqdm's own formatting."""
        from tqdm import tqdm

        elapsed = time.perf_counter() - self.t0 if self.seconds is None else self.seconds
        return tqdm.format_meter(self.n, max(self.total, self.n), elapsed, ncols=100, prefix=self.label,
                                 unit=self.unit, bar_format=self.FORMAT, initial=self.initial)

    def __call__(self, done: int, total: int, units: int) -> None:
        if _QUIET:
            return
        if self.t0 is None:
            self._start(units)
        final = done >= total
        if final:
            self.total = units  # the run's own count (a tempered run's steps may differ from --samples)
        self.n = units
        if final:
            self.seconds = time.perf_counter() - self.t0
        if self.bar is not None:
            if final:
                self.bar.total = units
            self.bar.update(units - self.bar.n)
            if final:
                self.close()
        elif (tenth := 10 * done // max(total, 1)) > self._printed:
            self._printed = tenth
            print(self.line(), file=self.file, flush=True)

    def close(self) -> None:
        """End the bar's line (a finished bar keeps it; an interrupted one too, above the message)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def write(self, msg: str) -> bool:
        """A log line above a live bar (True), so the bar is redrawn below it rather than broken."""
        if self.bar is None:
            return False
        self.bar.write(msg, file=self.file)
        return True


def _config(args) -> RunConfig:
    """The configuration file with ``--set key=value`` overrides applied, validated."""
    from .config import parse_override

    overrides = dict(parse_override(text) for text in getattr(args, "set", None) or [])
    return load_config(args.config, overrides)


def cmd_prepare(args) -> int:
    """``mcmc-coord prepare``: prepare (or find cached) a configured trial; prints the cache folder."""
    from .workflows.prepare import prepare

    trial, folder = prepare(_config(args), cache=args.cache, force=args.force, log=_log if args.verbose else None)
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
    if getattr(args, "chunk_size", None) is not None:
        changes["chunk_size"] = args.chunk_size
    cfg = cfg.with_run(**changes)
    from .config import validate

    validate(cfg)
    return cfg


def _apply_contact(cfg: RunConfig, args) -> RunConfig:
    """``--contact-alpha/--contact-joint/--contact-form`` into ``[objective] contact`` (validated)."""
    import dataclasses

    from .config import validate

    changes = {k: getattr(args, f"contact_{k}") for k in ("alpha", "joint", "form")
               if getattr(args, f"contact_{k}", None) is not None}
    if not changes:
        return cfg
    contact = dataclasses.replace(cfg.objective.contact, **changes)
    cfg = dataclasses.replace(cfg, objective=dataclasses.replace(cfg.objective, contact=contact))
    validate(cfg)
    return cfg


def _contact_arguments(sp) -> None:
    sp.add_argument("--contact-alpha", type=float, dest="contact_alpha", metavar="ALPHA",
                    help="weight of a joint-contact-force term in the SO objective (Amiri and Bull 2022): "
                         "+ ALPHA x |F|/BW (linear) or ALPHA x (|F|/BW)^2 (squared); 0 = plain SO "
                         "(default: objective.contact.alpha, 0)")
    sp.add_argument("--contact-joint", choices=["hip", "knee"], dest="contact_joint",
                    help="the analysed leg's joint of that term (default: objective.contact.joint, hip)")
    sp.add_argument("--contact-form", choices=["linear", "squared"], dest="contact_form",
                    help="linear: |F|/BW by iterative linearisation, as the paper; squared: exact quadratic "
                         "(default: objective.contact.form, linear)")


def cmd_run(args) -> int:
    """``mcmc-coord run``: ``api.run`` with the command line's overrides and cluster; prints the results folder."""
    from .cluster import ClusterSpec, print_job_script_if_dry_run

    from . import api

    global _BAR
    _check_workers(args)
    if args.more_configs:
        return _run_many(args)
    cfg = _apply_overrides(_apply_contact(_config(args), args), args)
    if print_job_script_if_dry_run(args):  # --dry-run: the job script, nothing prepared or submitted
        return 0
    out = Path(args.out or Path("runs") / cfg.name)
    _BAR = progress = Progress(plan_key(cfg.trial.name, cfg.run.condition), cfg.run.samples)
    try:
        run = api.run(cfg, out, executor=ClusterSpec.from_args(args), cache=args.cache, log=_log,
                      verbose=args.verbose, progress=progress)
    finally:
        _BAR = None
        progress.close()
    summary, diag = run.summary, run.summary.diagnostics
    solving = "" if progress.seconds is None else f"solved in {_clock(progress.seconds)} (as the bar), "
    _log(f"done: {summary.samples} samples, {summary.chunks} chunk{'s' * (summary.chunks != 1)}; {solving}{summary.seconds:.1f} s in all with "
         f"prepare; knee peak ESS {diag['knee_peak']['ess']:.0f}, R-hat {diag['knee_peak']['rhat']:.3f}")
    carried = diag["reserves"]["frames_carried"]
    if carried:
        _log(f"warning: in {len(carried)} frame(s) the analysed leg's reserves carry more than "
             f"{diag['reserves']['threshold']} (the run's reserve_threshold: {diag['reserves']['threshold_how']}; "
             f"max {diag['reserves']['max']:.2f} N.m); see {run.path}/diagnostics/")
    _log(f"next: mcmc-coord report {run.path}   (or: mcmc-coord export {run.path} --sample min-knee --out DIR)")
    print(run.path.resolve())  # the folder report, export and open_run take
    return 0


def _run_many(args) -> int:
    """``mcmc-coord run A.toml B.toml ...``: ``api.run_many`` (one cluster for all, the chunks of every
    run through the same workers), each into ``<--out>/<config name>``; prints the run folders."""
    from .cluster import ClusterSpec, print_job_script_if_dry_run
    from .config import parse_override

    from . import api

    overrides = dict(parse_override(text) for text in args.set or [])
    cfgs = [_apply_overrides(_apply_contact(load_config(c, overrides), args), args)
            for c in [args.config, *args.more_configs]]
    if print_job_script_if_dry_run(args):
        return 0
    runs = api.run_many(cfgs, args.out, executor=ClusterSpec.from_args(args), cache=args.cache, log=_log,
                        verbose=args.verbose)
    for run in runs:
        s = run.summary
        _log(f"done: {s.trial} ({s.condition}) {s.samples} samples, {s.chunks} chunk{'s' * (s.chunks != 1)}, "
             f"{s.seconds:.1f} s with prepare -> {run.path}")
    for run in runs:
        print(run.path.resolve())
    return 0


def _clock(seconds: float) -> str:
    """Elapsed time as the bar shows it (tqdm's mm:ss)."""
    from tqdm import tqdm

    return tqdm.format_interval(seconds)


def _check_workers(args) -> None:
    """``--workers 0`` is a mistake, not "the default" (the cluster options treat 0 as unset)."""
    workers = getattr(args, "workers", None)
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be at least 1, not {workers}")


def cmd_report(args) -> int:
    """``mcmc-coord report``: ``report.build`` of a run folder; prints the HTML path."""
    _headless()
    from .report.run import build

    out = build(args.run, args.out, log=_log)  # a damaged chunk is an error, an unfinished run a warning
    _log(f"report written: {out} (numbers in {out.with_suffix('.json')})")
    print(out)
    return 0


def cmd_cohort(args) -> int:
    """``mcmc-coord cohort``: ``api.cohort``; prints the cohort page."""
    _headless()
    from .cluster import ClusterSpec, print_job_script_if_dry_run

    from . import api

    _check_workers(args)
    if print_job_script_if_dry_run(args):  # --dry-run: the job script, nothing run or submitted
        return 0
    page = api.cohort(args.cohort, args.out, configs=args.configs, run_missing=args.run_missing, samples=args.samples,
                      executor=ClusterSpec.from_args(args), cache=args.cache, log=_log,
                      reserve_threshold=args.reserve_threshold)
    _log(f"cohort report: {page} (tables: {page.with_name('cohort.md')})")
    print(page)
    return 0


def cmd_modes(args) -> int:
    """``mcmc-coord modes``: ``api.modes``; prints the metrics table."""
    import json

    from . import api

    from .config import parse_override

    overrides = dict(parse_override(text) for text in args.set or [])  # the same --set on every configuration
    compare = [_apply_contact(load_config(c, overrides), args) for c in args.compare or []]
    study = api.modes(_apply_contact(_config(args), args), cache=args.cache, log=_log, strides=args.strides,
                      compare=compare)
    for label, reports in study.runs.items():
        for r in reports:
            if len(study.runs) > 1 or len(reports) > 1:
                print(f"{label}: {r.trial}")
            _print_modes(r.metrics)
    if args.json:
        out = study.to_dict()  # one trial: its metrics table, as before; more: every configuration's strides
        single = len(study.runs) == 1 and len(next(iter(study.runs.values()))) == 1
        write_text_atomic(args.json, json.dumps(out["modes"] if single else out["configurations"], indent=1))
    if args.report:
        page = study.report(args.report)
        _log(f"modes report: {page} (numbers: {page.with_suffix('.json')}, figures: {page.parent / 'figures'})")
    return 0


def _print_modes(results: dict) -> None:
    import numpy as np

    coords = list(next(iter(results.values()))["moments"])
    print(f"{'mode':20s} " + " ".join(f"{c[:14]:>16s}" for c in coords) + "  EMG R2 (median) max reserve")
    for mode, m in results.items():
        cells = " ".join(f"{m['moments'][c]['r2']:7.3f}/{m['moments'][c]['rmse_nm_per_kg']:.3f}" for c in coords)
        exc = m.get("excitations", {})
        med = float(np.median([v["r2"] for v in exc.values()])) if exc else float("nan")
        print(f"{mode:20s} {cells}   {med:8.3f}   {m['max_reserve_nm']:8.2f}")
    print("(cells: moment R2 / RMSE in N.m/kg, muscles only, vs inverse dynamics; EMG R2: median over channels)")


def cmd_calibrate(args) -> int:
    """``mcmc-coord calibrate``: ``api.calibrate``; prints the calibration as JSON."""
    import json

    from . import api

    report = api.calibrate(_config(args), args.strides, args.calibrate_on, objective=args.objective, mode=args.mode,
                           dynamics=args.dynamics, lengths=args.lengths, length_grid=args.length_grid,
                           maxiter=args.maxiter, seed=args.seed, cache=args.cache, log=_log,
                           jcf_joint=args.jcf_joint, write_config=args.write_config, groups=args.groups)
    out = report.to_dict()
    print(json.dumps(out["calibration"], indent=1))
    if args.json:
        write_text_atomic(args.json, json.dumps(out, indent=1))
    return 0


def cmd_diagnose(args) -> int:
    _headless()
    import json

    from .datasets import CONFIG_DIR
    from .metrics import select_metrics as metric_names
    from .report.diagnosis import select_metrics
    from .workflows.diagnose import find_configs, run_diagnosis
    from .workflows.inputs import stride_configs

    names = metric_names(args.metrics)  # before any other work: an unknown name fails at once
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
    result = select_metrics(run_diagnosis(cfgs, measured, args.preset, args.mc_samples, cache=args.cache, log=_log),
                            names)
    _log(f"verdict: {result['verdict_text']} {result['verdict_params']} ({result['seconds']} s)")
    for label, rows in (("physical", result["ranking_physical"]), ("objective", result["ranking_objective"])):
        _log(f" {label} effects:")
        for r in rows[:5]:
            edge = [k for k, v in (r["at_edge"] or {}).items() if v]
            _log(f"  {r['effect']:45s} {r['gap_before']:.3f} -> {r['gap_after']:.3f}  shrink {r['shrink_pct']:5.1f} %"
                 f"  support {r['support']:.2f}  {r['params']}{'  AT RANGE EDGE: ' + ', '.join(edge) if edge else ''}")
    text = json.dumps(result, indent=1, default=float)
    if args.json:
        write_text_atomic(args.json, text)
    if args.report:
        from .report.diagnosis import build_diagnosis

        build_diagnosis(result, Path(args.report))
        _log(f"report: {args.report}")
    if not args.json:
        print(text)
    return 0


# --- alpha-sweep (helper "paper", issue 25) ---
def cmd_alpha_sweep(args) -> int:
    """``mcmc-coord alpha-sweep``: ``workflows.alpha_sweep``; writes the table and the figure."""
    _headless()
    from .metrics import select_metrics
    from .workflows.alpha_sweep import alpha_sweep, parse_alphas

    alphas, names = parse_alphas(args.alphas), select_metrics(args.metrics)  # before OpenSim
    sweep = alpha_sweep(_config(args), alphas, args.measured, args.joint, args.form, names, cache=args.cache, log=_log)
    for path in sweep.write(args.out):
        _log(f"wrote {path}")
    return 0
# --- end alpha-sweep ---


def cmd_export(args) -> int:
    """``mcmc-coord export``: ``export.export_strategy``; prints the written files."""
    from .export import export_strategy

    result = export_strategy(args.run, args.sample, args.fmt, args.out, args.trial, args.condition)
    _log(f"exported {result.trial}/{result.condition} sample {result.sample} ({result.criterion}; knee peak "
         f"{result.knee_peak_bw:.3f} BW) as {result.fmt}")
    for note in result.notes:
        _log(f"note: {note}")
    for path in result.paths:
        print(path)
    return 0


def cmd_data(args) -> int:
    """``mcmc-coord data where|fetch``: the data root, or download the datasets."""
    from .datasets import data_root, fetch

    if args.action == "where":
        root = data_root(required=False)
        if root is None:
            from .datasets import how_to_get

            _error(f"no data root: {how_to_get()}")
            return 1
        print(root)
        return 0
    fetch(args.names or None, root=args.root, log=_log)
    return 0


def cmd_configs(args) -> int:
    """``mcmc-coord configs list|copy``: the shipped configurations, or a copy of one to edit."""
    from .shipped import config_dir, copy_config, list_configs

    if args.action == "list":
        if args.names:
            raise ConfigError("configs list takes no names")
        _log(f"shipped configurations in {config_dir()} (copy one with `mcmc-coord configs copy NAME .`):")
        for name in list_configs():
            print(name)
        return 0
    if len(args.names) != 2:
        raise ConfigError("usage: mcmc-coord configs copy NAME DEST (DEST: a folder or a .toml file)")
    target = copy_config(args.names[0], Path(args.names[1]), force=args.force)
    verb = "cohort" if args.names[0].startswith("cohorts/") else "run"
    _log(f"copied {args.names[0]} to {target}; run it with `mcmc-coord {verb} {target}`")
    print(target)
    return 0


CONFIG_HELP = "TOML configuration of one trial, e.g. configs/uhlrich2022_sub1.toml"
CACHE_HELP = "prepared-trial cache folder (default: $MCMC_COORD_CACHE, else ./cache)"
SET_HELP = ("override one configuration value before validation, as a dotted key and a TOML value "
            "(repeatable), e.g. --set run.levels='[1, 10]' --set emg.tolerance=0.05")

EXAMPLES = {
    "prepare": "mcmc-coord prepare configs/uhlrich2022_sub1.toml -v",
    "run": ("mcmc-coord run configs/uhlrich2022_sub1.toml\n"
            "  mcmc-coord run configs/uhlrich2022_sub1.toml --samples 500 --out runs/small --scheduler inline\n"
            "  mcmc-coord run configs/uhlrich2022_sub1.toml --condition emg_constrained --set emg.tolerance=0.05"),
    "report": "mcmc-coord report runs/uhlrich2022_sub1",
    "cohort": "mcmc-coord cohort configs/cohorts/kainz_td_vs_pa.toml --run-missing --samples 1000",
    "modes": "mcmc-coord modes configs/uhlrich2022_sub1.toml --json modes.json",
    "calibrate": "mcmc-coord calibrate configs/uhlrich2022_sub1.toml --strides 6 --calibrate-on 4 --dynamics",
    "diagnose": ("mcmc-coord diagnose --dataset bicer2022_gc5 --trial all "
                 "--measured eTibia_data.mat --json gap.json --report gap.html"),
    "alpha-sweep": ("mcmc-coord alpha-sweep configs/bicer2022_gc5_ss1.toml --alphas 0,0.5,1,2,5 --joint knee "
                    "--measured eTibia_data.mat --out sweeps/ss1"),
    "data": "mcmc-coord data where\n  mcmc-coord data fetch uhlrich2022_sub1",
    "configs": "mcmc-coord configs list\n  mcmc-coord configs copy uhlrich2022_sub1 .",
}


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks."""


def _subcommand(sub, name: str, help: str, func) -> argparse.ArgumentParser:
    example = EXAMPLES.get(name)
    sp = sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".",
                        formatter_class=_Formatter, epilog=f"example:\n  {example}" if example else None)
    sp.set_defaults(func=func)
    return sp


def build_parser() -> argparse.ArgumentParser:
    """The ``mcmc-coord`` argument parser (every option with its unit, default and an example)."""
    from .cluster import add_cluster_arguments

    p = _Parser(prog="mcmc-coord", description=__doc__.replace("``", ""), formatter_class=_Formatter,
                                epilog="'mcmc-coord COMMAND --help' describes each command.")
    p.add_argument("--version", action="version", version=f"mcmc-coord {__version__}")
    p.add_argument("-q", "--quiet", action="store_true", help="print warnings and errors only (no progress)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    pp = _subcommand(sub, "prepare", "run OpenSim once on a trial and cache the arrays", cmd_prepare)
    pp.add_argument("config", help=CONFIG_HELP)
    pp.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    pp.add_argument("--cache", type=_path, help=CACHE_HELP)
    pp.add_argument("--force", action="store_true", help="prepare again even when a valid cache entry exists")
    pp.add_argument("-v", "--verbose", action="store_true", help="log each OpenSim extraction step")

    pr = _subcommand(sub, "run", "solve N weight vectors and write Parquet results", cmd_run)
    pr.add_argument("config", help=CONFIG_HELP)
    pr.add_argument("more_configs", nargs="*", metavar="CONFIG",
                    help="more configurations: one cluster for all, their chunks through the same workers, each into "
                         "<--out>/<config name> as a run of its own would write it (default: none)")
    pr.add_argument("--samples", type=_positive_int,
                    help="weight vectors to solve, sample 0 = all ones (default: run.samples, 10000 in the shipped configs)")
    pr.add_argument("--sampler", choices=["iid", "mcmc", "replay", "tempering"],
                    help="iid: independent uniform levels (unbiased bands); replay: rows of run.weight_file; mcmc: "
                         "Metropolis-Hastings; tempering: replica exchange toward a target, for the band edges "
                         "(default: run.sampler, iid)")
    pr.add_argument("--target", choices=list(TARGETS), metavar="JOINT_STAT_DIR",
                    help="target of mcmc/tempering: uniform, or <knee|hip|ankle|patellofemoral>_<peak|impulse>_"
                         "<low|high>, e.g. knee_impulse_low; weighted sums and muscle forces via [run] target = {...} "
                         "(default: run.target, uniform)")
    pr.add_argument("--seed", type=int, help="random seed of the sampler (default: run.seed, 0)")
    pr.add_argument("--condition", choices=list(CONDITIONS),
                    help="emg_constrained bounds activations by the EMG band (default: run.condition, unconstrained)")
    pr.add_argument("--report", choices=["consistent", "reference"],
                    help="reported forces: consistent with the matched moments, or the reference implementation's "
                         "post-hoc report (default: run.report, consistent)")
    pr.add_argument("--chunk-size", type=_positive_int, dest="chunk_size",
                    help="samples per task and per Parquet file (default: run.chunk_size, 500)")
    pr.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    _contact_arguments(pr)
    add_cluster_arguments(pr)  # --scheduler, --workers, --cluster slurm|pbs, --jobs, ... (mcmc_coord/cluster.py)
    pr.add_argument("--out", type=_path, help="run folder; the same folder again resumes; with several configurations "
                                              "the folder of their run folders (default: runs/<config name>)")
    pr.add_argument("--cache", type=_path, help=CACHE_HELP)
    pr.add_argument("-v", "--verbose", action="store_true", help="log each OpenSim extraction step of prepare")

    pp2 = _subcommand(sub, "report", "one HTML page with the bands, tables and diagnostics of a run", cmd_report)
    pp2.add_argument("run", type=_path, help="run folder (the one `mcmc-coord run` wrote, e.g. runs/uhlrich2022_sub1)")
    pp2.add_argument("--out", type=_path, help="HTML file; its numbers go beside it as .json (default: RUN/report.html)")

    pc = _subcommand(sub, "cohort", "tables and figures comparing groups of runs", cmd_cohort)
    pc.add_argument("cohort", type=_path, help="cohort file, e.g. configs/cohorts/kainz_td_vs_pa.toml")
    pc.add_argument("--run-missing", action="store_true", help="run members without a complete run first")
    pc.add_argument("--samples", type=_positive_int, help="samples per member (default: each configuration's run.samples)")
    pc.add_argument("--configs", type=_path, help="folder of the member configurations (default: configs/)")
    add_cluster_arguments(pc)
    pc.add_argument("--cache", type=_path, help=CACHE_HELP)
    pc.add_argument("--out", type=_path, help="cohort report folder (default: runs/cohort-<name>)")
    pc.add_argument("--reserve-threshold", type=float, dest="reserve_threshold", metavar="NM",
                    help="EMG cohorts: also report band-width ratios without the solutions whose analysed-leg "
                         "reserves exceed NM N.m (default: the cohort file's reserve_threshold, none)")

    pm = _subcommand(sub, "modes", "EMG-driven, -hybrid, -assisted and SO on one trial, with R2/RMSE", cmd_modes)
    pm.add_argument("config", help=CONFIG_HELP + " (with [emg] channels)")
    pm.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    pm.add_argument("--json", type=_path, help="also write the metrics table as JSON to this file")
    pm.add_argument("--cache", type=_path, help=CACHE_HELP)
    pm.add_argument("--strides", type=_positive_int,
                    help="run the modes on the recording's first N stances from the configured start (default: the "
                         "configured trial only)")
    pm.add_argument("--compare", type=_path, action="append", metavar="CONFIG",
                    help="another configuration (e.g. one calibrate --write-config wrote), side by side (repeatable)")
    pm.add_argument("--report", type=_path, metavar="OUT",
                    help="write the page OUT/modes.html with figures (OUT/figures/*.svg|pdf) and mean +- SD tables")
    _contact_arguments(pm)

    pk = _subcommand(sub, "calibrate", "calibrate strengths (activation dynamics, lengths) on strides of a trial",
                     cmd_calibrate)
    pk.add_argument("config", help=CONFIG_HELP + " (with [emg] channels)")
    pk.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    pk.add_argument("--strides", type=_positive_int, default=6,
                    help="consecutive stances cut from the configured window (default: 6)")
    pk.add_argument("--calibrate-on", type=int, default=4, dest="calibrate_on",
                    help="the first K strides calibrate, the rest evaluate (default: 4)")
    pk.add_argument("--objective", choices=["minMoments", "minJCF"], default="minMoments",
                    help="calibration objective (default: minMoments)")
    pk.add_argument("--jcf-joint", choices=["hip", "knee"], default="knee", dest="jcf_joint",
                    help="joint whose peak contact force of stance minJCF adds (the EMG-informed HJCF paper's minHJCF: "
                         "hip), and whose peaks 1/2 the held-out statistics report (default: knee)")
    pk.add_argument("--write-config", type=_path, dest="write_config", metavar="OUT.toml",
                    help="write the configuration with the calibrated strengths ([calibrated] strength, per muscle) "
                         "and dynamics ([emg]) for run, modes and diagnose (default: not written)")
    pk.add_argument("--mode", choices=["emg_driven", "emg_hybrid", "emg_assisted"], default="emg_hybrid",
                    help="neural-solution mode the calibration drives (default: emg_hybrid)")
    pk.add_argument("--dynamics", action="store_true", help="also calibrate the activation dynamics A, C1, C2")
    pk.add_argument("--groups", choices=["none", "anatomical"], default="none",
                    help="muscles without EMG: 'anatomical' ties them to an EMG-mapped muscle of their anatomical "
                         "group, or gives a group without EMG one strength factor of its own (default: none, "
                         "the EMG-mapped muscles only)")
    pk.add_argument("--lengths", action="store_true",
                    help="also calibrate optimal fibre and tendon slack lengths (OpenSim tabulates a grid first)")
    pk.add_argument("--length-grid", default=(7, 25), type=_length_grid, dest="length_grid",
                    help="grid points on the fibre x tendon factor axes (default: 7x25)")
    pk.add_argument("--maxiter", type=_positive_int, default=40,
                    help="differential-evolution generations (default: 40)")
    pk.add_argument("--seed", type=int, default=0, help="seed of the global search (default: 0)")
    pk.add_argument("--json", type=_path, help="also write calibration and held-out metrics as JSON to this file")
    pk.add_argument("--cache", type=_path, help=CACHE_HELP)

    pg = _subcommand(sub, "diagnose", "where the simulation leaves a measurement, and which effect explains it",
                     cmd_diagnose)
    pg.add_argument("--dataset", required=True, help="dataset name, as in configs/*.toml [trial] dataset")
    pg.add_argument("--trial", action="append", required=True, help="trial name (repeatable), or 'all'")
    pg.add_argument("--measured", action="append", required=True,
                    help="measured file (per trial, or one with a {trial} placeholder, or 'emg')")
    pg.add_argument("--preset", choices=["opensim-so"],
                    help="reproduce OpenSim's StaticOptimization tool as the baseline (default: plain weighted SO)")
    pg.add_argument("--strides", type=_positive_int, help="split one trial into this many consecutive stances")
    pg.add_argument("--mc-samples", type=_positive_int, default=200, dest="mc_samples",
                    help="Monte Carlo weight vectors for the band and the coordination effect (default: 200)")
    pg.add_argument("--json", type=_path, help="write the result as JSON to this file (else it is printed)")
    pg.add_argument("--report", type=_path, help="also write an HTML page of the gap and the ranking")
    pg.add_argument("--metrics", metavar="NAME,...",
                    help="validation metrics to report (Amiri and Bull 2022): names or sets, comma-separated, "
                         "e.g. paper (its absolute errors and both R2), signed, all (default), rmse_pct_bw, "
                         "r2_determination, r2_correlation, peak1_magnitude_abs_error_pct, "
                         "peak2_timing_error_pct_cycle")
    pg.add_argument("--configs", type=_path, help="folder of the trial configurations (default: configs/)")
    pg.add_argument("--cache", type=_path, help=CACHE_HELP)

    # --- alpha-sweep (helper "paper", issue 25) ---
    pa = _subcommand(sub, "alpha-sweep", "the contact term's weight swept against a measured contact force: a table "
                     "of validation metrics per alpha and a figure", cmd_alpha_sweep)
    pa.add_argument("config", help=CONFIG_HELP)
    pa.add_argument("--alphas", required=True, metavar="A,B,...",
                    help="weights of the contact term, comma-separated, >= 0 (0 = plain SO), e.g. 0,0.5,1,2,5")
    pa.add_argument("--measured", required=True,
                    help="measured file, as diagnose takes it (eTibia_data.mat, a JointReaction storage, a curve); "
                         "a relative path that does not exist here is taken inside the dataset folder")
    pa.add_argument("--joint", choices=["hip", "knee"],
                    help="the analysed leg's joint whose contact force the term penalises "
                         "(default: objective.contact.joint, hip)")
    pa.add_argument("--form", choices=["linear", "squared"],
                    help="linear: alpha |F|/BW, as the paper; squared: alpha |F|^2/BW^2 "
                         "(default: objective.contact.form, linear)")
    pa.add_argument("--metrics", metavar="NAME,...",
                    help="validation metrics (as diagnose --metrics; default: all)")
    pa.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    pa.add_argument("--out", type=_path, required=True,
                    help="folder for alpha_sweep.csv, alpha_sweep.json and figures/alpha_sweep.svg|pdf")
    pa.add_argument("--cache", type=_path, help=CACHE_HELP)
    # --- end alpha-sweep ---

    pe = sub.add_parser(
        "export", help="write one strategy (sample) of a run as OpenSim .sto, CSV or MATLAB .mat files",
        description="Write one sample of a run: activations (OpenSim states storage, /forceset/<muscle>/activation), "
                    "muscle forces (N) and reserves (N.m; StaticOptimization _force.sto columns), joint contact "
                    "forces (N; JointReaction ReactionLoads labels <joint>_on_<body>_in_<frame>_fx|fy|fz, no "
                    "moments) and the sample's weights. Values are the run's Parquet values. OpenSim is not needed.",
        epilog="example:\n  mcmc-coord export runs/uhlrich2022_sub1 --sample min-knee --out exports/min-knee\n"
               "  mcmc-coord export runs/uhlrich2022_sub1 --sample 42 --format mat --condition unconstrained "
               "--out exports",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    pe.add_argument("run", type=_path, help="run folder written by `mcmc-coord run`")
    pe.add_argument("--sample", required=True, metavar="ref|min-knee|max-knee|N",
                    help="ref (sample 0, all weights 1); min-knee / max-knee (lowest / highest peak resultant "
                         "contact force of the analysed knee over the window's frames); or a sample number N")
    pe.add_argument("--format", choices=["sto", "csv", "mat"], default="sto", dest="fmt",
                    help="sto: OpenSim storages (weights as CSV); csv: one CSV per table; mat: one MATLAB file "
                         "with a struct per table (default: sto)")
    pe.add_argument("--trial", help="trial to export (needed when the run holds several)")
    pe.add_argument("--condition", help="condition, e.g. unconstrained or emg_constrained (needed when the run "
                                        "holds several)")
    pe.add_argument("--out", type=_path, required=True, help="folder for the files (created if missing)")
    pe.set_defaults(func=cmd_export)

    pd = _subcommand(sub, "data", "where the data is, or fetch it", cmd_data)
    pd.add_argument("action", choices=["where", "fetch"], help="where: print the data root; fetch: download")
    pd.add_argument("names", nargs="*", help="datasets to fetch (default: all in mcmc_coord/datasets.toml)")
    pd.add_argument("--root", type=_path,
                    help="fetch into this folder (default: $MCMC_COORD_DATA if set, else the checkout's data/, else "
                         "the per-user data folder, ~/.local/share/mcmc_coord/data on Linux)")
    pf = _subcommand(sub, "configs", "list the shipped configurations, or copy one to edit and run", cmd_configs)
    pf.add_argument("action", choices=["list", "copy"], help="list: print their names; copy NAME DEST: copy one")
    pf.add_argument("names", nargs="*", metavar="NAME DEST",
                    help="for copy: a name from `configs list` (e.g. uhlrich2022_sub1, cohorts/kainz_td_vs_pa) "
                         "and a folder or .toml file to copy it to")
    pf.add_argument("--force", action="store_true", help="replace an existing file at DEST")
    for sp in sub.choices.values():  # -q after the command too; SUPPRESS keeps a -q given before it
        sp.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="print warnings and errors only (no progress)")
    return p


def _uses_opensim(args) -> bool:
    """Whether the command may prepare a trial (and so load OpenSim)."""
    return args.command in ("prepare", "run", "calibrate", "modes", "diagnose", "alpha-sweep") or (
        args.command == "cohort" and getattr(args, "run_missing", False))


def main(argv=None) -> int:
    """Run one command; input errors exit 2 with one line, an interrupt 130 (the run resumes)."""
    global _QUIET
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (2, one line): a status, not an exit
        return exc.code if isinstance(exc.code, int) else 2
    _QUIET = bool(getattr(args, "quiet", False))
    try:
        if _uses_opensim(args):
            from .opensim_io import quiet_opensim

            quiet_opensim()  # an entry point: OpenSim's own log stays at "error" (-v logs our steps)
        return args.func(args)
    except McmcCoordError as exc:
        _error(f"mcmc-coord {args.command}: error: {exc}")
        return 2
    except BrokenPipeError:  # `mcmc-coord configs list | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 141
    except OSError as exc:  # unreadable input, read-only or full output folder: the user's to fix
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        _error(f"mcmc-coord {args.command}: error: {exc.strerror or exc}{where}")
        return 2
    except MemoryError:
        _error(f"mcmc-coord {args.command}: error: not enough memory for what was asked (fewer samples, or a "
               "smaller --chunk-size)")
        return 2
    except KeyboardInterrupt:
        _log("interrupted; finished chunks are kept, run the same command again to resume")
        return 130


def entry() -> None:
    """The process entry point (the ``mcmc-coord`` script, ``python -m mcmc_coord.cli``): ``main``'s
    status as the exit code. Before the interpreter finalizes, every object is moved out of the
    garbage collector's view (``gc.freeze``): finalization then runs as always (atexit handlers,
    module teardown, stdout and stderr flushed, files closed), but without its repeated full
    collections over the heap numba, OpenSim, pyarrow and dask leave, which took 0.3 s after a
    run's last line. Cyclic garbage left at exit is given back with the process's memory; only a
    ``__del__`` in such a cycle would not run, and every file this package writes is complete
    and closed before ``main`` returns (``atomic``). Not in ``main``: a caller in a longer-lived
    process (tests, notebooks) keeps its collector."""
    import gc

    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
