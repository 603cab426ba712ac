"""The process entry point (``cli.entry``): ``main``'s status is the exit code, stdout and stderr
arrive whole, and the interpreter exits without full garbage collections over the heap
(``gc.freeze``, 0.3 s after a run's last line). The console script is that entry point."""
import subprocess
import sys
import tomllib

from conftest import ROOT

ENV = {"PYTHONPATH": str(ROOT)}


def _cli(*args, code=None):
    import os

    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "mcmc_coord.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120, env={**os.environ, **ENV})


def test_the_exit_code_and_output_are_mains():
    """A bad input exits 2 with its one line, a listing exits 0 with every line (the same as
    ``main`` prints in-process). Planted bug caught: ``entry`` returning ``main``'s status
    instead of exiting with it (every command exits 0)."""
    bad = _cli("run", str(ROOT / "no_such.toml"))
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.count("\n") == 1 and "configuration file not found" in bad.stderr
    listing = _cli("configs", "list")
    assert listing.returncode == 0
    names = sorted(p.stem for p in (ROOT / "configs").glob("*.toml"))
    assert [line for line in listing.stdout.splitlines() if line in names] == names
    assert _cli("--version").stdout.startswith("mcmc-coord ")


def test_the_interpreter_exits_with_the_heap_frozen():
    """By the time the atexit handlers run, ``entry`` has frozen the collector's objects (so the
    finalization's collections skip them). Planted bug caught: the ``gc.freeze`` dropped."""
    code = ("import atexit, gc, sys\n"
            "atexit.register(lambda: print('frozen', gc.get_freeze_count() > 1000, flush=True))\n"
            "from mcmc_coord.cli import entry\n"
            "sys.argv = ['mcmc-coord', '--version']\n"
            "entry()\n")
    proc = _cli(code=code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-2:] == ["mcmc-coord 0.1.0", "frozen True"], proc.stdout


def test_the_console_script_is_the_entry_point():
    """``pip install`` makes ``mcmc-coord`` call ``cli.entry`` (not ``main``, which a test or a
    notebook calls in-process and which must leave the collector alone)."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["mcmc-coord"] == "mcmc_coord.cli:entry"
