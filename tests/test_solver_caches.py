"""What the solver keeps between calls to cut its fixed cost per call (issue 24): the trial's
coordinate blocks and the compiled kernel's per-matrix structure. Both are keyed by the values
they are derived from, so a changed moment arm (even in place, in the same array) is derived
afresh, and a repeated solve gives the same bits as the first. And the result table, now built
from one Arrow array per group of columns, holds each column's own values."""
import dataclasses

import numpy as np
import pytest

from mcmc_coord.solve import SOProblem, solve
from mcmc_coord.solve.structure import coordinate_blocks, idle_muscles, trial_blocks
from synthetic import synthetic_trial


def same_blocks(got, expected):
    return len(got) == len(expected) and all(
        np.array_equal(g.coordinates, e.coordinates) and np.array_equal(g.muscles, e.muscles)
        for g, e in zip(got, expected))


def test_trial_blocks_follow_the_moment_arms_even_when_changed_in_place():
    """Planted bug caught: the array seen last found by its identity alone (no bitwise check of
    its values), so a change in place keeps the old blocks."""
    arms = np.array(synthetic_trial().moment_arms)
    blocks, idle = trial_blocks(arms)
    assert same_blocks(blocks, coordinate_blocks(arms)) and np.array_equal(idle, idle_muscles(arms))
    assert len(blocks) > 1
    # a muscle of the first block now also crosses a coordinate of another: the blocks join
    muscled = next(b for b in blocks if b.muscles.size)
    m = int(muscled.muscles[0])
    c = int(next(b for b in blocks if b is not muscled).coordinates[0])
    arms[:, m, c] = 0.01
    joined, _ = trial_blocks(arms)
    assert same_blocks(joined, coordinate_blocks(arms)) and len(joined) < len(blocks)
    arms[:, m, c] = 0.0  # and back
    assert same_blocks(trial_blocks(arms)[0], blocks)


def test_kernel_structure_follows_the_matrix_values():
    compiled = pytest.importorskip("mcmc_coord.solve.compiled")
    rng = np.random.default_rng(3)
    MA = np.where(rng.uniform(size=(12, 5)) < 0.4, rng.normal(0, 0.05, (12, 5)), 0.0)
    first = compiled.Structure.of(MA)
    assert compiled.Structure.of(MA.copy()) is first  # the same values: the cached structure
    MA[np.nonzero(MA)[0][0], np.nonzero(MA)[1][0]] *= 2.0  # same pattern, another value, in place
    second = compiled.Structure.of(MA)
    fresh = compiled.Structure._derive(MA)
    np.testing.assert_array_equal(second.vals, fresh.vals)
    np.testing.assert_array_equal(second.products, fresh.products)
    assert not np.array_equal(second.vals, first.vals)


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
def test_repeated_solves_give_the_first_solves_bits(monkeypatch, kernel):
    """A solve after the caches are filled equals one with empty caches, bit for bit, and a trial
    with other moment arms (a new array of the same shape, or the same array changed in place)
    gets its own blocks, structures and compiled window plan. Planted bug: the window plan cached
    by the trial's identity (``id(trial)``) instead of its blocks'."""
    if kernel == "numba":
        compiled = pytest.importorskip("mcmc_coord.solve.compiled")
    monkeypatch.setenv("MCMC_COORD_KERNEL", kernel)
    from mcmc_coord.solve import structure

    trial = synthetic_trial(frames=4)
    weights = 10.0 ** np.random.default_rng(0).integers(0, 3, (7, trial.n_muscles))

    def fresh_solve(t):
        structure._TRIAL_BLOCKS.clear()
        structure._LAST_ARMS.clear()
        if kernel == "numba":
            compiled._STRUCTURES.clear()
            compiled._PLANS.clear()
        return solve(t, SOProblem(weights))

    first = fresh_solve(trial)
    again = solve(trial, SOProblem(weights))
    for name in ("activations", "forces", "reserves", "moment_residual", "dual_residual", "iterations"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    other = dataclasses.replace(trial, moment_arms=1.1 * trial.moment_arms)
    cached, uncached = solve(other, SOProblem(weights)), fresh_solve(other)
    np.testing.assert_array_equal(cached.activations, uncached.activations)
    assert not np.array_equal(cached.activations, first.activations)
    # the same array changed in place (another value, the same zeros): a new window plan too
    arms = other.moment_arms
    arms[:, 0] *= 1.5
    cached, uncached = solve(other, SOProblem(weights)), fresh_solve(other)
    np.testing.assert_array_equal(cached.activations, uncached.activations)
    arms[:, 0] /= 1.5


def test_result_table_columns_are_the_solution_values():
    """Every column of a chunk's table is its (sample, frame) values in sample-major order, as
    float32: muscles, reserves, joint force components and resultants (the table builds them as
    slices of one Arrow array per group; a slip of one in the offsets shifts a column)."""
    from mcmc_coord.contact import joint_loads
    from mcmc_coord.store import result_table

    trial = synthetic_trial(frames=4)
    weights = 10.0 ** np.random.default_rng(1).integers(0, 3, (5, trial.n_muscles))
    sol = solve(trial, SOProblem(weights))
    loads = joint_loads(trial, sol.actuator_forces())
    table = result_table(trial, "x", np.arange(5), sol, loads)
    column = lambda name: table.column(name).to_numpy()  # noqa: E731
    f32 = lambda x: np.asarray(x, dtype=np.float32).reshape(-1)  # noqa: E731
    for m, name in enumerate(trial.muscles):
        np.testing.assert_array_equal(column(f"act_{name}"), f32(sol.activations[:, :, m]))
        np.testing.assert_array_equal(column(f"force_{name}"), f32(sol.forces[:, :, m]))
    for c, name in enumerate(trial.coordinates):
        np.testing.assert_array_equal(column(f"reserve_{name}"), f32(sol.reserve_actuation[:, :, c]))
    for j, name in enumerate(loads.joints):
        for k, axis in enumerate("xyz"):
            np.testing.assert_array_equal(column(f"jcf_{name}_{axis}"), f32(loads.forces[:, :, j, k]))
        np.testing.assert_array_equal(column(f"jcf_{name}_res"), f32(loads.resultant[:, :, j]))


def test_a_pickled_result_table_carries_only_its_own_values():
    """A tempered run's tasks send their result tables back pickled: a table must pickle to about
    its own size. Planted bug caught: columns as zero-copy slices of one array per group (each
    pickled slice carries the whole group's buffer: a block's tables grew 15-fold, the run 3x slower)."""
    import pickle

    from mcmc_coord.contact import joint_loads
    from mcmc_coord.store import result_table

    trial = synthetic_trial(frames=4)
    weights = 10.0 ** np.random.default_rng(2).integers(0, 3, (50, trial.n_muscles))
    sol = solve(trial, SOProblem(weights))
    table = result_table(trial, "x", np.arange(50), sol, joint_loads(trial, sol.actuator_forces()))
    assert len(pickle.dumps(table)) < 1.5 * table.nbytes + 100_000


def _moment_residual_by_frame(trial, forces, reserve_actuation):
    """``kkt.moment_residual`` one frame at a time: the reference its stacked product must equal."""
    out = np.empty(forces.shape[:2])
    for f in range(forces.shape[1]):
        moments = forces[:, f] @ trial.moment_arms[f] + reserve_actuation[:, f]
        out[:, f] = np.abs(moments - trial.id_moments[f]).max(axis=1)
    return out


@pytest.mark.parametrize("samples", [1, 3, 10, 64])
def test_stacked_moment_residual_has_the_per_frame_bits(samples):
    """``kkt.moment_residual`` (one stacked product over the frames) equals the frame-by-frame
    loop bit for bit, for single and several samples and for forces that are views of a larger
    array (strided rows, as a solution's slices are). Planted bug: the reserves' actuation added
    after the inverse-dynamics moments are subtracted in another order ((F + r) - M vs F - (M - r)),
    which changes the last bits."""
    from mcmc_coord.solve.kkt import moment_residual

    trial = synthetic_trial(frames=6)
    rng = np.random.default_rng(samples)
    S, F, M, C = samples, trial.n_frames, trial.n_muscles, len(trial.coordinates)
    forces = rng.uniform(0, 800, (S, F, 2 * M))[:, :, ::2]
    actuation = rng.normal(0, 5, (S, F, C))
    got, expected = moment_residual(trial, forces, actuation), _moment_residual_by_frame(trial, forces, actuation)
    assert got.shape == (S, F) and got.flags.c_contiguous
    assert got.tobytes() == expected.tobytes()


def test_two_threads_first_solves_derive_the_window_plan_once(monkeypatch):
    """A block task's pieces start on two threads at once: the compiled window's plan (0.2 s of
    Python for a 41-frame window) is derived by one of them, the other waits for it, and both
    solve with it. Planted bug: the plan cache without its lock (both threads derive it)."""
    import threading
    import time

    compiled = pytest.importorskip("mcmc_coord.solve.compiled")
    monkeypatch.setenv("MCMC_COORD_KERNEL", "numba")
    from mcmc_coord.solve import structure

    trial = synthetic_trial(frames=4)
    weights = 10.0 ** np.random.default_rng(4).integers(0, 3, (3, trial.n_muscles))
    structure.trial_blocks(trial.moment_arms)  # the blocks (not what is tested) first
    compiled._PLANS.clear()
    derive, calls = compiled.WindowPlan._derive, []

    def slow_derive(*parts):
        calls.append(1)
        time.sleep(0.3)  # both threads are inside ``of`` by then
        return derive(*parts)

    monkeypatch.setattr(compiled.WindowPlan, "_derive", staticmethod(slow_derive))
    out = [None, None]
    threads = [threading.Thread(target=lambda i=i: out.__setitem__(i, solve(trial, SOProblem(weights))))
               for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1
    np.testing.assert_array_equal(out[0].activations, out[1].activations)
