"""The command line explains itself: help for every option, choices, --set, --quiet, clean errors.

No OpenSim: these run in the fast suite.
"""
import argparse

import pytest

from mcmc_coord import cli
from mcmc_coord.cli import Progress, build_parser, main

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


@pytest.mark.parametrize("done,total,units", [(0, 10, 0), (3, 10, 1500), (10, 10, 5000)])
def test_progress_never_prints_nan(done, total, units):
    """Planted bug: an ETA computed before any rate exists ('ETA nan s')."""
    line = Progress("t").line(done, total, units)
    assert "nan" not in line.lower() and "inf" not in line.lower()


def test_progress_after_resume_does_not_count_verified_chunks_as_speed():
    p = Progress("t")
    assert "starting" in p.line(5, 10, 2500)  # five chunks verified from an earlier run: no rate yet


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
    """Planted bug: ``mcmc_coord.diagnose`` / ``.modes`` rebound to the subpackage/module once some
    code imports ``mcmc_coord.diagnose.engine`` (the function is then not callable)."""
    import importlib

    import mcmc_coord as mc

    importlib.import_module("mcmc_coord.diagnose.engine")
    importlib.import_module("mcmc_coord.diagnose.workflow")
    importlib.import_module("mcmc_coord.modes")
    assert callable(mc.diagnose) and mc.diagnose.__module__ == "mcmc_coord.api"
    assert callable(mc.modes) and mc.modes.__module__ == "mcmc_coord.api"
    assert set(mc.__all__) >= {"load_config", "prepare", "run", "open_run", "diagnose", "calibrate", "modes"}
