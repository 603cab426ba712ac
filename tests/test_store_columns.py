"""A chunk's tables built with fewer copies (issue 24): one blocked, casting transpose per group
of columns, no re-copies of columns already contiguous, the forces' magnitudes without
``np.linalg.norm``'s machinery. The tables are the ones the previous builder made, to the bit,
with the same schema (names, order, types): ``_previous_result_table`` below is main d11f012's
``store.result_columns`` + ``arrow_table`` with ``pa.array`` for the Arrow step."""
import numpy as np
import pyarrow as pa

from mcmc_coord import store
from mcmc_coord.contact import JointLoads, joint_loads
from mcmc_coord.feasibility import leg_reserve_max
from mcmc_coord.solve import SOProblem, solve
from mcmc_coord.store import result_table, weights_table

from synthetic import synthetic_trial


def _previous_result_table(trial, samples, sol, loads, report="consistent"):
    """main d11f012's builder (strided views made contiguous, ``np.linalg.norm`` resultants)."""
    S, F = sol.activations.shape[:2]
    acts, forces = sol.reported(report)
    flat = lambda x: np.ascontiguousarray(x.reshape(S * F, *x.shape[2:]), dtype=np.float32)  # noqa: E731
    cols = {"sample": np.repeat(samples.astype(np.int32), F), "frame": np.tile(np.arange(F, dtype=np.int16), S),
            "time": np.tile(trial.time, S)}
    for m, name in enumerate(trial.muscles):
        cols[f"act_{name}"] = flat(acts)[:, m]
    for m, name in enumerate(trial.muscles):
        cols[f"force_{name}"] = flat(forces)[:, m]
    for c, name in enumerate(trial.coordinates):
        cols[f"reserve_{name}"] = flat(sol.reserve_actuation)[:, c]
    resultant = np.linalg.norm(loads.forces, axis=-1)
    for j, name in enumerate(loads.joints):
        for k, axis in enumerate("xyz"):
            cols[f"jcf_{name}_{axis}"] = flat(loads.forces)[:, j, k]
        cols[f"jcf_{name}_res"] = flat(resultant)[:, j]
    for name, (medial, lateral) in loads.compartments().items():
        cols[f"jcf_{name}_medial"] = flat(medial)
        cols[f"jcf_{name}_lateral"] = flat(lateral)
    nm, pct, _ = leg_reserve_max(sol.reserve_actuation, trial.id_moments, trial.coordinates, trial.leg)
    cols["leg_reserve_max_nm"] = np.repeat(nm.astype(np.float32), F)
    cols["leg_reserve_max_pct"] = np.repeat(pct.astype(np.float32), F)
    cols["so_moment_residual"] = flat(sol.moment_residual)
    cols["so_iterations"] = sol.iterations.reshape(-1).astype(np.int16)
    return pa.table({k: pa.array(v) for k, v in cols.items()})


def test_the_tables_are_the_previous_builders_to_the_bit():
    """Results and weights of 700 samples x 6 frames (4200 rows: two blocks of the transposing
    copy and a partial third one), in both report modes. Planted bugs caught: the trailing axes
    transposed in reverse (joint forces written x-major, not joint-major), a block's end
    off by one (its last row left unset)."""
    trial = synthetic_trial()
    weights = 10.0 ** np.random.default_rng(4).uniform(-1, 1, (700, trial.n_muscles))
    samples = np.arange(1000, 1700)
    for report in ("consistent", "reference"):
        sol = solve(trial, SOProblem(weights, report=report))
        loads = joint_loads(trial, sol.actuator_forces(report))
        assert not loads.forces.flags.c_contiguous  # a view of the reactions' force half, as in a run
        got = result_table(trial, "x", samples, sol, loads, report)
        expected = _previous_result_table(trial, samples, sol, loads, report)
        assert got.schema == expected.schema and got.equals(expected), report
        for name in got.column_names:
            assert got[name].to_numpy().tobytes() == expected[name].to_numpy().tobytes(), name
    w = weights_table(trial, samples, weights)
    assert w.equals(pa.table({"sample": pa.array(samples.astype(np.int32)),
                              **{f"w_{n}": pa.array(weights[:, m]) for m, n in enumerate(trial.muscles)}}))


def test_the_resultant_is_numpys_norm_to_the_bit():
    """``JointLoads.resultant`` sums the squares in ``np.linalg.norm``'s order. Planted bug:
    x^2 + (y^2 + z^2) (differs in the last bit for about one force in eight)."""
    rng = np.random.default_rng(5)
    full = rng.normal(size=(300, 7, 4, 6)) * 10.0 ** rng.integers(-3, 4, size=(300, 7, 4, 6))
    loads = JointLoads(("a", "b", "c", "d"), full[..., 3:], full[..., :3], 700.0)
    assert loads.resultant.tobytes() == np.linalg.norm(full[..., 3:], axis=-1).tobytes()


def test_arrow_table_shares_contiguous_columns_and_copies_strided_ones():
    """``arrow_table`` hands a contiguous column's buffer to Arrow as it is and makes a strided one
    contiguous first (its values, not the parent's memory). Planted bug: the contiguity check
    dropped (a strided column's Arrow array reads its parent's neighbouring values)."""
    block = np.arange(9.0).reshape(3, 3)
    table = store.arrow_table({"row": block[1], "column": block[:, 1]})
    assert table["row"].to_numpy().tolist() == [3.0, 4.0, 5.0]
    assert table["column"].to_numpy().tolist() == [1.0, 4.0, 7.0]
    assert table["row"].chunk(0).buffers()[1].address == block[1].ctypes.data  # shared, not copied
