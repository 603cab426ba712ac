"""Cohorts and several configurations on one cluster: every member's folder is the folder a run
of its own makes (Parquet bytes, plans, completion), with the members' chunks streaming through
the same workers side by side; and the pieces that make it so (``side_by_side``,
``map_on_workers``) on their own."""
import sys
import threading
from pathlib import Path

import pytest

from mcmc_coord.cli import main
from mcmc_coord.errors import RunError

from conftest import CONFIGS, ROOT

sys.path.insert(0, str(ROOT))
from bench.compare_runs import compare_parquet  # noqa: E402  the project's bit-for-bit comparison

MEMBERS = {"TD": "kainz2024_TD06", "PA": "kainz2024_PA01"}  # two children, 52 and 86 frames
SAMPLES, CHUNK = 50, 20  # 3 chunks each (20, 20, 10): the members' chunks interleave on 2 workers


class _Cluster:
    """An executor as ``side_by_side`` sees one: with workers (so tasks run side by side)."""
    has_workers = True


# --- side_by_side and map_on_workers (no OpenSim, no dask) ---------------------------------------


@pytest.mark.parametrize("kind", ["fake", "threads"])
def test_side_by_side_runs_tasks_at_once_in_order(kind):
    """On an executor with workers (a stand-in, and plain local worker threads, which have no dask
    client). Planted: tasks run one after another (the barrier of two would time out; so it did
    with ``side_by_side`` asking for a client), or results in completion order (the second task
    finishes first here)."""
    from mcmc_coord.cluster import ClusterSpec, open_executor
    from mcmc_coord.workflows.run import side_by_side

    if kind == "threads":
        with open_executor(ClusterSpec(workers=2, local_workers="threads"), log=lambda msg: None) as ex:
            _side_by_side_at_once(ex)
    else:
        _side_by_side_at_once(_Cluster())
    # inline (no client): one after another in this thread
    names = []
    assert side_by_side([lambda: names.append(threading.current_thread().name) or 1] * 2, None) == [1, 1]
    assert names == [threading.main_thread().name] * 2


def _side_by_side_at_once(executor):
    from mcmc_coord.workflows.run import side_by_side

    barrier = threading.Barrier(2, timeout=10)
    second_done = threading.Event()

    def first():
        barrier.wait()
        assert second_done.wait(10)
        return "first"

    def second():
        barrier.wait()
        second_done.set()
        return "second"

    assert side_by_side([first, second], executor) == ["first", "second"]


def test_side_by_side_tasks_submit_in_their_order_of_priority():
    """Each task's submissions carry a priority falling with its rank, so the workers take an
    earlier member's chunks first (dask alone let later members' chunks overtake). Planted: no
    priority (every task submits at the default 0)."""
    from mcmc_coord.cluster import current_priority
    from mcmc_coord.workflows.run import side_by_side

    tasks = [current_priority for _ in range(4)]
    assert side_by_side(tasks, _Cluster(), in_flight=2) == [4, 3, 2, 1]
    assert current_priority() == 0  # this thread's submissions untouched


def test_side_by_side_error_stops_the_tasks_not_started():
    """The first error is raised once the running tasks finished; queued ones never start.
    Planted: an error swallowed, or queued tasks still run by the pool's free threads."""
    from mcmc_coord.workflows.run import side_by_side

    started = []
    gate = threading.Event()

    slow_running = threading.Event()

    def failing():
        started.append("bad")
        slow_running.wait(5)  # fail while the other task runs
        raise RunError("member failed")

    def slow():
        started.append("slow")
        slow_running.set()
        gate.wait(0.5)
        return 1

    later = [lambda k=k: started.append(f"later{k}") for k in range(3)]
    with pytest.raises(RunError, match="member failed"):
        side_by_side([failing, slow, *later], _Cluster(), in_flight=2)
    assert "bad" in started and "slow" in started
    # none: the failing task's thread starts nothing after it, whichever thread wakes first (CI
    # once saw that thread take two queued tasks before the caller cancelled them)
    assert [s for s in started if s.startswith("later")] == []


def test_several_runs_scheduler_assigns_every_task_at_once():
    """A scheduler started for several runs does not queue "root-ish" tasks (queued chunks of one
    member starved behind the later members' eagerly assigned ones); other schedulers keep dask's
    default. The scheduler starts in a background thread: the block must reach it there. Planted:
    the block setting nothing (dask's queue left on); the start not run in the caller's context."""
    import math

    from mcmc_coord.cluster import ClusterSpec, open_executor, several_runs, starts_in_background

    spec = ClusterSpec(workers=1, local_workers="dask-threads")
    assert starts_in_background(spec)
    with several_runs(), open_executor(spec) as ex:
        assert math.isinf(ex.cluster.scheduler.WORKER_SATURATION)
    with open_executor(spec) as ex:
        assert not math.isinf(ex.cluster.scheduler.WORKER_SATURATION)


def test_map_on_workers_inline_keeps_order():
    from mcmc_coord.cluster import Executor, map_on_workers

    assert list(map_on_workers(Executor(), lambda x: x * x, [3, 1, 2])) == [9, 1, 4]


def test_prepare_all_prepares_each_missing_trial_once(tmp_path, monkeypatch, data_dir):
    """Cohort units of one trial (a unit's two conditions) are one prepare; cached trials none;
    the cache and data given as absolute paths (workers may run in another folder). In this process
    without a local cluster (batch workers need no OpenSim). Planted: no de-duplication (two
    workers extracting one cache entry at once), or a cached trial prepared again."""
    import mcmc_coord.workflows.prepare as prep
    from mcmc_coord.cluster import Executor, local_workers
    from mcmc_coord.config import load_config
    from mcmc_coord.workflows.run import cache_entry, prepare_all

    calls = []
    monkeypatch.setattr(prep, "prepare", lambda cfg, cache=None, data_root=None: calls.append(
        (cfg.trial.name, cache, data_root)) or (None, cache_entry(cfg, cache)))
    monkeypatch.chdir(tmp_path)
    td, pa = (load_config(CONFIGS / f"{n}.toml") for n in MEMBERS.values())
    cached = cache_entry(pa, tmp_path / "cache")
    cached.mkdir(parents=True)
    (cached / "trial.json").write_text("{}")
    assert not local_workers(Executor())
    cfgs = [td, td.with_run(condition="emg_constrained"), td.with_run(samples=7), pa]
    assert prepare_all(cfgs, Executor(), Path("cache"), log=lambda m: None) == 1
    assert [c[0] for c in calls] == [td.trial.name]
    assert calls[0][1] == tmp_path / "cache" and calls[0][2].is_absolute()


# --- members identical to separate runs (OpenSim prepares: cached in $MCMC_COORD_TEST_CACHE) ----


def _small_configs(folder: Path) -> Path:
    """The members' shipped configurations with chunks of CHUNK samples ([run] is their last table)."""
    folder.mkdir()
    for name in MEMBERS.values():
        text = (CONFIGS / f"{name}.toml").read_text()
        assert text.rstrip().splitlines()[-1].startswith("weight_file")  # still inside [run]
        (folder / f"{name}.toml").write_text(text + f"chunk_size = {CHUNK}\n")
    return folder


def _cohort_file(path: Path, runs: Path) -> Path:
    groups = "\n".join(f'{g} = ["{n}"]' for g, n in MEMBERS.items())
    path.write_text(f'name = "two_children"\nruns = "{runs}"\ncompare_groups = false\n[groups]\n{groups}\n')
    return path


@pytest.fixture(scope="module")
def separate(tmp_path_factory, cache_dir, data_dir):
    """Each member as a run of its own, in this process (--scheduler inline)."""
    base = tmp_path_factory.mktemp("separate")
    configs = _small_configs(base / "configs")
    for name in MEMBERS.values():
        assert main(["-q", "run", str(configs / f"{name}.toml"), "--samples", str(SAMPLES), "--scheduler", "inline",
                     "--cache", str(cache_dir), "--out", str(base / "runs" / name)]) == 0
    return configs, base / "runs"


def _same_as_separate(folder: Path, separate_folder: Path) -> None:
    from mcmc_coord.store import read_manifest

    cmp = compare_parquet(separate_folder, folder)
    assert cmp["same_file_list"] and cmp["files"] >= 2 * 3, cmp  # results and weights of 3 chunks
    assert cmp["columns_different"] == 0 and cmp["columns_compared"] > 0, cmp
    mine, theirs = read_manifest(folder), read_manifest(separate_folder)
    assert mine["plans"] == theirs["plans"] and mine["complete"] == theirs["complete"]
    strip = {"seconds", "results", "weights"}  # timing, and paths (sha256 and rows compared below)
    for key, rec in theirs["chunks"].items():
        assert {k: v for k, v in mine["chunks"][key].items() if k not in strip} == \
            {k: v for k, v in rec.items() if k not in strip}
        for part in ("results", "weights"):
            assert mine["chunks"][key][part]["sha256"] == rec[part]["sha256"]


@pytest.mark.slow
def test_cohort_on_one_cluster_equals_separate_runs(separate, cache_dir, tmp_path, capsys):
    """``cohort --run-missing`` on a local cluster of 2 workers: both members run side by side
    (their prepared trials loaded once each) and each folder equals its separate inline run, byte
    for byte. Planted: the units' tasks closing over the last unit (every task runs one member),
    a member's chunks solved on the other member's trial (wrong trial name and results). Its tables
    (bands from the columns the chunks handed back) equal those of the same cohort read from the
    separate runs' files; planted: a chunk's columns left out of the bands (``solved_columns``)."""
    configs, runs = separate
    cohort = _cohort_file(tmp_path / "c.toml", tmp_path / "runs")
    assert main(["cohort", str(cohort), "--run-missing", "--samples", str(SAMPLES), "--configs", str(configs),
                 "--workers", "2", "--cache", str(cache_dir),
                 "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    for name in MEMBERS.values():
        assert f"running {name}" in err
        _same_as_separate(tmp_path / "runs" / name, runs / name)
    assert (tmp_path / "out" / "cohort.html").is_file()
    read = _cohort_file(tmp_path / "read.toml", runs)
    assert main(["-q", "cohort", str(read), "--configs", str(configs), "--samples", str(SAMPLES),
                 "--out", str(tmp_path / "read")]) == 0
    for name in ("cohort.md", "cohort.json"):
        assert (tmp_path / "out" / name).read_text() == (tmp_path / "read" / name).read_text(), name


@pytest.mark.slow
def test_run_with_several_configurations_equals_separate_runs(separate, cache_dir, tmp_path, capsys):
    """``run A B --out DIR``: one cluster, each into DIR/<name>, identical to the separate runs;
    the same command again resumes (nothing recomputed: the chunk files stay the same)."""
    configs, runs = separate
    args = ["run", *[str(configs / f"{n}.toml") for n in MEMBERS.values()], "--samples", str(SAMPLES),
            "--workers", "2", "--cache", str(cache_dir), "--out", str(tmp_path / "many")]
    assert main(args) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str((tmp_path / "many" / n).resolve()) for n in MEMBERS.values()]
    for name in MEMBERS.values():
        _same_as_separate(tmp_path / "many" / name, runs / name)
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "many").rglob("chunk-*.parquet")}
    assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "many").rglob("chunk-*.parquet")} == stamp



def test_the_cohort_page_module_imports_in_the_background_and_a_failure_stays_quiet(monkeypatch):
    """``run_cohort`` imports the page's module (matplotlib, the figures) while its runs solve. A
    failed import leaves no traceback there (the page's own import reports it). Planted bugs: the
    import not made; its error printed by the thread."""
    import sys
    import threading

    from mcmc_coord.workflows.cohort import _import_in_background

    def join():
        for thread in threading.enumerate():
            if thread.name == "mcmc-coord-import":
                thread.join(30)

    raised = []
    monkeypatch.setattr(threading, "excepthook", raised.append)  # what would print a thread's traceback
    sys.modules.pop("tabnanny", None)
    _import_in_background("tabnanny")  # a stdlib module nothing here imports
    join()
    assert "tabnanny" in sys.modules
    _import_in_background("mcmc_coord.no_such_module")
    join()
    assert raised == []
