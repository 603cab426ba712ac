"""Muscles whose optimal fibre and tendon slack lengths differ per sample (calibration candidates).

Those lengths move each muscle's equilibrium non-linearly, so there is no exact shortcut like the
one for strength. OpenSim tabulates the muscles once on a grid of factors on both lengths
(``opensim_io.lengths``; a muscle's equilibrium depends on its own parameters only, so one OpenSim
pass per grid point serves every muscle), and a sample's tables are read off that grid by
tensor-product cubic (Catmull-Rom) interpolation in the two factors and linear interpolation in
activation, as for the prepared tables. Calibration searches on this surrogate; the calibrated
lengths are then tabulated by OpenSim exactly (``opensim_io.lengths.with_lengths``).

Pure numpy: arrays in, arrays out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SolveError
from .structure import interpolation_weights

TABLES = ("active_capacity", "passive_force", "tendon_force")


@dataclass(frozen=True)
class LengthTables:
    """Equilibrium tables of ``muscles`` over factors on their optimal fibre length (axis 0) and
    tendon slack length (axis 1): each (nL, nT, F, G, k), on the trial's frames and activation grid."""

    muscles: tuple[str, ...]
    fibre_factors: np.ndarray
    tendon_factors: np.ndarray
    active_capacity: np.ndarray
    passive_force: np.ndarray
    tendon_force: np.ndarray

    def __post_init__(self):
        for name, axis in (("fibre_factors", self.fibre_factors), ("tendon_factors", self.tendon_factors)):
            steps = np.diff(axis)
            if axis.size < 3 or np.any(steps <= 0) or np.ptp(steps) > 1e-9 * abs(steps.mean()):
                raise SolveError(f"{name} must be an increasing, evenly spaced grid of at least 3 factors")
        shape = (self.fibre_factors.size, self.tendon_factors.size)
        for name in TABLES:
            table = getattr(self, name)
            if table.shape[:2] != shape or table.shape[-1] != len(self.muscles):
                raise SolveError(f"{name} has shape {table.shape}; expected {shape} + (F, G, {len(self.muscles)})")

    def variants(self, muscle_names, fibre: np.ndarray, tendon: np.ndarray) -> LengthVariants:
        """Per-sample variants for (S, k) factors (clipped to the grid) on the trial ``muscle_names``."""
        fibre, tendon = np.atleast_2d(fibre), np.atleast_2d(tendon)
        k = len(self.muscles)
        if fibre.shape[1] != k or tendon.shape != fibre.shape:
            raise SolveError(f"length factors must be (S, {k}) arrays")
        index = np.array([list(muscle_names).index(m) for m in self.muscles])
        return LengthVariants(self, index, cubic_weights(self.fibre_factors, fibre),
                              cubic_weights(self.tendon_factors, tendon))


@dataclass(frozen=True)
class LengthVariants:
    """What the solver needs: the muscles' trial indices and dense interpolation weights (S, k, n)."""

    tables: LengthTables
    index: np.ndarray
    w_fibre: np.ndarray
    w_tendon: np.ndarray

    @property
    def n_samples(self) -> int:
        return self.w_fibre.shape[0]

    def value(self, name: str, frame: int, grid: np.ndarray, activation: np.ndarray) -> np.ndarray:
        """(S, k) table ``name`` at ``frame`` and each sample's activation of the k muscles."""
        table = getattr(self.tables, name)[:, :, frame]  # (nL, nT, G, k)
        cell, frac = interpolation_weights(grid, activation)
        cols = np.arange(self.index.size)[None, :]
        at = table[:, :, cell, cols] * (1.0 - frac) + table[:, :, cell + 1, cols] * frac  # (nL, nT, S, k)
        return np.einsum("skl,skt,ltsk->sk", self.w_fibre, self.w_tendon, at)


def cubic_weights(nodes: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Dense Catmull-Rom weights (S, k, n) of points ``x`` (S, k) on evenly spaced ``nodes``; the
    ghost nodes beyond the ends are linear extrapolations, so linear functions are reproduced."""
    n = nodes.size
    pos = (np.clip(x, nodes[0], nodes[-1]) - nodes[0]) / (nodes[1] - nodes[0])
    i = np.clip(np.floor(pos).astype(int), 0, n - 2)
    t = pos - i
    t2, t3 = t * t, t * t * t
    kernel = [(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2, (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2]
    w = np.zeros(x.shape + (n,))
    s, k = np.indices(x.shape)
    for offset, wk in zip((-1, 0, 1, 2), kernel):
        node = i + offset
        low, high = node < 0, node > n - 1
        inside = ~(low | high)
        w[s[inside], k[inside], node[inside]] += wk[inside]
        for mask, end, next_in in ((low, 0, 1), (high, n - 1, n - 2)):
            w[s[mask], k[mask], end] += 2.0 * wk[mask]
            w[s[mask], k[mask], next_in] -= wk[mask]
    return w
