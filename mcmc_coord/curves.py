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


#: vertical GRF (N) above which a foot is in contact: stance, for every stance detection
STANCE_THRESHOLD_N = 20.0


def contact_blocks(grf: np.ndarray, threshold: float = STANCE_THRESHOLD_N) -> list[tuple[int, int]]:
    """``(first, stop)`` frame ranges of every contiguous block of frames with vertical GRF above
    ``threshold`` (N), in order; a block touching the first or the last frame is cut by the window."""
    contact = (np.asarray(grf) > threshold).astype(int)
    edges = np.diff(np.concatenate(([0], contact, [0])))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist()))


def stance_frames(grf: np.ndarray, threshold: float = STANCE_THRESHOLD_N) -> np.ndarray:
    """Indices of the first contiguous block of frames with vertical GRF above ``threshold`` (N)."""
    blocks = contact_blocks(grf, threshold)
    if not blocks:
        raise ValueError(f"no frame has a vertical GRF above {threshold} N: no stance")
    return np.arange(*blocks[0])


def stance_window(time: np.ndarray, grf: np.ndarray, threshold: float = STANCE_THRESHOLD_N) -> tuple[float, float]:
    """(first, last) time of ``stance_frames``: the stance the bands are normalised over."""
    frames = stance_frames(grf, threshold)
    if frames.size < 2:
        raise ValueError("the stance phase in this window is a single frame")
    return float(time[frames[0]]), float(time[frames[-1]])


#: half-width of the window searched around each vertical-GRF peak, as a fraction of stance.
#: The Monte Carlo paper reads its two characteristic peaks at the vertical-GRF peaks (Table 2)
#: and leaves the start of stance out because of its artefacts; +-10 % of stance keeps the
#: search on loading response / push-off and, at a typical first GRF peak near 20-25 % of
#: stance, clear of the heel-strike transient of the first 5-8 %.
PEAK_WINDOW = 0.10


def grf_peaks(grf: np.ndarray, frames: np.ndarray | None = None) -> tuple[int, int]:
    """The two characteristic peaks of the vertical GRF (loading response, push-off): the
    maxima of the first and of the second half of ``frames`` (default: every frame is stance).
    The heel-strike transient, at a few % of stance, stays below the loading-response peak."""
    grf = np.asarray(grf, float)
    frames = np.arange(grf.size) if frames is None else np.asarray(frames)
    if frames.size < 2:
        raise ValueError("a stance of fewer than two frames has no two GRF peaks")
    half = frames.size // 2
    first, second = frames[:half], frames[half:]
    return int(first[np.argmax(grf[first])]), int(second[np.argmax(grf[second])])


def peak_windows(frames: np.ndarray, grf_frames: tuple[int, int], half_width: float = PEAK_WINDOW
                 ) -> tuple[tuple[int, int], tuple[int, int]]:
    """Inclusive frame windows of peak 1 and peak 2: each GRF peak +- ``half_width`` x stance,
    inside stance, and the two apart (peak 1 before mid-stance, peak 2 from it)."""
    frames = np.asarray(frames)
    w = max(1, int(round(half_width * frames.size)))
    mid = int(frames[frames.size // 2])
    g1, g2 = grf_frames
    w1 = (max(int(frames[0]), g1 - w), max(min(mid - 1, g1 + w), g1))
    w2 = (min(max(mid, g2 - w), g2), min(int(frames[-1]), g2 + w))
    return w1, w2


def stance_peaks(curves: np.ndarray, grf: np.ndarray, threshold: float = STANCE_THRESHOLD_N,
                 half_width: float = PEAK_WINDOW) -> dict:
    """Peak 1 and peak 2 of stance of (..., F) curves (contact forces): the curve's maxima in
    windows around the two vertical-GRF peaks (``grf_peaks``, ``peak_windows``), as the Monte
    Carlo paper's characteristic peaks and the EMG-informed HJCF paper's HJCFpeak1/2. Stance is
    the analysed foot's first contiguous block of frames with ``grf`` above ``threshold``;
    neither the heel-strike transient nor the swing padding counts. The one peak finder of the
    package: modes, calibration (eq. 4), diagnosis and curve metrics call it.

    Returns values ``peak1``/``peak2`` (...,), their frame indices ``frame1``/``frame2`` (...,),
    ``grf_frames`` (the GRF peaks), ``windows`` (inclusive frame ranges searched) and
    ``stance_frames`` (first, last)."""
    frames = stance_frames(grf, threshold)
    g = grf_peaks(grf, frames)
    windows = peak_windows(frames, g, half_width)
    c = np.asarray(curves, float)
    out = {}
    for k, (a, b) in enumerate(windows, start=1):
        i = a + np.argmax(c[..., a:b + 1], axis=-1)
        out[f"peak{k}"] = np.take_along_axis(c, np.asarray(i)[..., None], -1)[..., 0]
        out[f"frame{k}"] = i
    out.update({"grf_frames": g, "windows": windows, "stance_frames": (int(frames[0]), int(frames[-1]))})
    return out
