"""Measured EMG: reading, channel-to-muscle mapping, timing, activation dynamics, constraints.

Everything but ``read_emg`` is a pure function of arrays. The processing order is:
normalised EMG (channels) -> optional scale per channel -> optional activation dynamics of
seed 000 (eq. 1, second-order recursive filter with electromechanical delay; eq. 2, non-linear
shape factor), applied at the EMG file's own sampling rate -> synchronised to the analysed frames
(linear interpolation, as the reference implementation) -> negative values clipped -> mapped to
muscles (one channel may drive several muscles).

EMG-constrained static optimisation (the reference implementation's ``useEmgConstraints``)
keeps each mapped muscle's activation within ``tolerance`` of its EMG:
``|a - max(emg, 0)| <= 0.02``. These are bounds on single activations, so the batched fast path
solves them directly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, DataFileError
from .formats import Table, read_table


@dataclass(frozen=True)
class ActivationDynamics:
    """Seed 000 eqs. 1-2 (Lloyd and Besier 2003), per EMG sample:

        u(t) = alpha e(t - d) - (C1 + C2) u(t - 1) - C1 C2 u(t - 2)
        a(t) = (exp(A u(t)) - 1) / (exp(A) - 1)

    with alpha = (1 + C1)(1 + C2) (unit gain at steady state), C1, C2 in (-0.95, -0.05) and the
    shape factor A in (-3, 0) (A -> 0: linear)."""

    c1: float = -0.5
    c2: float = -0.5
    shape: float = -0.1
    delay_s: float = 0.0

    def check(self) -> None:
        if not (-1 < self.c1 < 1 and -1 < self.c2 < 1):
            raise ConfigError("activation dynamics need |C1| < 1 and |C2| < 1 (stable filter)")
        if not (-3.0 <= self.shape <= 0.0):
            raise ConfigError("activation shape factor A must be in [-3, 0]")
        if self.delay_s < 0:
            raise ConfigError("electromechanical delay must be >= 0")

    def neural(self, excitation: np.ndarray, rate_hz: float) -> np.ndarray:
        """Eq. 1 along axis 0 (time) of (T, channels) excitations; u starts at rest (0)."""
        e = np.asarray(excitation, dtype=float)
        d = int(round(self.delay_s * rate_hz))
        alpha = (1.0 + self.c1) * (1.0 + self.c2)
        b1, b2 = self.c1 + self.c2, self.c1 * self.c2
        u = np.zeros_like(e)
        for t in range(e.shape[0]):
            drive = e[t - d] if t - d >= 0 else 0.0
            u[t] = alpha * drive - b1 * (u[t - 1] if t >= 1 else 0.0) - b2 * (u[t - 2] if t >= 2 else 0.0)
        return u

    def activation(self, neural: np.ndarray) -> np.ndarray:
        """Eq. 2."""
        if abs(self.shape) < 1e-9:
            return np.asarray(neural, dtype=float)
        return (np.exp(self.shape * neural) - 1.0) / (np.exp(self.shape) - 1.0)

    def __call__(self, excitation: np.ndarray, rate_hz: float) -> np.ndarray:
        return self.activation(self.neural(excitation, rate_hz))


@dataclass(frozen=True)
class EMGMapping:
    channels: dict[str, tuple[str, ...]]  # channel -> muscles it drives
    scale: dict[str, float] = field(default_factory=dict)  # channel -> amplitude factor


@dataclass
class EMGTargets:
    """Per-frame EMG-derived activation of every mapped muscle (NaN where none)."""

    muscles: tuple[str, ...]
    values: np.ndarray  # (F, M), clipped at 0
    channels: dict[str, tuple[str, ...]]
    warnings: list[str] = field(default_factory=list)

    @property
    def mapped(self) -> np.ndarray:
        return ~np.isnan(self.values[0])


def read_emg(path: str | Path) -> Table:
    table = read_table(path)
    if table.time.size < 2:
        raise DataFileError(f"{path}: needs at least two EMG samples")
    return table


def emg_targets(table: Table, mapping: EMGMapping, muscles: tuple[str, ...], frame_time: np.ndarray,
                dynamics: ActivationDynamics | None = None) -> EMGTargets:
    """Synchronise, process and map EMG to the analysed frames (see module docstring)."""
    missing = [c for c in mapping.channels if not table.has(c)]
    if missing:
        raise DataFileError(f"{table.source}: EMG channel(s) {', '.join(missing)} not in the file "
                            f"(channels: {', '.join(table.labels)})")
    index = {m: i for i, m in enumerate(muscles)}
    unknown = sorted({m for ms in mapping.channels.values() for m in ms if m not in index})
    if unknown:
        raise ConfigError(f"EMG mapping names muscle(s) not in the model: {', '.join(unknown)}")
    twice = sorted({m for m in index if sum(m in ms for ms in mapping.channels.values()) > 1})
    if twice:
        raise ConfigError(f"EMG mapping drives muscle(s) from two channels: {', '.join(twice)}")
    if frame_time[0] < table.time[0] - 1e-9 or frame_time[-1] > table.time[-1] + 1e-9:
        raise DataFileError(f"{table.source}: EMG covers {table.time[0]:.3f}-{table.time[-1]:.3f} s, "
                            f"not the analysed window {frame_time[0]:.3f}-{frame_time[-1]:.3f} s")
    names = list(mapping.channels)
    raw = table.columns(names) * np.array([mapping.scale.get(c, 1.0) for c in names])
    if dynamics is not None:
        dynamics.check()
        raw = dynamics(np.clip(raw, 0.0, None), table.rate_hz())
    synced = np.column_stack([np.interp(frame_time, table.time, raw[:, k]) for k in range(len(names))])
    synced = np.clip(synced, 0.0, None)
    warnings = []
    for k, c in enumerate(names):
        if np.all(synced[:, k] <= 1e-9):
            raise DataFileError(f"{table.source}: EMG channel {c} is zero over the whole window")
        if synced[:, k].max() > 1.0 + 1e-9:
            warnings.append(f"EMG channel {c} exceeds 1 (max {synced[:, k].max():.2f}) in the window")
    values = np.full((frame_time.size, len(muscles)), np.nan)
    for k, c in enumerate(names):
        for m in mapping.channels[c]:
            values[:, index[m]] = synced[:, k]
    return EMGTargets(muscles, values, dict(mapping.channels), warnings)


def tracking_bounds(targets: EMGTargets, tolerance: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Activation bounds (F, M): mapped muscles within ``tolerance`` of their EMG, others [0, 1]."""
    if not tolerance > 0:
        raise ConfigError("EMG tolerance must be positive")
    lb = np.where(np.isnan(targets.values), 0.0, np.clip(targets.values - tolerance, 0.0, 1.0))
    ub = np.where(np.isnan(targets.values), 1.0, np.clip(targets.values + tolerance, 0.0, 1.0))
    # EMG above 1 + tolerance would leave an empty interval: hold the muscle at full activation
    lb = np.minimum(lb, ub)
    return lb, ub
