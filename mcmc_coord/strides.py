"""Windows, stances and strides of a recording (no OpenSim model).

``window_rows`` picks the rows of a configured window (prepare and the EMG checks both need it).
``stance_windows`` finds every complete stance in the force-plate file from the analysed foot's
vertical GRF; ``stride_configs`` turns
the first ``n`` of them (from the configured window on) into configurations of their own, named
``<trial>@<start>``, for calibration (calibrate on some strides, evaluate on the rest) and for a
leave-one-stride-out diagnosis.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from . import datasets
from .config import RunConfig
from .errors import ConfigError, PrepareError


def window_rows(time: np.ndarray, start: float, end: float, source: str, stride: int = 1) -> np.ndarray:
    """Rows nearest to start and end, inclusive (as the reference implementation selects them),
    every ``stride``-th row in between."""
    dt = float(np.median(np.diff(time)))
    if start < time[0] - dt / 2 or end > time[-1] + dt / 2:
        raise PrepareError(f"window {start}-{end} s lies outside the data of {source} "
                           f"({time[0]:.4f}-{time[-1]:.4f} s)")
    first = int(np.argmin(np.abs(time - start)))
    last = int(np.argmin(np.abs(time - end)))
    if last - first < 1:
        raise PrepareError(f"window {start}-{end} s holds fewer than 2 frames of {source}")
    return np.arange(first, last + 1, stride)


def stance_windows(cfg: RunConfig, data_root=None, threshold: float = 20.0, pre: float = 0.02,
                   post: float = 0.10) -> list[tuple[float, float]]:
    """Every complete stance of the analysed foot in the recording, as (start, end) windows padded
    like the reference run (20 ms before heel strike, 100 ms after toe-off), kept inside the
    coordinates' time range."""
    from .formats import read_storage
    from .formats import read_external_loads

    t = cfg.trial
    specs = t.external_forces or read_external_loads(datasets.path(cfg, t.external_loads, "trial.external_loads",
                                                                   data_root))[0]
    grf = read_storage(datasets.path(cfg, t.grf, "trial.grf", data_root))
    kin = read_storage(datasets.path(cfg, t.coordinates, "trial.coordinates", data_root))
    fy = sum(grf.column(s.force_identifier + "y") for s in specs if s.applied_to_body.endswith("_" + cfg.trial.leg))
    contact = np.asarray(fy) > threshold
    edges = np.diff(contact.astype(int))
    on, off = np.nonzero(edges == 1)[0] + 1, np.nonzero(edges == -1)[0] + 1
    windows = []
    for s in on:
        later = off[off > s]
        if not later.size:
            break
        start, end = grf.time[s] - pre, grf.time[later[0] - 1] + post
        if start >= kin.time[0] and end <= kin.time[-1]:
            windows.append((round(float(start), 4), round(float(end), 4)))
    return windows


def stride_configs(cfg: RunConfig, n: int, data_root=None) -> list[RunConfig]:
    """``n`` consecutive stance windows starting with the configured one (or the next)."""
    windows = [w for w in stance_windows(cfg, data_root) if w[1] > cfg.trial.start]
    if len(windows) < n:
        raise ConfigError(f"the recording holds {len(windows)} complete stances after {cfg.trial.start} s; asked for {n}")
    out = []
    for start, end in windows[:n]:
        trial = dataclasses.replace(cfg.trial, start=start, end=end, name=f"{cfg.trial.name}@{start:.2f}")
        out.append(dataclasses.replace(cfg, trial=trial))
    return out
