"""How a prepared trial becomes per-frame QP data: coordinate blocks and muscle capacities."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..trial import PreparedTrial
from . import kernels
from .kernels import default_kernel


@dataclass(frozen=True)
class Block:
    """Coordinates coupled through shared muscles (in practice: one leg), or one reserve-only
    coordinate (pelvis, lumbar, a replaced contralateral leg)."""

    coordinates: np.ndarray  # indices into trial.coordinates
    muscles: np.ndarray  # indices into trial.muscles


def coordinate_blocks(moment_arms: np.ndarray) -> list[Block]:
    """Connected components of the muscle-coordinate graph over all frames."""
    crossing = np.any(moment_arms != 0.0, axis=0)  # (M, C)
    M, C = crossing.shape
    parent = list(range(C))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for m in range(M):
        cs = np.nonzero(crossing[m])[0]
        for c in cs[1:]:
            parent[find(c)] = find(cs[0])
    groups: dict[int, list[int]] = {}
    for c in range(C):
        groups.setdefault(find(c), []).append(c)
    blocks = []
    for cs in groups.values():
        cs = np.array(sorted(cs))
        muscles = np.nonzero(crossing[:, cs].any(axis=1))[0]
        blocks.append(Block(cs, muscles))
    return sorted(blocks, key=lambda b: int(b.coordinates[0]))


def trial_blocks(moment_arms: np.ndarray) -> tuple[tuple[Block, ...], np.ndarray]:
    """``(coordinate_blocks, idle_muscles)`` of a trial's moment arms (F, M, C), derived once per
    process for each distinct array (keyed by its shape and bytes, so a changed arm is a new
    entry; hashing them costs a tenth of a millisecond): every solve of a trial window needs
    them, and deriving them costs a few milliseconds of Python, a tenth of a 10-sample solve.
    Treat the result as read-only.

    The array seen last (a run solves one trial's arms over and over) is found first by its
    identity and a bitwise comparison with a copy of its values (a changed value, even in place,
    fails it), a sixth of the cost of hashing its bytes (27 against 177 us for the Uhlrich
    window's 41 x 80 x 21)."""
    arms = np.asarray(moment_arms)
    last = _LAST_ARMS.get(id(arms))
    if last is not None and last[0] is arms and _same_bits(last[1], arms):
        return last[2]
    key = (arms.shape, arms.dtype.str, arms.tobytes())
    found = _TRIAL_BLOCKS.get(key)
    if found is None:
        if len(_TRIAL_BLOCKS) >= 16:  # a worker solves one or a few trials
            _TRIAL_BLOCKS.clear()
        found = _TRIAL_BLOCKS[key] = (tuple(coordinate_blocks(arms)), idle_muscles(arms))
    if arms.flags.c_contiguous:
        if len(_LAST_ARMS) >= 4:
            _LAST_ARMS.clear()
        _LAST_ARMS[id(arms)] = (arms, arms.copy(), found)  # the array held: its id stays its own
    return found


def _same_bits(held: np.ndarray, arms: np.ndarray) -> bool:
    """The same shape, type and bytes (NaNs and signed zeros included), compared without hashing."""
    return (held.shape == arms.shape and held.dtype == arms.dtype and arms.flags.c_contiguous
            and np.array_equal(held.view(np.uint8), arms.view(np.uint8)))


_TRIAL_BLOCKS: dict[tuple, tuple[tuple[Block, ...], np.ndarray]] = {}
#: id(arms) -> (arms, a copy of their values, their ``trial_blocks``): the arrays seen last
_LAST_ARMS: dict[int, tuple] = {}


def merged_blocks(blocks: list[Block], coupled: np.ndarray) -> list[Block]:
    """``blocks`` with every block that holds one of the ``coupled`` muscles merged into one. A
    term over muscles of several blocks (a joint's contact force) couples their activations: the
    blocks' Newton systems are then one system, and solving them one by one, each with the
    others' current activations, is not the optimum (nor does a per-block residual notice)."""
    coupled = set(np.asarray(coupled).tolist())
    joined = [b for b in blocks if coupled & set(b.muscles.tolist())]
    if len(joined) < 2:
        return blocks
    merged = Block(np.sort(np.concatenate([b.coordinates for b in joined])),
                   np.sort(np.concatenate([b.muscles for b in joined])))
    rest = [b for b in blocks if all(b is not j for j in joined)]
    return sorted([*rest, merged], key=lambda b: int(b.coordinates[0]))


def idle_muscles(moment_arms: np.ndarray) -> np.ndarray:
    """Muscles with no moment arm about any matched coordinate (their optimum is the lower bound)."""
    return np.nonzero(~np.any(moment_arms != 0.0, axis=(0, 2)))[0]


def interpolation_weights(grid: np.ndarray, activation: np.ndarray):
    """Grid cell and fraction of each activation (clamped to the grid: the muscle model clamps
    activation to [minimum_activation, 1] before equilibrating, and the grid spans that range)."""
    x = np.clip(activation, grid[0], grid[-1])
    hi = np.clip(np.searchsorted(grid, x, side="right"), 1, grid.size - 1)
    lo = hi - 1
    return lo, (x - grid[lo]) / (grid[hi] - grid[lo])


def interpolate_table(table: np.ndarray, cell: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """``table[g, m]`` at the cells and fractions of ``interpolation_weights`` (linear)."""
    cols = np.arange(table.shape[1])[None, :]
    return table[cell, cols] * (1.0 - frac) + table[cell + 1, cols] * frac


def frame_capacity(trial: PreparedTrial, frame: int, previous_activation: np.ndarray, variants=None,
                   kernel: str | None = None):
    """Active capacity and passive force (B, M) of every muscle at ``frame``.

    Compliant tendons: the muscle is equilibrated at the previous frame's activation (the
    reference procedure), read off the frame's equilibrium tables. Rigid tendons: the tables are
    constant in activation. ``variants`` (``variants.LengthVariants``): per-sample tables of some
    muscles with other fibre/tendon lengths. ``kernel``: ``default_kernel()`` when None (a window
    resolves it once per solve, not once per frame).
    """
    a = np.clip(previous_activation, trial.min_activation, 1.0)
    if trial.tendon == "rigid":
        shape = previous_activation.shape
        cap = np.broadcast_to(trial.active_capacity[frame, 0], shape)
        passive = np.broadcast_to(trial.passive_force[frame, 0], shape)
    elif (kernel or default_kernel()) == "numba":  # the same operations, compiled (the same bits: tests/test_kernel.py)
        cap, passive = np.empty(a.shape), np.empty(a.shape)
        kernels.compiled().interpolate_tables(trial.activation_grid, trial.active_capacity[frame],
                                              trial.passive_force[frame], np.ascontiguousarray(a), cap, passive)
    else:
        cell, frac = interpolation_weights(trial.activation_grid, a)
        cap = interpolate_table(trial.active_capacity[frame], cell, frac)
        passive = interpolate_table(trial.passive_force[frame], cell, frac)
    if variants is not None:
        cap, passive = np.array(cap), np.array(passive)
        k = variants.index
        cap[:, k] = variants.value("active_capacity", frame, trial.activation_grid, a[:, k])
        passive[:, k] = variants.value("passive_force", frame, trial.activation_grid, a[:, k])
    return cap, passive


def reported_tendon_force(trial: PreparedTrial, frame: int, activation: np.ndarray, variants=None) -> np.ndarray:
    """The tendon force OpenSim reports after equilibrating at the solved (clamped) activation."""
    a = np.clip(activation, trial.min_activation, 1.0)
    force = interpolate_table(trial.tendon_force[frame], *interpolation_weights(trial.activation_grid, a))
    if variants is not None:
        force[:, variants.index] = variants.value("tendon_force", frame, trial.activation_grid, a[:, variants.index])
    return force
