"""docs/getting-started.md's API example and the README's, run as plain scripts (``python
example.py``), as a user who copied them would run them, beside a configuration that
``mcmc-coord configs copy`` wrote (the wheel-install flow: no ``configs/`` folder). With the main
guard the getting-started example runs on local dask workers; without it, ``executor="local"``
stops in one line saying what to add. The README's (inline) example must write its report and
its export.

Planted bugs this catches: the guard check removed from ``api._executor`` (the unguarded script
then prints hundreds of lines ending "Nanny failed to start"); a guard check that also refuses a
guarded script; an example in either page that no longer runs against the API (e.g. the README
block reading ``configs/...``, which a wheel install does not have).
"""
import os
import re
import subprocess
import sys
import textwrap

import pytest

from conftest import CONFIGS, ROOT

PAGE = ROOT / "docs" / "getting-started.md"
README = ROOT / "README.md"


def api_example() -> str:
    text = PAGE.read_text()
    match = re.search(r"<!-- api-example.*?-->\s*```python\n(.*?)```", text, re.S)
    assert match, "docs/getting-started.md lost its api-example block"
    return match.group(1)


def readme_example() -> str:
    text = README.read_text()
    match = re.search(r"^## Python API\s*```python\n(.*?)```", text, re.S | re.M)
    assert match, "README.md lost its Python API block"
    return match.group(1)


def unguarded(code: str) -> str:
    """The example as a careless script: the guarded block at top level."""
    head, _, body = code.partition('if __name__ == "__main__":\n')
    assert body, "the example has no main guard"
    return head + textwrap.dedent(body)


def _script(tmp_path, code: str, cache_dir, data_dir, **extra_env):
    (tmp_path / "example.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MCMC_COORD_CACHE": str(cache_dir), "MCMC_COORD_DATA": str(data_dir),
           **extra_env}
    copy = subprocess.run([sys.executable, "-c", "import sys; from mcmc_coord.cli import main; sys.exit(main())",
                           "configs", "copy", "uhlrich2022_sub1", "."], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=120)
    assert copy.returncode == 0, copy.stderr
    assert (tmp_path / "uhlrich2022_sub1.toml").read_bytes() == (CONFIGS / "uhlrich2022_sub1.toml").read_bytes()
    return subprocess.run([sys.executable, "example.py"], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=900)


def test_unguarded_local_run_fails_in_one_line(tmp_path, cache_dir, data_dir):
    """A usage error: one line, exit status 2, nothing started. Planted bug: the SystemExit's
    code the message (Python prints it and exits 1), or 2 without the line printed. With the
    numpy kernel the local workers are processes (with the numba one they are threads, which
    need no guard for one run: tests/test_main_guard.py)."""
    proc = _script(tmp_path, unguarded(api_example()), cache_dir, data_dir, MCMC_COORD_KERNEL="numpy")
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert 'if __name__ == "__main__":' in line and "example.py" in line
    assert not (tmp_path / "runs").exists()  # nothing started


@pytest.mark.slow
def test_api_example_runs_as_a_plain_script(tmp_path, cache_dir, data_dir, uhlrich):
    proc = _script(tmp_path, api_example(), cache_dir, data_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Nanny" not in proc.stderr
    assert re.search(r"^200 samples; knee peak \d+\.\d\d to \d+\.\d\d BW$", proc.stdout, re.M), proc.stdout[-2000:]
    assert (tmp_path / "runs" / "api-example" / "report.html").is_file()


@pytest.mark.slow
def test_readme_example_runs_as_a_plain_script(tmp_path, cache_dir, data_dir, uhlrich):
    proc = _script(tmp_path, readme_example(), cache_dir, data_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "runs" / "small" / "report.html").is_file()
    assert proc.stdout.splitlines()[-1] == "runs/small/report.html"
    assert "'knee': {'mean':" in proc.stdout  # Table 3 (mean and SD over stance, BW) was printed
    assert sorted(p.suffix for p in (tmp_path / "exports").iterdir()) and any(
        p.name.endswith("_activation.sto") for p in (tmp_path / "exports").rglob("*"))
