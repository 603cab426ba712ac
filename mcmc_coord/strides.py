"""Windows of a recording (no OpenSim model): ``window_rows`` picks the rows of a window
(prepare and the EMG checks both need it). A configuration's stances and strides are found in
``workflows.inputs`` (``stance_windows``, ``stride_configs``).
"""
from __future__ import annotations

import numpy as np

from .errors import PrepareError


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
