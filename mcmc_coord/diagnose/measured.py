"""Measured data to compare simulations with, aligned to a trial's frames.

Sources:
- in-vivo contact forces of the Grand Challenge data (``eTibia_data.mat``: 101 points over the
  gait cycle, trials named ``..._ss1.c3d``);
- a CSV or ``.sto`` curve with a ``time`` column (seconds) or a ``pct`` column (% of the cycle);
- an OpenSim JointReaction storage (``*_ReactionLoads.sto``): resultant of fx, fy, fz per joint;
- EMG (through ``mcmc_coord.emg``).

Alignment: a curve given in % of the cycle is mapped onto time over the trial's *cycle*, by
default the time span of its coordinates file (the GC5 files hold exactly one gait cycle, from
left heel strike), and interpolated linearly at the analysed frames. A time-based curve is
interpolated at the frame times. Frames outside the measured range get NaN and are left out of
every metric.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataFileError
from ..formats import read_mat, read_storage, read_table


@dataclass
class MeasuredLoads:
    """Measured resultant contact force per joint kind ("knee", "hip", "ankle"), in newtons, for
    one trial, on the source's own axis: ``basis`` "time" (s) or "pct" (% of the cycle)."""

    source: str
    basis: str
    axis: np.ndarray
    joints: dict[str, np.ndarray] = field(default_factory=dict)

    def at_frames(self, time: np.ndarray, cycle: tuple[float, float]) -> dict[str, np.ndarray]:
        if self.basis == "pct":
            x = (time - cycle[0]) / (cycle[1] - cycle[0]) * 100.0
        else:
            x = time
        out = {}
        for kind, values in self.joints.items():
            v = np.interp(x, self.axis, values, left=np.nan, right=np.nan)
            out[kind] = v
        return out


def read_etibia(path: str | Path, trial: str, column: str = "F_total_magnitude") -> MeasuredLoads:
    """The GC5 in-vivo knee force of one trial (``trial`` like "GC5_ss1" or "ss1")."""
    data = read_mat(path)
    try:
        block = data["eTibia_data"]["GC5"]["ngait_og"]
    except (KeyError, TypeError):
        raise DataFileError(f"{path}: expected eTibia_data.GC5.ngait_og") from None
    names = [str(n) for n in np.atleast_1d(block["trial_names"])]
    headers = [str(h) for h in np.atleast_1d(block["colheaders"])]
    key = trial.split("_")[-1]
    matches = [i for i, n in enumerate(names) if re.search(rf"_{re.escape(key)}\.c3d$", n)]
    if len(matches) != 1:
        raise DataFileError(f"{path}: no unique trial {trial!r} (trials: {', '.join(names)})")
    if column not in headers:
        raise DataFileError(f"{path}: no column {column!r} (columns: {', '.join(headers)})")
    values = np.asarray(block["data"], dtype=float)[:, headers.index(column), matches[0]]
    return MeasuredLoads(str(path), "pct", np.linspace(0.0, 100.0, values.size), {"knee": values})


def read_reaction_storage(path: str | Path, joints: dict[str, str]) -> MeasuredLoads:
    """Resultants of an OpenSim JointReaction storage; ``joints``: kind -> joint name."""
    table = read_storage(path)
    out = {}
    for kind, joint in joints.items():
        prefix = next((lab[:-3] for lab in table.labels if lab.startswith(f"{joint}_on_") and lab.endswith("_fx")), None)
        if prefix is None:
            continue
        out[kind] = np.linalg.norm(table.columns([prefix + "_fx", prefix + "_fy", prefix + "_fz"]), axis=1)
    if not out:
        raise DataFileError(f"{path}: no reaction columns for joints {', '.join(joints.values())}")
    return MeasuredLoads(str(path), "time", table.time, out)


def read_curve(path: str | Path, kind: str = "knee", column: str | None = None) -> MeasuredLoads:
    """A CSV/.sto curve with a ``time`` or ``pct`` column; the value column by name or the first."""
    path = Path(path)
    try:
        table = read_table(path, "time")
        basis = "time"
    except DataFileError:
        table = read_table(path, "pct")
        basis = "pct"
    col = column or table.labels[0]
    return MeasuredLoads(str(path), basis, table.time, {kind: table.column(col)})


def read_measured(path: str | Path, trial: str, joints: dict[str, str]) -> MeasuredLoads:
    """Pick the reader from the file: the GC5 .mat, a ReactionLoads storage, or a curve."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"measured data file not found: {path}")
    if path.suffix.lower() == ".mat":
        return read_etibia(path, trial)
    if path.suffix.lower() == ".sto" and "ReactionLoads" in path.name:
        return read_reaction_storage(path, joints)
    return read_curve(path)
