"""Per-curve quantities: impulse (area under the curve) and peaks, for (samples, frames) arrays."""
from __future__ import annotations

import numpy as np


def impulse(time: np.ndarray, curves: np.ndarray) -> np.ndarray:
    """Trapezoidal area under each curve: (..., frames) over ``time`` -> (...)."""
    return np.trapezoid(curves, time, axis=-1)


def peak(curves: np.ndarray) -> np.ndarray:
    """Maximum over frames (last axis) of each curve."""
    return curves.max(axis=-1)


def joint_for(joints, kind: str, leg: str) -> str:
    """The analysed leg's joint of a kind (``hip``, ``knee``, ``ankle``, ``patellofemoral``)."""
    names = [j for j in joints if j.endswith("_" + leg) and (j.startswith(kind) or f"_{kind}_" in f"_{j}")]
    if kind == "knee":
        names = [j for j in names if "patello" not in j]
    if len(names) != 1:
        raise ValueError(f"no unique {kind} joint of leg {leg!r} among {', '.join(joints)}")
    return names[0]


def stance_frames(grf: np.ndarray, threshold: float = 20.0) -> np.ndarray:
    """Indices of the first contiguous block of frames with vertical GRF above ``threshold`` (N)."""
    contact = np.asarray(grf) > threshold
    if not contact.any():
        raise ValueError(f"no frame has a vertical GRF above {threshold} N: no stance")
    first = int(np.argmax(contact))
    rest = np.nonzero(~contact[first:])[0]
    last = first + (int(rest[0]) if rest.size else contact.size - first)
    return np.arange(first, last)


def stance_peaks(curves: np.ndarray, grf: np.ndarray, threshold: float = 20.0) -> dict:
    """Peak 1 and peak 2 of stance of (..., F) curves: the maxima of the first and of the second
    half of the stance frames (the analysed foot's vertical GRF above ``threshold``), as for the
    knee in the Monte Carlo paper and HJCFpeak1/2 in the EMG-informed HJCF paper. Swing frames
    padded around the stance never count. Returns values (...,) and frame indices."""
    frames = stance_frames(grf, threshold)
    half = frames.size // 2
    first, second = frames[:max(half, 1)], frames[half:]
    c = np.asarray(curves)
    i1 = first[np.argmax(c[..., first], axis=-1)]
    i2 = second[np.argmax(c[..., second], axis=-1)]
    return {"peak1": np.take_along_axis(c, np.atleast_1d(i1)[..., None], -1)[..., 0] if c.ndim > 1 else c[i1],
            "peak2": np.take_along_axis(c, np.atleast_1d(i2)[..., None], -1)[..., 0] if c.ndim > 1 else c[i2],
            "frame1": i1, "frame2": i2, "stance_frames": (int(frames[0]), int(frames[-1]))}
