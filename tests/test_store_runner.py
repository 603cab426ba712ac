"""Parquet layout, atomic chunks, manifest and resume on a synthetic trial (no OpenSim)."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from mcmc_coord.config import config_from_dict
from mcmc_coord.errors import RunError
from mcmc_coord.runner import execute
from mcmc_coord.samplers import IIDSampler, expand_weights, leg_muscles
from mcmc_coord.solve import SOProblem, solve
from mcmc_coord.store import read_results, read_weights, verify_chunk
from mcmc_coord.trial import FORMAT_VERSION, PreparedTrial

from synthetic import synthetic_trial
from mcmc_coord.workflows.run import run_settings, tempering_settings

RAW = {"name": "synthetic", "trial": {"dataset": "none", "name": "synthetic", "model": "m", "coordinates": "c",
                                      "inverse_dynamics": "i", "grf": "g", "start": 0.0, "end": 1.0, "leg": "l",
                                      "external_loads": "x.xml"},
       "run": {"chunk_size": 4}}


def weights_for(trial, n, seed=0):
    sampled = leg_muscles(trial.muscles, "l")
    return expand_weights(trial.muscles, sampled, IIDSampler(len(sampled), seed=seed).draw(n))


def run(trial, out, n=10, **kw):
    cfg = config_from_dict(RAW, "synthetic")
    return execute(run_settings(cfg), trial, weights_for(trial, n), out, condition="unconstrained", sampler_info={"name": "iid"}, **kw)


def test_schema_and_values(tmp_path):
    trial = synthetic_trial()
    manifest = run(trial, tmp_path)
    table = read_results(tmp_path)
    assert table.num_rows == 10 * trial.n_frames
    names = table.column_names
    assert names[:5] == ["trial", "condition", "sample", "frame", "time"]
    for m in trial.muscles:
        assert f"act_{m}" in names and f"force_{m}" in names
    for c in trial.coordinates:
        assert f"reserve_{c}" in names
    for j in trial.joints:
        assert all(f"jcf_{j}_{a}" in names for a in ("x", "y", "z", "res"))
    sol = solve(trial, SOProblem(weights_for(trial, 10)))
    acts = np.column_stack([table[f"act_{m}"].to_numpy() for m in trial.muscles]).reshape(10, trial.n_frames, -1)
    np.testing.assert_allclose(acts, sol.activations, atol=1e-6)
    res = table["jcf_knee_l_res"].to_numpy()
    xyz = np.column_stack([table[f"jcf_knee_l_{a}"].to_numpy() for a in "xyz"])
    np.testing.assert_allclose(res, np.linalg.norm(xyz, axis=1), rtol=1e-5)
    w = read_weights(tmp_path)
    assert w["sample"].to_numpy().tolist() == list(range(10))
    assert_chunks_cover_every_sample_once(tmp_path, manifest, 10, RAW["run"]["chunk_size"], trial.n_frames)


def assert_chunks_cover_every_sample_once(folder, manifest, n, chunk_size, frames):
    """The manifest's chunks, and the files they name, hold samples 0 .. n-1 each exactly once, in
    chunks of at most ``chunk_size``, all of them full but the last."""
    records = sorted(manifest["chunks"].values(), key=lambda r: r["first_sample"])
    assert [r["index"] for r in records] == list(range(len(records)))
    seen = []
    for r in records:
        in_results = pq.read_table(folder / r["results"]["path"], columns=["sample"])["sample"].to_numpy()
        in_weights = pq.read_table(folder / r["weights"]["path"], columns=["sample"])["sample"].to_numpy()
        expected = np.arange(r["first_sample"], r["first_sample"] + r["samples"])
        np.testing.assert_array_equal(np.unique(in_results), expected)
        np.testing.assert_array_equal(in_weights, expected)
        assert r["results"]["rows"] == r["samples"] * frames and r["weights"]["rows"] == r["samples"]
        seen.extend(expected.tolist())
    assert sorted(seen) == seen == list(range(n))  # every sample once, no gap, no overlap
    assert all(r["samples"] == chunk_size for r in records[:-1]) and 0 < records[-1]["samples"] <= chunk_size


@pytest.mark.parametrize("n, chunk_size", [(8, 4), (9, 4), (1, 4), (7, 3)])
def test_the_chunk_plan_covers_every_sample_exactly_once(tmp_path, n, chunk_size):
    """Planted bugs: the last partial chunk dropped (``range(0, n - chunk_size + 1, ...)``), chunks
    overlapping by one (``start + chunk_size + 1``)."""
    trial = synthetic_trial()
    cfg = config_from_dict({**RAW, "run": {"chunk_size": chunk_size}}, "synthetic")
    manifest = execute(run_settings(cfg), trial, weights_for(trial, n), tmp_path, condition="unconstrained",
                       sampler_info={"name": "iid"})
    assert_chunks_cover_every_sample_once(tmp_path, manifest, n, chunk_size, trial.n_frames)


def test_rerun_skips_verified_chunks_and_redoes_damaged_ones(tmp_path):
    trial = synthetic_trial()
    first = run(trial, tmp_path)
    records = sorted(first["chunks"].values(), key=lambda r: r["index"])
    calls = []

    def counting_map(task, specs):
        for spec in specs:
            calls.append(spec.index)
            yield task(spec, trial)

    run(trial, tmp_path, map_fn=counting_map)
    assert calls == []
    damaged = tmp_path / records[1]["results"]["path"]  # relative to the run folder
    with open(damaged, "r+b") as fh:  # truncate: the file no longer parses
        fh.truncate(100)
    assert not verify_chunk(damaged, records[1]["results"]["rows"], records[1]["results"]["sha256"])
    run(trial, tmp_path, map_fn=counting_map)
    assert calls == [1]
    table = read_results(tmp_path)
    assert sorted(set(table["sample"].to_numpy())) == list(range(10))
    assert table.num_rows == 10 * trial.n_frames


def test_a_different_plan_in_the_same_folder_is_refused(tmp_path):
    trial = synthetic_trial()
    run(trial, tmp_path, n=10)
    before = (tmp_path / "manifest.json").read_text()
    with pytest.raises(RunError, match="differs in: samples, weights_sha256"):
        run(trial, tmp_path, n=8)  # fewer samples: not a continuation
    cfg = config_from_dict(RAW, "synthetic")
    with pytest.raises(RunError, match="differs in: samples, weights_sha256"):  # more, of another stream
        execute(run_settings(cfg), trial, weights_for(trial, 12, seed=1), tmp_path, condition="unconstrained",
                sampler_info={"name": "iid"})
    assert (tmp_path / "manifest.json").read_text() == before


def test_a_run_grown_by_samples_equals_a_fresh_run_bit_for_bit(tmp_path):
    """``--samples 30`` on a finished 20-sample run: the same seeded stream continues, the
    partial last chunk (4 of 8 samples) is redone whole, and the folder then holds what a fresh
    30-sample run holds. Planted bugs: a partial chunk kept as verified (samples 20-23 missing);
    growth refused as a different plan; growth allowed from another seed's stream (above)."""
    trial = synthetic_trial()
    calls = []

    def counting_map(task, specs):
        for spec in specs:
            calls.append(spec.index)
            yield task(spec, trial)

    def go(out, n, **kw):
        cfg = config_from_dict({**RAW, "run": {"chunk_size": 8, "samples": n}}, "synthetic")  # as --samples sets it
        return execute(run_settings(cfg), trial, weights_for(trial, n), out, condition="unconstrained",
                       sampler_info={"name": "iid"}, **kw)

    go(tmp_path / "grown", 20)
    manifest = go(tmp_path / "grown", 30, map_fn=counting_map)
    assert calls == [2, 3]  # the old 4-sample chunk 2 again, then the new chunk 3
    assert manifest["plans"]["synthetic/unconstrained"]["samples"] == 30
    go(tmp_path / "fresh", 30)
    order = [("sample", "ascending"), ("frame", "ascending")]
    grown, fresh = read_results(tmp_path / "grown").sort_by(order), read_results(tmp_path / "fresh").sort_by(order)
    assert grown.num_rows == 30 * trial.n_frames
    assert grown.equals(fresh)
    assert read_weights(tmp_path / "grown").sort_by("sample").equals(read_weights(tmp_path / "fresh").sort_by("sample"))


def test_same_seed_same_bytes(tmp_path):
    trial = synthetic_trial()
    run(trial, tmp_path / "a")
    run(trial, tmp_path / "b")
    for fa in sorted((tmp_path / "a").rglob("*.parquet")):
        fb = tmp_path / "b" / fa.relative_to(tmp_path / "a")
        assert pq.read_table(fa).equals(pq.read_table(fb))


def test_prepared_trial_roundtrip_without_pickle(tmp_path):
    trial = synthetic_trial()
    trial.save(tmp_path / "t")
    back = PreparedTrial.load(tmp_path / "t")
    np.testing.assert_array_equal(back.reaction_map, trial.reaction_map)
    assert back.muscles == trial.muscles
    info = json.loads((tmp_path / "t" / "trial.json").read_text())
    assert info["format_version"] == FORMAT_VERSION
    with np.load(tmp_path / "t" / "arrays.npz", allow_pickle=False) as npz:
        assert all(npz[k].dtype != object for k in npz.files)


def test_rigid_and_compliant_synthetic_trials_solve(tmp_path):
    for tendon in ("rigid", "compliant"):
        trial = synthetic_trial(tendon=tendon)
        sol = solve(trial, SOProblem(weights_for(trial, 5)))
        assert sol.is_optimal()


def test_a_second_condition_with_other_weights_is_refused_and_the_first_stays_readable(tmp_path):
    """A trial's conditions share one weights file per chunk index and are paired sample by
    sample. A second condition of another seed, or of more samples (its chunk 2 has 4 rows where
    the first's has 2), is refused before anything is written; the first still reads back
    verified. The same weights, or a prefix of them in whole chunks, are accepted. Planted bug:
    no check (the second run overwrites the weights chunks; the first's hash check then fails)."""
    from mcmc_coord.store import check_run

    trial = synthetic_trial()
    cfg = config_from_dict(RAW, "synthetic")
    run(trial, tmp_path, n=10)
    files = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for weights in (weights_for(trial, 10, seed=1), weights_for(trial, 12)):
        with pytest.raises(RunError, match="under condition unconstrained with other weight vectors") as err:
            execute(run_settings(cfg), trial, weights, tmp_path, condition="emg_constrained", sampler_info={"name": "iid"})
        assert "\n" not in str(err.value)
        assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == files  # nothing written
    check_run(tmp_path)
    first = read_weights(tmp_path)
    execute(run_settings(cfg), trial, weights_for(trial, 8), tmp_path, condition="emg_constrained", sampler_info={"name": "iid"})
    execute(run_settings(cfg), trial, weights_for(trial, 10), tmp_path, condition="emg_constrained", sampler_info={"name": "iid"})
    check_run(tmp_path)
    assert read_weights(tmp_path).equals(first)
    assert read_results(tmp_path, columns=["sample"], condition="emg_constrained").num_rows == 10 * trial.n_frames


def test_a_replica_exchange_run_beside_another_condition_is_refused(tmp_path):
    """A tempered chain follows its condition's solutions, so its weight vectors (and its
    per-trial sampler files) cannot be the ones another condition of the trial holds: refused
    before anything is written. Planted bug: no check in ``edge_run.open_plan``."""
    from mcmc_coord.conditions import SolverConditions
    from mcmc_coord.edge_run import open_plan

    trial = synthetic_trial()
    cfg = config_from_dict(RAW, "synthetic")
    execute(run_settings(cfg), trial, weights_for(trial, 10), tmp_path, condition="emg_constrained", sampler_info={"name": "iid"})
    before = (tmp_path / "manifest.json").read_bytes()
    tempered = config_from_dict({**RAW, "run": {"chunk_size": 4, "sampler": "tempering",
                                                "target": "knee_impulse_high"}}, "synthetic")
    with pytest.raises(RunError, match="holds synthetic under condition emg_constrained"):
        open_plan(*tempering_settings(tempered), trial, tmp_path, {"name": "tempering"}, SolverConditions())
    assert (tmp_path / "manifest.json").read_bytes() == before
