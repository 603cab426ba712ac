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
