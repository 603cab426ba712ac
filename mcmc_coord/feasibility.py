"""Is a solution held up by its reserves? Per-solution reserve measures and the run's threshold.

The Monte Carlo seed reports that every solution was mechanically feasible. A static optimisation
with reserve actuators always "solves"; what it says about muscles is only worth something where
the reserves carry little. Per solution (weight vector) this module gives the analysed leg's
largest |reserve actuation| over the window, in N.m and in % of that coordinate's
inverse-dynamics peak, and a run's verdict: the share of solutions above the threshold, flagged
when it exceeds ``FLAGGED_SHARE`` (5 %).

The threshold (``[run] reserve_threshold``): a number (N.m); ``"P%"`` (P % of each
coordinate's inverse-dynamics peak); or ``"auto"`` (the default): max(``FLOOR_NM``,
``AUTO_FACTOR`` x the unconstrained run's largest analysed-leg reserve), which is 2 N.m when no
unconstrained run of the trial is at hand. Pure numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLOOR_NM = 2.0
AUTO_FACTOR = 1.1
FLAGGED_SHARE = 0.05


#: coordinates of a leg's joints (Rajagopal/gait2392 naming); arm coordinates share the side
#: suffix (arm_add_r, elbow_flex_r) but are no part of the analysed leg
LEG_JOINTS = ("hip_", "knee_", "ankle_", "subtalar_", "mtp_")


def leg_coordinates(coordinates, leg: str) -> list[int]:
    return [i for i, c in enumerate(coordinates) if c.endswith("_" + leg) and c.startswith(LEG_JOINTS)]


def leg_reserve_max(reserve_actuation: np.ndarray, id_moments: np.ndarray, coordinates, leg: str):
    """Per solution: the analysed leg's largest |reserve| over frames (S,) in N.m, the same as % of
    that coordinate's |ID| peak over the window (S,), and the coordinate's index (S,).

    reserve_actuation (S, F, C) N.m; id_moments (F, C)."""
    cols = leg_coordinates(coordinates, leg)
    S = reserve_actuation.shape[0]
    if not cols:
        return np.zeros(S), np.zeros(S), np.full(S, -1)
    r = np.abs(reserve_actuation[:, :, cols]).max(axis=1)  # (S, legC)
    k = r.argmax(axis=1)
    nm = r[np.arange(S), k]
    peak = np.abs(id_moments[:, cols]).max(axis=0)
    pct = np.where(peak[k] > 0, nm / np.maximum(peak[k], 1e-12) * 100.0, 0.0)
    return nm, pct, np.asarray(cols)[k]


@dataclass(frozen=True)
class Threshold:
    value_nm: float | None  # absolute threshold (N.m), or None for a relative one
    percent: float | None  # % of the coordinate's ID peak, or None
    how: str  # how it was set, for the report

    def exceeded(self, nm: np.ndarray, pct: np.ndarray) -> np.ndarray:
        return pct > self.percent if self.percent is not None else nm > self.value_nm

    def describe(self) -> str:
        return f"{self.percent:g} % of the coordinate's ID peak" if self.percent is not None else f"{self.value_nm:.2f} N.m"


def resolve_threshold(setting, unconstrained_max_nm: float | None) -> Threshold:
    """The run's threshold from ``[run] reserve_threshold`` (see module docstring)."""
    if isinstance(setting, str) and setting.strip().endswith("%"):
        return Threshold(None, float(setting.strip()[:-1]), f"{setting.strip()} of each coordinate's ID peak (configured)")
    if setting == "auto":
        if unconstrained_max_nm is None:
            return Threshold(FLOOR_NM, None, f"{FLOOR_NM:g} N.m (auto; no unconstrained run of this trial to derive it from)")
        value = max(FLOOR_NM, AUTO_FACTOR * unconstrained_max_nm)
        return Threshold(value, None, f"max({FLOOR_NM:g} N.m, {AUTO_FACTOR:g} x the unconstrained run's largest "
                                      f"{unconstrained_max_nm:.2f} N.m) = {value:.2f} N.m (auto)")
    return Threshold(float(setting), None, f"{float(setting):g} N.m (configured)")


def threshold_problem(setting) -> str | None:
    """Why ``setting`` is no reserve threshold (None if it is one)."""
    if setting == "auto":
        return None
    if isinstance(setting, str):
        text = setting.strip()
        try:
            ok = text.endswith("%") and float(text[:-1]) > 0
        except ValueError:
            ok = False
        return None if ok else f"\"auto\", a number of N.m or \"P%\", not {setting!r}"
    if isinstance(setting, bool) or not isinstance(setting, (int, float)) or not setting > 0:
        return f"\"auto\", a positive number of N.m or \"P%\", not {setting!r}"
    return None


def verdict(nm: np.ndarray, pct: np.ndarray, threshold: Threshold) -> dict:
    """The run's feasibility: solutions above the threshold, their share, and the flag."""
    over = threshold.exceeded(nm, pct)
    share = float(over.mean()) if over.size else 0.0
    out = {"threshold": threshold.describe(), "threshold_how": threshold.how, "solutions": int(nm.size),
           "above": int(over.sum()), "share_above": share, "flagged": share > FLAGGED_SHARE,
           "max_nm": float(nm.max()) if nm.size else 0.0, "median_nm": float(np.median(nm)) if nm.size else 0.0,
           "p95_nm": float(np.percentile(nm, 95)) if nm.size else 0.0,
           "max_pct_of_id_peak": float(pct.max()) if pct.size else 0.0}
    if out["flagged"]:
        out["message"] = (f"INFEASIBLE CONSTRAINT: {out['above']} of {out['solutions']} solutions "
                          f"({share * 100:.1f} % > {FLAGGED_SHARE * 100:g} %) need more reserve than {threshold.describe()} "
                          f"on the analysed leg (largest {out['max_nm']:.2f} N.m): their muscle forces and joint loads "
                          "are held up by reserves")
    return out
