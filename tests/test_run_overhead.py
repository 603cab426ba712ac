"""What a run does besides solving, made cheaper (issue 24), with its results and checks unchanged:
numpy average ranks for the diagnostics, chunks without dictionary pages, reads of only the asked
columns, one verified read for the diagnostics and the feasibility verdict, and a local cluster
started in the background (synthetic trial, no OpenSim, no dask)."""
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import rankdata

from mcmc_coord import cluster as cluster_module
from mcmc_coord.cluster import ClusterSpec, open_executor
from mcmc_coord.config import config_from_dict
from mcmc_coord.diagnostics import (average_ranks, diagnostic_table, knee_column, leg_reserve_per_solution,
                                    reserve_columns)
from mcmc_coord.errors import RunError
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.store import chunk_records, read_chunk_file, read_results
from mcmc_coord.workflows.run import run_settings

from synthetic import synthetic_trial

RAW = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                      "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                      "external_loads": "x.xml"},
       "run": {"chunk_size": 4}}


def run(trial, out, n=10):
    sampled = leg_muscles(trial.muscles, "l")
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=0).draw(n))
    return execute(run_settings(config_from_dict(RAW, "synthetic")), trial, weights, out, condition="unconstrained",
                   sampler_info={"name": "iid"})


def test_average_ranks_are_scipys_to_the_bit():
    """The diagnostics' ranks without importing scipy.stats. Planted bug: ties given their first
    rank plus one half ((starts + ends) / 2) instead of their mean."""
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(4, 500)), rng.integers(0, 6, size=(3, 40)).astype(float), np.zeros((2, 5)),
             np.array([0.0, -0.0, 1.0, 1.0, 1.0, -2.0]), np.array([[1.0, np.nan, 0.5]])]
    for x in cases:
        expected = rankdata(x, method="average", axis=None).reshape(x.shape)
        got = average_ranks(x)
        assert got.shape == x.shape and got.dtype == expected.dtype
        assert got.tobytes() == expected.tobytes(), x


def test_chunks_hold_no_dictionary_pages_and_read_back_the_values_written(tmp_path):
    """Dictionary encoding of solver floats is wasted work (``store.DICTIONARY``). Planted bug:
    the writer's default dictionary left on."""
    trial = synthetic_trial()
    manifest = run(trial, tmp_path)
    for rec in manifest["chunks"].values():
        for part in ("results", "weights"):
            meta = pq.read_metadata(tmp_path / rec[part]["path"])
            for g in range(meta.num_row_groups):
                for c in range(meta.num_columns):
                    encodings = meta.row_group(g).column(c).encodings
                    assert not any("DICTIONARY" in e for e in encodings), (part, encodings)
    full = read_results(tmp_path)
    assert set(full["sample"].to_numpy()) == set(range(10))


def test_a_column_read_parses_only_those_columns_and_still_verifies_the_file(tmp_path):
    """``read_results(columns=...)`` parses only the asked columns of each chunk, with the values
    of a full read; a damaged file is refused all the same, and a column the chunks lack is a
    ``RunError``. Planted bug: the file's hash left unchecked."""
    trial = synthetic_trial()
    run(trial, tmp_path)
    columns = ["sample", "frame", knee_column(trial), *reserve_columns(trial)]
    part = read_results(tmp_path, columns=columns)
    assert part.column_names == columns
    assert part.equals(read_results(tmp_path).select(columns))
    rec = chunk_records(tmp_path)[0]
    assert read_chunk_file(tmp_path, rec, "results", ["frame"]).column_names == ["frame"]
    with pytest.raises(RunError, match="no column"):
        read_results(tmp_path, columns=["sample", "no_such_column"])
    path = tmp_path / rec["results"]["path"]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: the file may still parse
    path.write_bytes(bytes(data))
    with pytest.raises(RunError, match="SHA-256"):
        read_results(tmp_path, columns=["sample"])


def test_the_feasibility_read_reuses_the_diagnostics_read_but_never_a_replaced_file(tmp_path):
    """``leg_reserve_per_solution`` after ``diagnostic_table`` takes the columns from that verified
    read; a chunk file replaced since is read and checked again. Planted bug: the reuse keyed on the
    manifest's SHA-256 only (a damaged file then passes unseen)."""
    trial = synthetic_trial()
    run(trial, tmp_path)
    diagnostic_table(tmp_path, trial, "unconstrained")
    fresh = read_results(tmp_path, columns=["sample", "leg_reserve_max_nm", "leg_reserve_max_pct"])
    nm, pct = leg_reserve_per_solution(tmp_path, trial, "unconstrained")
    samples, first = np.unique(fresh["sample"].to_numpy(), return_index=True)
    assert nm.tobytes() == fresh["leg_reserve_max_nm"].to_numpy()[first].tobytes() and nm.size == 10
    assert pct.tobytes() == fresh["leg_reserve_max_pct"].to_numpy()[first].tobytes()
    diagnostic_table(tmp_path, trial, "unconstrained")
    rec = chunk_records(tmp_path)[1]
    path = tmp_path / rec["results"]["path"]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    time.sleep(0.01)  # a new modification time even on coarse clocks
    path.write_bytes(bytes(data))
    with pytest.raises(RunError, match="SHA-256"):
        leg_reserve_per_solution(tmp_path, trial, "unconstrained")


class FakeClient:
    """What ``Executor`` asks of a dask client, without dask."""

    def __init__(self):
        self.closed = False
        self.scheduler = type("S", (), {"address": "tcp://127.0.0.1:1"})()
        self.dashboard_link = "http://127.0.0.1:2/status"

    def nthreads(self):
        return {"w1": 1, "w2": 1}

    def close(self):
        self.closed = True


def test_a_local_cluster_starts_in_the_background_and_its_failure_shows_at_first_use(monkeypatch):
    """``open_executor`` returns at once for a local cluster (the run loads its trial meanwhile);
    the first use waits for it; a start that failed raises its error at that use, and closing
    an executor never used does not. Planted bugs: the start's error swallowed (the executor then
    looks like an inline one and the run would silently run in-process); the executor closed
    before the start finished (the started cluster left running)."""
    client = FakeClient()

    def slow_connect(spec):
        time.sleep(0.5)
        return client, None

    monkeypatch.setattr(cluster_module, "_connect", slow_connect)
    lines = []
    t0 = time.perf_counter()
    with open_executor(ClusterSpec(workers=2, local_workers="dask-threads"), log=lines.append) as ex:
        assert time.perf_counter() - t0 < 0.4 and ex.starting
        assert "starting" in ex.description
        assert ex.n_workers == 2 and ex.client is client  # waits for the start
        assert lines == ["executor: cluster tcp://127.0.0.1:1, 2 workers, dashboard http://127.0.0.1:2/status"]
    assert client.closed
    unused = FakeClient()
    monkeypatch.setattr(cluster_module, "_connect", lambda spec: (time.sleep(0.3), (unused, None))[1])
    with open_executor(ClusterSpec(workers=2, local_workers="dask-threads"), log=lines.append):
        pass  # never used: closing waits for the start, then closes what it started
    assert unused.closed

    def failing(spec):
        raise RunError("the workers could not start")

    monkeypatch.setattr(cluster_module, "_connect", failing)
    with open_executor(ClusterSpec(workers=2, local_workers="dask-threads"), log=lines.append) as ex:
        with pytest.raises(RunError, match="could not start"):
            ex.bind(object())
        with pytest.raises(RunError, match="could not start"):  # every use, not only the first
            ex.client
    with open_executor(ClusterSpec(workers=2, local_workers="dask-threads"), log=lines.append):
        pass  # a failed start never used: no error on closing


def _run_keeping(trial, out, n=10):
    from mcmc_coord.diagnostics import diagnostic_columns
    from mcmc_coord.runner import solved_columns

    sampled = leg_muscles(trial.muscles, "l")
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=0).draw(n))
    kept = {}
    manifest = execute(run_settings(config_from_dict(RAW, "synthetic")), trial, weights, out, condition="unconstrained",
                       sampler_info={"name": "iid"}, keep=diagnostic_columns(trial), kept=kept)
    assert not any("columns" in r for r in manifest["chunks"].values())  # never into the manifest
    return solved_columns(manifest, trial.name, "unconstrained", kept)


def test_a_fresh_runs_diagnostics_come_from_its_chunks_as_the_files_give_them(tmp_path, monkeypatch):
    """A run's diagnostics and reserve verdict take the columns its chunks handed back instead of
    reading the files back: the same bytes as from the files. A resumed run (a chunk solved before)
    reads its files. Planted bugs: ``solved_columns`` taking the chunks solved now when others were
    done before (the resumed diagnostics then miss samples); a kept column not the one stored."""
    import json

    from mcmc_coord import diagnostics as diag_module
    from mcmc_coord.diagnostics import run_diagnostics
    from mcmc_coord.feasibility import resolve_threshold

    trial = synthetic_trial()
    columns = _run_keeping(trial, tmp_path)
    threshold = resolve_threshold("auto", None)
    read = run_diagnostics(tmp_path, trial, "unconstrained", threshold)
    diag_module._LAST_READ.clear()
    monkeypatch.setattr(diag_module, "_read_once", lambda *a, **k: pytest.fail("read the files back"))
    kept = run_diagnostics(tmp_path, trial, "unconstrained", threshold, columns=columns)
    assert json.dumps(kept, sort_keys=True) == json.dumps(read, sort_keys=True)
    nm, pct = leg_reserve_per_solution(tmp_path, trial, "unconstrained", columns)
    monkeypatch.undo()
    nm_read, pct_read = leg_reserve_per_solution(tmp_path, trial, "unconstrained")
    assert nm.tobytes() == nm_read.tobytes() and pct.tobytes() == pct_read.tobytes() and nm.size == 10
    full = read_results(tmp_path)
    for name, values in columns.items():
        assert values.dtype == full[name].to_numpy().dtype and values.tobytes() == full[name].to_numpy().tobytes()
    rec = chunk_records(tmp_path)[1]  # resumed: one chunk lost, the others done before
    (tmp_path / rec["results"]["path"]).unlink()
    assert _run_keeping(trial, tmp_path) is None


def test_a_run_builds_and_writes_its_tables_without_importing_pandas(tmp_path):
    """pyarrow's ``pa.array``/``pa.table`` import pandas to check for its objects (0.4 s of CPU);
    the chunks' tables are made without them, with the values, types and schema ``pa.table`` of
    ``pa.array``'s gives, booleans too (a tempered run's draws). Planted bugs: ``store._arrow`` back
    to ``pa.array`` (pandas imported); booleans packed big-endian (other values)."""
    import subprocess
    import sys

    code = ("import sys; sys.path.insert(0, 'tests'); import pyarrow as pa, numpy as np\n"
            "from synthetic import synthetic_trial\n"
            "from mcmc_coord.store import arrow_table\n"
            "from test_run_overhead import _run_keeping\n"
            f"columns = _run_keeping(synthetic_trial(), {str(tmp_path)!r})\n"
            "assert columns is not None and 'pandas' not in sys.modules, 'pandas imported'\n"
            "x = {'i': np.arange(3, dtype=np.int16), 'f': np.ones(3, np.float32), 'd': np.arange(3.0)[::-1].copy(),\n"
            "     'b': np.array([True, False, True] * 7 + [False, True])}\n"
            "x = {k: np.resize(v, 23) for k, v in x.items()}\n"
            "t = arrow_table(x)\n"
            "assert 'pandas' not in sys.modules, 'pandas imported by a boolean column'\n"
            "assert t.equals(pa.table({k: pa.array(v) for k, v in x.items()})) and t.schema == pa.table(x).schema\n")
    from conftest import ROOT

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**__import__("os").environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'tests'}"})
    assert proc.returncode == 0, proc.stderr[-3000:]
