"""Coupler-dependent coordinate columns, as OpenSim's tools read them, and a clean copy for them.

OpenSim's tools never unit-convert a *Coupled* coordinate's column: ``convertDegreesToRadians``
(``SimbodyEngine::scaleRotationalDofColumns``) scales only coordinates of motion type
``Rotational``. ``Model::assemble`` then corrects the dependent coordinate's value q to satisfy
its coupler but never projects its speed u, so the AnalyzeTool runs its analyses with the speed
of the file's spline. A file that stores the patella's ``knee_angle_*_beta`` in degrees (the
Grand Challenge 5 files) therefore gives StaticOptimization and JointReaction patella speeds
57.3x too large: spurious velocity-dependent hip moments and wrong quadriceps force-velocity.
OpenSim's own IK writes coupled columns in radians even in ``inDegrees=yes`` files, which is
why such files agree.

This project's kinematics (``prepare.load_kinematics`` / ``opensim_kinematics``) never read the
dependent columns: they rebuild them from the coupler with the chain rule. ``check`` finds a file
whose dependent column disagrees with its coupler the way OpenSim reads it; ``write_clean``
writes the copy OpenSim's tools should be given (every rotational and dependent column in
radians, dependent columns rebuilt from their coupler, ``inDegrees=no``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim

from ..formats import Table, write_storage
from .kinematics import coordinate_label
from .model import coupled_coordinates

#: radians; a dependent column further than this from its coupler (somewhere) is reported
TOLERANCE_RAD = 1e-3
ROTATIONAL, COUPLED = 1, 3  # osim.Coordinate motion types


@dataclass(frozen=True)
class CoupledColumnProblem:
    """A dependent coordinate whose column (as OpenSim reads it) is not its coupler's value.

    ``ratio``: median of column / coupler value where the coupler value exceeds 0.05 rad
    (57.3 = the column is in degrees); ``max_error_rad``: largest |column - coupler|."""

    coordinate: str
    ratio: float
    max_error_rad: float

    def message(self, source: str) -> str:
        unit = " (the column is in degrees; OpenSim reads coupled columns as radians)" if abs(self.ratio - 180 / np.pi) < 1 else ""
        return (f"{source}: column {self.coordinate} disagrees with its coupler as OpenSim reads it (ratio "
                f"{self.ratio:.2f}, up to {self.max_error_rad:.3g} rad){unit}: OpenSim's own tools "
                f"(StaticOptimization, JointReaction, AnalyzeTool) will run with patella speeds about "
                f"{abs(self.ratio):.0f}x wrong on this file; this project rebuilds the column from the coupler, so "
                f"compare with OpenSim only through a cleaned copy (opensim_io.coupled.write_clean)")


def _column_index(table: Table) -> dict[str, int]:
    out = {}
    for j, label in enumerate(table.labels):
        name = coordinate_label(label)
        if name is not None:
            out[name] = j
    return out


def _in_radians(model: osim.Model, table: Table) -> np.ndarray:
    """The table's data with rotational columns in radians (dependent columns left as they are)."""
    data = table.data.astype(float).copy()
    if not table.in_degrees:
        return data
    cset = model.getCoordinateSet()
    for name, j in _column_index(table).items():
        if cset.contains(name) and cset.get(name).getMotionType() == ROTATIONAL:
            data[:, j] = np.deg2rad(data[:, j])
    return data


def coupler_values(model: osim.Model, table: Table, data: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Dependent coordinate -> (rows,) its coupler's value of the file's independent columns (rad).
    Dependent coordinates whose independent columns are missing are left out."""
    data = _in_radians(model, table) if data is None else data
    cols = _column_index(table)
    out = {}
    for dep, (func, independent) in coupled_coordinates(model).items():
        if not all(nm in cols for nm in independent):
            continue
        x = osim.Vector(len(independent), 0.0)
        values = np.empty(table.time.size)
        for r in range(table.time.size):
            for i, nm in enumerate(independent):
                x.set(i, float(data[r, cols[nm]]))
            values[r] = func.calcValue(x)
        out[dep] = values
    return out


def check(model: osim.Model, table: Table) -> list[CoupledColumnProblem]:
    """Dependent columns that OpenSim's tools would read as a value other than the coupler's."""
    cols = _column_index(table)
    problems = []
    for dep, expected in coupler_values(model, table).items():
        if dep not in cols:
            continue
        as_read = table.data[:, cols[dep]].astype(float)  # never converted by OpenSim (motion type Coupled)
        err = np.abs(as_read - expected)
        if not np.nanmax(err) > TOLERANCE_RAD:
            continue
        big = np.abs(expected) > 0.05
        ratio = float(np.median(as_read[big] / expected[big])) if big.any() else float("nan")
        problems.append(CoupledColumnProblem(dep, ratio, float(np.nanmax(err))))
    return problems


def write_clean(model: osim.Model, table: Table, dst: Path) -> Path:
    """A copy of the coordinates table for OpenSim's tools: rotational columns in radians, every
    coupler-dependent column rebuilt from its coupler (radians, whatever ``inDegrees`` said),
    ``inDegrees=no``. Other columns (translations, speeds of state files) are copied unchanged."""
    data = _in_radians(model, table)
    cols = _column_index(table)
    for dep, values in coupler_values(model, table, data).items():
        if dep in cols:
            data[:, cols[dep]] = values
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_storage(dst, table.time, list(table.labels), data, name="coordinates", in_degrees=False)
    return dst
