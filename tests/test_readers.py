"""A run folder opens in the readers users already have: pandas, polars, duckdb, pyarrow.dataset.

Planted bug this catches: a ``trial`` or ``condition`` column written inside the chunk files
(pandas and pyarrow.dataset then fail with ``Unable to merge``), or partition values that do not
survive a reader (a trial name with ``+``, as simulated-effect trials have).
"""
import dataclasses

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from mcmc_coord.config import config_from_dict
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.store import read_results

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import run_settings

TRIALS = ("walk1", "walk1+strength-knee_0.7")
CONDITIONS = ("unconstrained", "emg_constrained")
SAMPLES = 7


def _run(trial, out, condition):
    raw = {"name": "readers", "trial": {"dataset": "none", "name": trial.name, "model": "m", "coordinates": "c",
                                        "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                        "external_loads": "x.xml"},
           "run": {"chunk_size": 3}}
    sampled = leg_muscles(trial.muscles, "l")
    weights = expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=1).draw(SAMPLES))
    execute(run_settings(config_from_dict(raw, "readers")), trial, weights, out, condition=condition, sampler_info={"name": "iid"})


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    base = synthetic_trial()
    for name in TRIALS:
        for condition in CONDITIONS:
            _run(dataclasses.replace(base, name=name), out, condition)
    return out


def _check(frame_rows, trial_col, condition_col, act, expected):
    """Every (trial, condition) has all its rows, with the values read_results gives."""
    assert len(frame_rows) == len(TRIALS) * len(CONDITIONS) * SAMPLES * expected["frames"]
    assert sorted(set(trial_col)) == sorted(TRIALS)
    assert sorted(set(condition_col)) == sorted(CONDITIONS)
    np.testing.assert_array_equal(np.sort(np.asarray(act, dtype=np.float32)), expected["act"])


@pytest.fixture(scope="module")
def expected(run_folder):
    table = read_results(run_folder)
    trial = synthetic_trial()
    return {"frames": trial.n_frames, "muscle": f"act_{trial.muscles[0]}",
            "act": np.sort(table[f"act_{trial.muscles[0]}"].to_numpy())}


def test_files_hold_no_partition_columns(run_folder):
    for f in (run_folder / "results").rglob("*.parquet"):
        names = pq.read_schema(f).names
        assert "trial" not in names and "condition" not in names


def test_read_results_adds_partitions(run_folder):
    table = read_results(run_folder, columns=["trial", "condition", "sample"], trial=TRIALS[1],
                         condition=CONDITIONS[1])
    assert table.column_names == ["trial", "condition", "sample"]
    assert set(table["trial"].to_pylist()) == {TRIALS[1]}
    assert set(table["condition"].to_pylist()) == {CONDITIONS[1]}


def test_pandas(run_folder, expected):
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(run_folder / "results")
    _check(df, df["trial"].astype(str), df["condition"].astype(str), df[expected["muscle"]], expected)


def test_polars(run_folder, expected):
    pl = pytest.importorskip("polars")
    df = pl.read_parquet(str(run_folder / "results" / "**" / "*.parquet"), hive_partitioning=True)
    _check(df, df["trial"].to_list(), df["condition"].to_list(), df[expected["muscle"]].to_numpy(), expected)


def test_duckdb(run_folder, expected):
    duckdb = pytest.importorskip("duckdb")
    rel = duckdb.sql(f"select trial, condition, \"{expected['muscle']}\" as a from "
                     f"read_parquet('{run_folder / 'results'}/**/*.parquet', hive_partitioning = true)")
    rows = rel.fetchall()
    _check(rows, [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], expected)


def test_pyarrow_dataset(run_folder, expected):
    table = ds.dataset(run_folder / "results", format="parquet", partitioning="hive").to_table()
    _check(range(table.num_rows), table["trial"].to_pylist(), table["condition"].to_pylist(),
           table[expected["muscle"]].to_numpy(), expected)


def test_every_reader_reads_every_value_and_filters_on_the_keys(tmp_path):
    """A chunk written as a run writes one (``store.write_atomic``: zstd at the fast level for a
    table of this size, statistics on the keys only) reads back in pandas, polars, duckdb and
    pyarrow with every column's values, and their filters on the key columns pick the right
    rows. Planted bugs caught: statistics off for every column (``write_statistics=False``), or
    left on for the float measurements; the fast level for every table, or for none."""
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb")
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.solve import SOProblem, solve
    from mcmc_coord.store import (COMPRESSION, COMPRESSION_LEVEL, FLOAT_STATISTICS, compression_level, result_table,
                                  weights_table, write_atomic)

    trial = synthetic_trial()
    weights = 10.0 ** np.random.default_rng(6).uniform(-1, 1, (3000, trial.n_muscles))
    sol = solve(trial, SOProblem(weights))
    expected = result_table(trial, "x", np.arange(3000), sol, joint_loads(trial, sol.actuator_forces()))
    assert compression_level(expected) == COMPRESSION_LEVEL  # a chunk's results: the fast level
    assert compression_level(weights_table(trial, np.arange(3000), weights)) is None  # its weights: the default
    path = tmp_path / "chunk-00000.parquet"
    write_atomic(expected, path)
    meta = pq.read_metadata(path).row_group(0)
    for c in range(meta.num_columns):
        column = meta.column(c)
        assert column.compression == COMPRESSION.upper()
        floating = column.physical_type in ("FLOAT", "DOUBLE") and column.path_in_schema not in FLOAT_STATISTICS
        assert column.is_stats_set != floating, column.path_in_schema
    names = expected.column_names
    frames = {"pyarrow": pq.read_table(path).to_pandas(), "pandas": pd.read_parquet(path),
              "polars": pl.read_parquet(path).to_pandas(),
              "duckdb": duckdb.sql(f"select * from read_parquet('{path}', hive_partitioning = false)").df()}
    for reader, frame in frames.items():
        assert list(frame.columns) == names, reader
        for name in names:
            got, want = frame[name].to_numpy(), expected[name].to_numpy()
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), (reader, name)
    sample = 2417
    rows = expected.to_pandas().query("sample == @sample and frame >= 2")
    picked = duckdb.sql(f"select frame, time from read_parquet('{path}', hive_partitioning = false) "
                        f"where sample = {sample} and frame >= 2 order by frame").fetchall()
    assert [r[0] for r in picked] == rows["frame"].tolist() and [r[1] for r in picked] == rows["time"].tolist()
    filtered = pq.read_table(path, filters=[("sample", "==", sample), ("time", ">=", float(rows["time"].iloc[0]))])
    assert filtered.num_rows == len(rows) > 0
    assert pl.scan_parquet(path).filter(pl.col("sample") == sample).collect().height == trial.n_frames
