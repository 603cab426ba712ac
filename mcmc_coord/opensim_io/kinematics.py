"""Coordinates, speeds and accelerations of a trial, filtered as the configuration says.

Two ways, chosen by ``model.kinematics``: ``load_kinematics`` (Butterworth low-pass and central
differences, the reference implementation's) and ``opensim_kinematics`` (AnalyzeTool's padding,
IIR filter and GCV splines, for agreement with OpenSim's own StaticOptimization). Both return a
``Kinematics`` over every row of the coordinates file, angles in radians, dependent (coupled)
coordinates rebuilt from their coupler.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim
from scipy.signal import butter, filtfilt

from ..errors import PrepareError
from ..formats import Table, read_storage
from ..specs import PrepareSpec, TrialFiles
from ..strides import window_rows
from .model import coupled_coordinates


@dataclass
class Kinematics:
    time: np.ndarray
    names: tuple[str, ...]
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray


def coordinate_label(label: str) -> str | None:
    """Coordinate name of an IK column; state-path labels (``/jointset/j/c/value``) too."""
    if label.startswith("/"):
        parts = label.strip("/").split("/")
        return parts[-2] if parts[-1] == "value" else None
    return label


def load_kinematics(model: osim.Model, table: Table, lowpass_hz: float, held: tuple[str, ...] = ()) -> Kinematics:
    """Coordinates in radians/metres for the whole file, filtered, with finite-difference rates.

    Like the reference implementation: 2nd-order Butterworth applied forwards and backwards
    (zero lag) over the whole file, then central differences (one-sided at the ends).
    Coupled coordinates are recomputed from their coupler function, so the file's value (and
    its degree/radian labelling, which is unreliable for them) is never used. Locked coordinates,
    and ``held`` (skipped) ones the file lacks, stay at their default value.
    """
    columns = {}
    for j, label in enumerate(table.labels):
        name = coordinate_label(label)
        if name is not None:
            columns[name] = j
    couplers = coupled_coordinates(model)
    cset = model.getCoordinateSet()
    names = tuple(c.getName() for c in cset)
    n = table.time.size
    if n < 3:
        raise PrepareError(f"{table.source}: needs at least 3 rows of coordinates")
    dt = np.diff(table.time)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * max(1.0, float(np.median(dt))) + 1e-9:
        raise PrepareError(f"{table.source}: time column is not uniformly increasing")
    q = np.zeros((n, len(names)))
    for k, c in enumerate(cset):
        name = c.getName()
        if name in couplers:
            continue
        if c.get_locked() or name not in columns:
            if not c.get_locked() and name not in held:
                raise PrepareError(f"{table.source}: no column for coordinate '{name}' (list it in "
                                   "model.skip_coordinates to hold it at its default value)")
            q[:, k] = c.getDefaultValue()
            continue
        values = table.data[:, columns[name]].astype(float)
        if table.in_degrees and c.getMotionType() == 1:  # 1 = rotational
            values = np.deg2rad(values)
        q[:, k] = values
    if not np.all(np.isfinite(q)):
        rows, cols = np.where(~np.isfinite(q))
        bad = sorted({names[k] for k in cols})
        raise PrepareError(f"{table.source}: NaN or infinite values in coordinate(s) {', '.join(bad)} "
                           f"(first at t={table.time[rows.min()]:.4f} s)")
    free = [k for k, c in enumerate(cset) if not c.get_locked() and names[k] not in couplers]
    if lowpass_hz and lowpass_hz > 0:
        fs = 1.0 / float(np.median(dt))
        if lowpass_hz >= fs / 2:
            raise PrepareError(f"ik_lowpass_hz={lowpass_hz} is not below the Nyquist frequency {fs / 2:.1f} Hz")
        b, a = butter(2, lowpass_hz / (fs / 2))
        q[:, free] = filtfilt(b, a, q[:, free], axis=0)
    apply_couplers(couplers, names, q)
    qdot = np.gradient(q, table.time, axis=0)
    qddot = np.gradient(qdot, table.time, axis=0)
    return Kinematics(table.time.copy(), names, q, qdot, qddot)


def apply_couplers(couplers, names, q, qdot=None, qddot=None) -> None:
    """Dependent coordinates from their coupler function, in place; with ``qdot``/``qddot`` also
    their rates by the chain rule (first derivatives: the couplers of these models are linear)."""
    index = {nm: k for k, nm in enumerate(names)}
    for dep, (func, independent) in couplers.items():
        x = osim.Vector(len(independent), 0.0)
        for r in range(q.shape[0]):
            for i, nm in enumerate(independent):
                x.set(i, float(q[r, index[nm]]))
            q[r, index[dep]] = func.calcValue(x)
            if qdot is not None:
                grad = [func.calcDerivative(osim.StdVectorInt([i]), x) for i in range(len(independent))]
                qdot[r, index[dep]] = sum(g * qdot[r, index[nm]] for g, nm in zip(grad, independent))
                qddot[r, index[dep]] = sum(g * qddot[r, index[nm]] for g, nm in zip(grad, independent))


def opensim_kinematics(model: osim.Model, path: Path, table: Table, lowpass_hz: float,
                       held: tuple[str, ...] = ()) -> Kinematics:
    """Coordinates, speeds and accelerations as OpenSim's AnalyzeTool makes them for its analyses.

    The storage is padded by half its length and IIR low-pass filtered, converted to radians, and
    fitted with quintic GCV splines; speeds are the splines' derivatives at every (padded) row,
    accelerations the derivatives of quintic GCV splines through those speeds (the targets of
    OpenSim's StaticOptimization). Evaluated at the file's own rows.
    """
    names = tuple(c.getName() for c in model.getCoordinateSet())
    couplers = coupled_coordinates(model)
    sto = osim.Storage(str(path))
    if lowpass_hz and lowpass_hz > 0:
        sto.pad(sto.getSize() // 2)
        sto.lowpassIIR(float(lowpass_hz))
    if sto.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(sto)
    q_spline = osim.GCVSplineSet(5, sto)
    spline_of = {}
    for i in range(q_spline.getSize()):
        name = coordinate_label(q_spline.get(i).getName())
        if name is not None:
            spline_of[name] = q_spline.get(i)
    padded = osim.ArrayDouble()
    sto.getTimeColumn(padded)
    padded = np.array([padded.get(i) for i in range(padded.getSize())])
    free = [c for c in model.getCoordinateSet() if not c.get_locked() and c.getName() not in couplers]
    for c in free:
        if c.getName() not in spline_of and c.getName() not in held:
            raise PrepareError(f"{path}: no column for coordinate '{c.getName()}'")
    d0, d1 = osim.StdVectorInt([0]), osim.Vector(1, 0.0)

    def value(f, t, deriv=False):
        d1.set(0, float(t))
        return f.calcDerivative(d0, d1) if deriv else f.calcValue(d1)

    u_sto = osim.Storage()
    labels = osim.ArrayStr()
    labels.append("time")
    fitted = [c.getName() for c in free if c.getName() in spline_of]
    for name in fitted:
        labels.append(name)
    u_sto.setColumnLabels(labels)
    for t in padded:
        u_sto.append(float(t), osim.Vector([value(spline_of[nm], t, True) for nm in fitted]))
    u_spline = osim.GCVSplineSet(5, u_sto)
    n = table.time.size
    q, qdot, qddot = np.zeros((n, len(names))), np.zeros((n, len(names))), np.zeros((n, len(names)))
    for k, c in enumerate(model.getCoordinateSet()):
        nm = c.getName()
        if nm in couplers:
            continue
        if nm not in fitted:
            q[:, k] = c.getDefaultValue()
            continue
        q[:, k] = [value(spline_of[nm], t) for t in table.time]
        qdot[:, k] = [value(spline_of[nm], t, True) for t in table.time]
        qddot[:, k] = [value(u_spline.get(nm), t, True) for t in table.time]
    apply_couplers(couplers, names, q, qdot, qddot)
    return Kinematics(table.time.copy(), names, q, qdot, qddot)


def window_kinematics(spec: PrepareSpec, files: TrialFiles, model: osim.Model):
    """The coordinates table, the filtered kinematics and the rows of the analysis window."""
    kin_table = read_storage(files.coordinates)
    if spec.kinematics == "opensim":
        kin = opensim_kinematics(model, files.coordinates, kin_table, spec.ik_lowpass_hz, spec.skip_coordinates)
    else:
        kin = load_kinematics(model, kin_table, spec.ik_lowpass_hz, spec.skip_coordinates)
    rows = window_rows(kin.time, spec.start, spec.end, str(files.coordinates), spec.frame_stride)
    return kin_table, kin, rows
