"""Measured EMG: reading, channel-to-muscle mapping, timing, activation dynamics, constraints.

Everything but ``read_emg`` is a pure function of arrays. The processing order is:
normalised EMG (channels) -> optional scale per channel -> optional activation dynamics of
the EMG-informed HJCF paper (eq. 1, second-order recursive filter with electromechanical delay; eq. 2, non-linear
shape factor), applied at the EMG file's own sampling rate -> synchronised to the analysed frames
(linear interpolation, as the reference implementation) -> negative values clipped -> mapped to
muscles (one channel may drive several muscles).

EMG-constrained static optimisation (the reference implementation's ``useEmgConstraints``)
keeps each mapped muscle's activation within ``tolerance`` of its EMG:
``|a - max(emg, 0)| <= 0.02``. These are bounds on single activations, so the batched fast path
solves them directly.

Missing samples (NaN, inf) are never read as "no EMG": one inside the span the window's frames
interpolate from (and, with activation dynamics, the electromechanical delay before it) is an
error naming channel and time. One outside that span must not reach the window either: the
recursive filter runs only over the finite stretch of EMG that ends at the window, from rest, and
that stretch must be long enough for the filter to forget its initial state, or it is an error.
Without NaN the stretch starts at the file's first sample, as it always did.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, DataFileError
from .formats import Table, read_table
from .specs import (ACTIVATION_C1, ACTIVATION_C2, ACTIVATION_DELAY_S, ACTIVATION_SHAPE, activation_c_ok,
                    activation_shape_ok)



@dataclass(frozen=True)
class ActivationDynamics:
    """The EMG-informed HJCF paper, eqs. 1-2 (Lloyd and Besier 2003), per EMG sample:

        u(t) = alpha e(t - d) - (C1 + C2) u(t - 1) - C1 C2 u(t - 2)
        a(t) = (exp(A u(t)) - 1) / (exp(A) - 1)

    with alpha = (1 + C1)(1 + C2) (unit gain at steady state), C1, C2 in (-0.95, -0.05) and the
    shape factor A in (-3, 0) (A -> 0: linear)."""

    c1: float = ACTIVATION_C1
    c2: float = ACTIVATION_C2
    shape: float = ACTIVATION_SHAPE
    delay_s: float = ACTIVATION_DELAY_S

    def check(self) -> None:
        if not (activation_c_ok(self.c1) and activation_c_ok(self.c2)):
            raise ConfigError("activation dynamics need |C1| < 1 and |C2| < 1 (stable filter)")
        if not activation_shape_ok(self.shape):
            raise ConfigError("activation shape factor A must be in [-3, 0]")
        if self.delay_s < 0:
            raise ConfigError("electromechanical delay must be >= 0")

    def delay_samples(self, rate_hz: float) -> int:
        return int(round(self.delay_s * rate_hz))

    def settle_samples(self, tol: float = 1e-3) -> int:
        """Samples after which a start from rest is forgotten to ``tol``: the filter's poles are
        -C1 and -C2, so its transient decays like max(|C1|, |C2|)^k (twice that many samples for
        the k r^k of a double pole)."""
        r = max(abs(self.c1), abs(self.c2), 1e-6)
        return 2 * int(np.ceil(np.log(tol) / np.log(r)))

    def neural(self, excitation: np.ndarray, rate_hz: float) -> np.ndarray:
        """Eq. 1 along axis 0 (time) of (T, channels) excitations; u starts at rest (0)."""
        e = np.asarray(excitation, dtype=float)
        d = self.delay_samples(rate_hz)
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
    """Which muscles each EMG channel drives, and the amplitude factor of channels not normalised to MVC."""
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
    """An EMG table (``.sto``/``.mot``/``.csv``): time (s) and one column per channel."""
    table = read_table(path)
    if table.time.size < 2:
        raise DataFileError(f"{path}: needs at least two EMG samples")
    return table


def _read_span(time: np.ndarray, t0: float, t1: float) -> tuple[int, int]:
    """First and last EMG sample that linear interpolation at frames in [t0, t1] reads."""
    i0 = max(int(np.searchsorted(time, t0, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(time, t1, side="left")), time.size - 1)
    return i0, i1


def _finite_stretch(table: Table, channel: str, x: np.ndarray, t0: float, t1: float,
                    dynamics: ActivationDynamics | None) -> int:
    """Index where the processing of ``channel`` may start: 0 for a clean signal; after the last
    missing sample before the window when the activation dynamics have time to settle. Raises
    when a missing sample lies in the span the window reads."""
    time = table.time
    i0, i1 = _read_span(time, t0, t1)
    rate = table.rate_hz()
    lo = max(i0 - (dynamics.delay_samples(rate) if dynamics else 0), 0)
    bad = np.flatnonzero(~np.isfinite(x[: i1 + 1]))
    inside = bad[bad >= lo]
    if inside.size:
        j = int(inside[0])
        raise DataFileError(f"{table.source}: EMG channel {channel} is {x[j]} at t={time[j]:.4f} s, inside the "
                            f"analysed window {t0:.3f}-{t1:.3f} s (or the EMG it interpolates from)")
    if not bad.size or dynamics is None:
        return 0
    start = int(bad[-1]) + 1
    need = dynamics.settle_samples()
    if lo - start < need:
        raise DataFileError(
            f"{table.source}: EMG channel {channel} is {x[bad[-1]]} at t={time[bad[-1]]:.4f} s, "
            f"{t0 - time[bad[-1]]:.3f} s before the analysed window; the activation dynamics need "
            f"{need / rate:.3f} s of finite EMG before it (plus the delay) to forget their start")
    return start


def channel_targets(table: Table, mapping: EMGMapping, frame_time: np.ndarray,
                    dynamics: ActivationDynamics | None = None) -> tuple[np.ndarray, list[str]]:
    """Per-channel EMG at the frames (F, C), processed as the module docstring says, and warnings.
    Needs no model: the pipeline calls it before OpenSim to fail early on bad EMG."""
    missing = [c for c in mapping.channels if not table.has(c)]
    if missing:
        raise DataFileError(f"{table.source}: EMG channel(s) {', '.join(missing)} not in the file "
                            f"(channels: {', '.join(table.labels)})")
    t0, t1 = float(frame_time[0]), float(frame_time[-1])
    if t0 < table.time[0] - 1e-9 or t1 > table.time[-1] + 1e-9:
        raise DataFileError(f"{table.source}: EMG covers {table.time[0]:.3f}-{table.time[-1]:.3f} s, "
                            f"not the analysed window {t0:.3f}-{t1:.3f} s")
    if dynamics is not None:
        dynamics.check()
    names = list(mapping.channels)
    _, i1 = _read_span(table.time, t0, t1)
    raw = table.columns(names)
    starts = [_finite_stretch(table, c, raw[:, k], t0, t1, dynamics) for k, c in enumerate(names)]
    synced = np.empty((frame_time.size, len(names)))
    for s in sorted(set(starts)):  # channels sharing a start are filtered together (usually all: 0)
        cols = [k for k in range(len(names)) if starts[k] == s]
        seg = raw[s: i1 + 1, cols]
        if dynamics is not None:  # causal: the stretch up to the window is all it needs
            seg = dynamics(np.clip(seg, 0.0, None), table.rate_hz())
        for j, k in enumerate(cols):
            synced[:, k] = np.interp(frame_time, table.time[s: i1 + 1], seg[:, j])
    # the amplitude scale acts on the processed EMG, the tracking target (``emg_scale``)
    synced = np.clip(synced, 0.0, None) * np.array([mapping.scale.get(c, 1.0) for c in names])
    warnings = []
    for k, c in enumerate(names):
        if np.all(synced[:, k] <= 1e-9):
            raise DataFileError(f"{table.source}: EMG channel {c} is zero over the whole window")
        if synced[:, k].max() > 1.0 + 1e-9:
            warnings.append(f"EMG channel {c} exceeds 1 (max {synced[:, k].max():.2f}) in the window")
    return synced, warnings


def emg_targets(table: Table, mapping: EMGMapping, muscles: tuple[str, ...], frame_time: np.ndarray,
                dynamics: ActivationDynamics | None = None) -> EMGTargets:
    """Synchronise, process and map EMG to the analysed frames (see module docstring)."""
    index = {m: i for i, m in enumerate(muscles)}
    unknown = sorted({m for ms in mapping.channels.values() for m in ms if m not in index})
    if unknown:
        raise ConfigError(f"EMG mapping names muscle(s) not in the model: {', '.join(unknown)}")
    twice = sorted({m for m in index if sum(m in ms for ms in mapping.channels.values()) > 1})
    if twice:
        raise ConfigError(f"EMG mapping drives muscle(s) from two channels: {', '.join(twice)}")
    synced, warnings = channel_targets(table, mapping, frame_time, dynamics)
    values = np.full((frame_time.size, len(muscles)), np.nan)
    for k, c in enumerate(mapping.channels):
        for m in mapping.channels[c]:
            values[:, index[m]] = synced[:, k]
    return EMGTargets(muscles, values, dict(mapping.channels), warnings)


def tracking_bounds(targets: EMGTargets, tolerance: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Activation bounds (F, M): mapped muscles within ``tolerance`` of their EMG, others [0, 1]."""
    if not tolerance > 0:
        raise ConfigError("EMG tolerance must be positive")
    # NaN marks an unmapped muscle (whole column); a NaN in a mapped one would drop its bound
    partial = np.isnan(targets.values).any(axis=0) & ~np.isnan(targets.values).all(axis=0)
    if partial.any():
        m = int(np.flatnonzero(partial)[0])
        f = int(np.flatnonzero(np.isnan(targets.values[:, m]))[0])
        raise DataFileError(f"EMG target of {targets.muscles[m]} is NaN at frame {f}: refusing to leave it unbounded")
    lb = np.where(np.isnan(targets.values), 0.0, np.clip(targets.values - tolerance, 0.0, 1.0))
    ub = np.where(np.isnan(targets.values), 1.0, np.clip(targets.values + tolerance, 0.0, 1.0))
    # EMG above 1 + tolerance would leave an empty interval: hold the muscle at full activation
    lb = np.minimum(lb, ub)
    return lb, ub


# --- pair constraints (the published MATLAB implementation's emgRatioPairs / equalMuscles) ----


def pair_ties(ratio_pairs, equal_pairs, muscles: tuple[str, ...], emg_values: np.ndarray | None = None,
              threshold: float = 0.0):
    """``solve.Ties`` for ``[[m1, m2, ratio], ...]`` and ``[[m1, m2], ...]``: a_m1 = ratio a_m2.

    A numeric ratio holds at every frame. ``"emg"`` takes the ratio from the processed EMG at each
    frame, ``EMG_m1 / EMG_m2`` (the MATLAB implementation constrains the activation fraction
    a1/(a1+a2) to EMG1/(EMG1+EMG2), which is the same ratio); it is dropped (NaN: the pair is free)
    where ``EMG_m1 + EMG_m2 <= threshold`` (MATLAB's emgSumThreshold) or either EMG is zero.
    MATLAB allows +-0.02 around the fraction; here the pair holds exactly (a linear equality, so
    the merged-column fast path solves it). ``emg_values``: (F, M) as ``EMGTargets.values``.
    None when no pairs are given."""
    from .solve.terms import Ties

    pairs = [tuple(p) for p in ratio_pairs] + [(p[0], p[1], 1.0) for p in equal_pairs]
    if not pairs:
        return None
    index = {m: i for i, m in enumerate(muscles)}
    unknown = sorted({m for p in pairs for m in p[:2] if m not in index})
    if unknown:
        raise ConfigError(f"EMG pair constraints name muscle(s) not in the model: {', '.join(unknown)}")
    F = None if emg_values is None else emg_values.shape[0]
    cols = []
    for m1, m2, ratio in pairs:
        if ratio == "emg":
            if emg_values is None:
                raise ConfigError(f"pair {m1}/{m2}: ratio \"emg\" needs the EMG")
            e1, e2 = emg_values[:, index[m1]], emg_values[:, index[m2]]
            if np.isnan(e1).any() or np.isnan(e2).any():
                raise ConfigError(f"pair {m1}/{m2}: ratio \"emg\" needs EMG on both muscles")
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where((e1 + e2 > threshold) & (e1 > 0) & (e2 > 0), e1 / e2, np.nan)
            cols.append(r)
        else:
            cols.append(float(ratio))
    n = F if F is not None else 1
    ratio = np.column_stack([np.broadcast_to(np.asarray(c, float), (n,)) for c in cols])
    first = np.array([index[p[0]] for p in pairs])
    second = np.array([index[p[1]] for p in pairs])
    return Ties(first, second, ratio, tuple(f"{p[0]}={p[2]}*{p[1]}" for p in pairs))
