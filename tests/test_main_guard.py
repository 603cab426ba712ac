"""``api._executor``'s main-guard check looks at what the local cluster starts. A plain script
without ``if __name__ == "__main__":`` runs one run on local worker threads (the numba kernel
starts no process that would re-import it); with worker processes it stops at once in one line,
as does ``run_many``, whose prepares a cluster of threads runs in spawned processes.

Planted bugs: ``_local_processes`` ignoring the worker kind (the threaded script is refused, as
before); ``_local_processes`` returning False for threads whatever ``several`` says (the
unguarded ``run_many`` is not refused); the check dropped (the process script starts workers
that re-run it).
"""
import os
import subprocess
import sys

import pytest

from conftest import CONFIGS, ROOT

SCRIPT = """
import mcmc_coord as mc
from mcmc_coord.cluster import ClusterSpec

cfg = mc.load_config({config!r}, overrides={{"run.samples": 6, "run.chunk_size": 3}})
spec = ClusterSpec(workers=2, local_workers={kind!r})
{call}
print("ran", {result})
"""
RUN = ('run = mc.run(cfg, "runs/guard", executor=spec, cache={cache!r})', "run.summary.samples")
RUN_MANY = ('runs = mc.run_many([cfg], "runs", executor=spec, cache={cache!r})', "len(runs)")


def _script(tmp_path, kind: str, call: tuple[str, str], cache_dir, data_dir):
    code = SCRIPT.format(config=str(CONFIGS / "uhlrich2022_sub1.toml"), kind=kind,
                         call=call[0].format(cache=str(cache_dir)), result=call[1])
    (tmp_path / "script.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MCMC_COORD_DATA": str(data_dir)}
    env.pop("MCMC_COORD_KERNEL", None)
    return subprocess.run([sys.executable, "script.py"], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=600)


def _refused(proc, tmp_path):
    assert proc.returncode == 2, proc.stderr[-3000:]
    (line,) = proc.stderr.strip().splitlines()
    assert 'if __name__ == "__main__":' in line and "script.py" in line
    assert not (tmp_path / "runs").exists()  # nothing started


def test_unguarded_script_runs_on_worker_threads(tmp_path, cache_dir, data_dir, uhlrich):
    pytest.importorskip("numba")
    proc = _script(tmp_path, "threads", RUN, cache_dir, data_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines()[-1] == "ran 6"
    assert "Nanny" not in proc.stderr


def test_unguarded_script_with_worker_processes_fails_in_one_line(tmp_path, cache_dir, data_dir, uhlrich):
    _refused(_script(tmp_path, "processes", RUN, cache_dir, data_dir), tmp_path)


def test_unguarded_run_many_on_threads_fails_in_one_line(tmp_path, cache_dir, data_dir, uhlrich):
    """Several runs prepare their missing trials in spawned processes, even on a cluster of threads."""
    _refused(_script(tmp_path, "threads", RUN_MANY, cache_dir, data_dir), tmp_path)
