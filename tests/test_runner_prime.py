"""A process derives the solver's per-trial structures once (``runner.prime_solver``), even when
two worker threads start their first chunks at once, and the chunks keep their bits."""
import importlib
import threading
import time

import numpy as np

from mcmc_coord import runner
from mcmc_coord.conditions import SolverConditions
from mcmc_coord.store import read_chunk_file

from synthetic import synthetic_trial

compiled = importlib.import_module("mcmc_coord.solve.compiled")


def _specs(tmp_path, trial, n=2, size=20):
    weights = 10.0 ** np.random.default_rng(8).uniform(-1, 1, (n * size, trial.n_muscles))
    return runner.chunk_specs(tmp_path, weights, "unconstrained", size, SolverConditions())


def test_two_threads_first_chunks_derive_the_plan_once(tmp_path, monkeypatch):
    """Two threads start a fresh trial's first chunks together: the compiled window's plan is
    derived once (each derivation made slow here, so an unguarded pair overlaps). Planted bugs
    caught: ``prime_solver`` without its lock, or not called (two derivations)."""
    monkeypatch.delenv("MCMC_COORD_KERNEL", raising=False)
    trial = synthetic_trial(seed=20261218)  # moment arms no other test's solves cached
    derive = compiled.WindowPlan._derive.__func__
    calls = []

    def slow(cls, *args):
        calls.append(threading.current_thread().name)
        time.sleep(0.3)
        return derive(cls, *args)

    monkeypatch.setattr(compiled.WindowPlan, "_derive", classmethod(slow))
    specs = _specs(tmp_path, trial)
    start = threading.Barrier(2)
    records = {}

    def work(spec):
        start.wait()
        records[spec.index] = runner.compute_chunk(spec, trial)

    threads = [threading.Thread(target=work, args=(s,)) for s in specs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(records) == [0, 1] and len(calls) == 1, calls


def test_a_primed_chunk_holds_the_bits_of_an_unprimed_one(tmp_path, monkeypatch):
    """The same chunk written after priming and without it (in a fresh copy of the trial): the
    same file bytes. Planted bug caught: the priming solve written into the chunk's weights
    (``spec.weights[:2] *= ...``: a different problem)."""
    trial = synthetic_trial(seed=20261219)
    spec = _specs(tmp_path / "a", trial, n=1)[0]
    primed = runner.compute_chunk(spec, trial)
    monkeypatch.setattr(runner, "prime_solver", lambda spec, trial: None)
    fresh = synthetic_trial(seed=20261219)
    unprimed = runner.compute_chunk(_specs(tmp_path / "b", fresh, n=1)[0], fresh)
    assert primed["results"]["sha256"] == unprimed["results"]["sha256"]
    assert primed["weights"]["sha256"] == unprimed["weights"]["sha256"]
    assert read_chunk_file(tmp_path / "a", primed, "results").num_rows == 20 * trial.n_frames
