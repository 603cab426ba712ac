"""The command line explains itself: help for every option, choices, --set, --quiet, clean errors.

No OpenSim: these run in the fast suite.
"""
import argparse

import pytest

from mcmc_coord import cli
from mcmc_coord.cli import build_parser, main

from conftest import CONFIGS


def _subparsers(parser):
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


def test_every_option_of_every_command_has_help():
    """Planted bug: an option added without help= (as config, --samples, --seed were)."""
    missing = []
    for name, sp in _subparsers(build_parser()).items():
        for action in sp._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not action.help:
                missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing


def test_every_command_has_an_example():
    for name, sp in _subparsers(build_parser()).items():
        assert sp.epilog and "mcmc-coord" in sp.epilog, name


def test_condition_has_choices():
    run = _subparsers(build_parser())["run"]
    (condition,) = [a for a in run._actions if a.dest == "condition"]
    assert set(condition.choices) == {"unconstrained", "emg_constrained"}


class _Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def _progress(monkeypatch, total=5000):
    """A Progress writing to a string (off a terminal: one line per tenth), on a clock the test moves."""
    import io

    clock = _Clock()
    monkeypatch.setattr(cli.time, "perf_counter", clock)
    out = io.StringIO()
    return cli.Progress("t", total, file=out), out, clock


def test_progress_never_prints_nan(monkeypatch):
    """Planted bug: an ETA computed before any rate exists ('ETA nan s')."""
    p, out, clock = _progress(monkeypatch)
    for done, units in [(0, 0), (3, 1500), (10, 5000)]:
        p(done, 10, units)
        clock.now += 2.0
    assert "nan" not in out.getvalue().lower() and "inf" not in out.getvalue().lower()
    assert "?" in out.getvalue().splitlines()[0]  # no rate yet: no made-up ETA


def test_progress_clock_starts_at_the_first_chunk_and_skips_verified_ones(monkeypatch):
    """Planted bugs: the clock started when the bar is made (before the cluster and the OpenSim
    prepare: a 100 s prepare then shows as solving time); chunks verified from an earlier run
    counted as this run's speed (rate 3000/2 s instead of 500/2 s)."""
    p, out, clock = _progress(monkeypatch)
    clock.now += 100.0  # cluster start and prepare
    p(5, 10, 2500)  # five chunks verified from an earlier run
    clock.now += 2.0
    p(6, 10, 3000)
    last = out.getvalue().splitlines()[-1]
    assert "3000/5000 samples" in last and "[00:02<00:08, 250.00 samples/s]" in last, last


def test_progress_final_line_and_seconds_agree(monkeypatch):
    """The final line shows the run's own count and the elapsed time the "done" line repeats."""
    p, out, clock = _progress(monkeypatch, total=5000)
    p(0, 4, 0)
    for k in range(1, 5):
        clock.now += 1.5
        p(k, 4, min(4 * 1300, 1300 * k) if k < 4 else 4990)  # a tempered run's count may differ
    last = out.getvalue().splitlines()[-1]
    assert "100%" in last and "4990/4990 samples" in last and "[00:06<00:00" in last, last
    assert p.seconds == pytest.approx(6.0) and cli._clock(p.seconds) == "00:06"


def test_progress_quiet_prints_nothing(monkeypatch):
    p, out, clock = _progress(monkeypatch)
    monkeypatch.setattr(cli, "_QUIET", True)
    p(0, 2, 0)
    p(2, 2, 10)
    assert out.getvalue() == ""


def test_set_overrides_reach_the_validated_config():
    args = build_parser().parse_args(["run", str(CONFIGS / "uhlrich2022_sub1.toml"), "--set", "run.samples=37",
                                      "--set", "run.levels=[1, 10]", "--set", "emg.tolerance=0.05"])
    cfg = cli._config(args)
    assert cfg.run.samples == 37 and tuple(cfg.run.levels) == (1, 10) and cfg.emg.tolerance == 0.05


@pytest.mark.parametrize("bad", ["run.samples", "=3", "run.nosuchkey=3", "run.samples=-4"])
def test_bad_set_is_one_line_exit_2(bad, capsys, tmp_path):
    code = main(["run", str(CONFIGS / "uhlrich2022_sub1.toml"), "--set", bad, "--out", str(tmp_path / "r"),
                 "--scheduler", "inline"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "error" in err
    assert not (tmp_path / "r").exists()


def test_report_of_a_folder_that_is_not_a_run(tmp_path, capsys):
    """Planted bug: report on an arbitrary folder printing a traceback (exit 1)."""
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a run folder" in err


def test_quiet_keeps_warnings_only(capsys):
    assert main(["-q", "data", "where"]) == 0
    cli._log("information")
    cli._log("warning: something")
    err = capsys.readouterr().err
    assert "information" not in err and "warning: something" in err
    assert main(["data", "where"]) == 0  # without -q the next command logs again
    cli._log("information")
    assert "information" in capsys.readouterr().err


def test_quiet_still_prints_errors(capsys, tmp_path):
    """Planted bug: --quiet swallowing the one-line error of a failing command."""
    assert main(["-q", "report", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err


def test_api_functions_survive_imports_of_same_named_submodules():
    """``mcmc_coord.solve`` names the subpackage and its function (the only such pair left: the
    diagnosis engine and the modes live in ``diagnosis`` and ``emg_modes``). Planted bug: the
    face binding ``solve`` lazily, so a later ``import mcmc_coord.solve.window`` turns
    ``mc.solve`` into the subpackage."""
    import importlib

    import mcmc_coord as mc

    for name in ("mcmc_coord.solve.window", "mcmc_coord.diagnosis.engine", "mcmc_coord.workflows.diagnose",
                 "mcmc_coord.emg_modes"):
        importlib.import_module(name)
    assert callable(mc.solve) and mc.solve.__module__ == "mcmc_coord.solve.problem"
    assert callable(mc.diagnose) and mc.diagnose.__module__ == "mcmc_coord.api"
    assert callable(mc.modes) and mc.modes.__module__ == "mcmc_coord.api"
    assert set(mc.__all__) >= {"load_config", "prepare", "run", "open_run", "diagnose", "calibrate", "modes"}


def test_import_is_cheap_and_loads_no_heavy_dependency():
    """``import mcmc_coord`` in a fresh interpreter loads none of scipy, pyarrow, osqp, qpsolvers,
    dask, opensim (planted bug: an eager ``from .api import ...`` in ``__init__``, or a top-level
    ``import qpsolvers`` in ``solve/``), and names every public function without importing it.
    The time budget (0.2 s) is measured by ``bench/perf.py``, not asserted here."""
    import subprocess
    import sys

    code = ("import sys, mcmc_coord; "
            "heavy = [m for m in ('scipy', 'pyarrow', 'osqp', 'qpsolvers', 'dask', 'distributed', 'opensim', 'pandas')"
            " if m in sys.modules]; print(heavy); assert not heavy, heavy; "
            "assert 'mcmc_coord.api' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_a_reader_that_leaves_early_is_no_error(capsys, monkeypatch):
    """`mcmc-coord configs list | head -1`: the pipe closes under the writer; that is the reader's
    choice, not an error line (planted bug caught: BrokenPipeError reported as an OSError)."""
    import io
    import os

    class Closed(io.StringIO):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):  # the handler points the descriptor at /dev/null
            return os.open(os.devnull, os.O_WRONLY)

    monkeypatch.setattr("sys.stdout", Closed())
    assert main(["configs", "list"]) == 141
    assert "error" not in capsys.readouterr().err
