"""What the solver keeps between calls to cut its fixed cost per call (issue 24): the trial's
coordinate blocks and the compiled kernel's per-matrix structure. Both are keyed by the values
they are derived from, so a changed moment arm (even in place, in the same array) is derived
afresh, and a repeated solve gives the same bits as the first."""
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
    with other moment arms (a new array of the same shape) gets its own blocks and structures."""
    if kernel == "numba":
        compiled = pytest.importorskip("mcmc_coord.solve.compiled")
    monkeypatch.setenv("MCMC_COORD_KERNEL", kernel)
    from mcmc_coord.solve import structure

    trial = synthetic_trial(frames=4)
    weights = 10.0 ** np.random.default_rng(0).integers(0, 3, (7, trial.n_muscles))

    def fresh_solve(t):
        structure._TRIAL_BLOCKS.clear()
        if kernel == "numba":
            compiled._STRUCTURES.clear()
        return solve(t, SOProblem(weights))

    first = fresh_solve(trial)
    again = solve(trial, SOProblem(weights))
    for name in ("activations", "forces", "reserves", "moment_residual", "dual_residual", "iterations"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    other = dataclasses.replace(trial, moment_arms=1.1 * trial.moment_arms)
    cached, uncached = solve(other, SOProblem(weights)), fresh_solve(other)
    np.testing.assert_array_equal(cached.activations, uncached.activations)
    assert not np.array_equal(cached.activations, first.activations)
