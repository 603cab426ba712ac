"""Generalised forces the actuators must match, per frame of the window (N·m or N).

Either computed from the trial's own filtered kinematics (``compute_inverse_dynamics``, OpenSim's
InverseDynamicsSolver) or read from the dataset's ID file (``id_moments``). Coupled coordinates
(the patella) are projected onto their independent coordinates, as OpenSim's SO balances them.
"""
from __future__ import annotations

import numpy as np
import opensim as osim

from ..errors import PrepareError
from ..formats import Table
from .kinematics import Kinematics
from .model import BuiltModel
from .positioned import set_kinematics


def project_coupled(moments: np.ndarray, tau_dependent: np.ndarray, dependent: str, coupler, coordinates,
                    kin: Kinematics, rows: np.ndarray) -> None:
    """Add a dependent coordinate's generalised force to its independent coordinates, weighted by
    the coupler's derivative (the reduced-coordinate balance OpenSim's SO enforces). In place."""
    func, independent = coupler
    index = {nm: k for k, nm in enumerate(kin.names)}
    x = osim.Vector(len(independent), 0.0)
    for f, row in enumerate(rows):
        for i, nm in enumerate(independent):
            x.set(i, float(kin.q[row, index[nm]]))
        for i, nm in enumerate(independent):
            if nm in coordinates:
                moments[f, coordinates.index(nm)] += func.calcDerivative(osim.StdVectorInt([i]), x) * tau_dependent[f]


def id_column(model: osim.Model, coordinate: str) -> str:
    c = model.getCoordinateSet().get(coordinate)
    return f"{coordinate}_{'moment' if c.getMotionType() == 1 else 'force'}"  # 2: translational, 3: coupled


def speed_order(built: BuiltModel) -> list[str]:
    """Coordinate name of each entry of the state's generalised speeds (mobility order)."""
    s, cset = built.state, built.model.getCoordinateSet()
    saved = [c.getSpeedValue(s) for c in cset]
    order: list[str | None] = [None] * s.getNU()
    for c in cset:
        for other in cset:
            other.setSpeedValue(s, 0.0)
        c.setSpeedValue(s, 1.0)
        order[int(np.argmax(s.getU().to_numpy()))] = c.getName()
    for c, v in zip(cset, saved):
        c.setSpeedValue(s, v)
    return order


def compute_inverse_dynamics(built: BuiltModel, kin: Kinematics, rows: np.ndarray,
                             extra: tuple[str, ...] = ()) -> np.ndarray:
    """Generalised forces of the matched coordinates from the trial's own filtered kinematics.

    OpenSim's InverseDynamicsSolver with the external loads and gravity, muscles and reserves
    switched off, accelerations from the same filter and differences that set q and q-dot,
    so the moments the actuators match are consistent with the kinematics the reactions use.
    (OpenSim's InverseDynamicsTool fits GCV splines to the force-plate data; on the GC5 trials
    that rings near toe-off, by hundreds of N.m.)
    """
    model, s = built.model, built.state
    actuators = list(built.muscles) + list(built.reserves)
    for act in actuators:
        act.setAppliesForce(s, False)
    try:
        order = speed_order(built)
        index = {n: k for k, n in enumerate(kin.names)}
        solver = osim.InverseDynamicsSolver(model)
        wanted = tuple(built.coordinates) + tuple(extra)
        out = np.zeros((rows.size, len(wanted)))
        pick = [order.index(c) for c in wanted]
        locked = {c.getName() for c in model.getCoordinateSet() if c.get_locked()}
        for f, row in enumerate(rows):
            set_kinematics(built, kin, int(row))
            udot = osim.Vector(len(order), 0.0)
            for k, name in enumerate(order):
                if name not in locked:
                    udot.set(k, float(kin.qddot[row, index[name]]))
            tau = solver.solve(s, udot).to_numpy()
            out[f] = tau[pick]
    finally:
        for act in actuators:
            act.setAppliesForce(s, True)
    return out


def id_moments(model: osim.Model, table: Table, coordinates, frame_time: np.ndarray) -> np.ndarray:
    if frame_time[0] < table.time[0] - 1e-9 or frame_time[-1] > table.time[-1] + 1e-9:
        raise PrepareError(f"inverse dynamics in {table.source} ({table.time[0]:.4f}-{table.time[-1]:.4f} s) "
                           f"does not cover the window {frame_time[0]:.4f}-{frame_time[-1]:.4f} s")
    out = np.zeros((frame_time.size, len(coordinates)))
    for k, c in enumerate(coordinates):
        label = id_column(model, c)
        if not table.has(label):
            raise PrepareError(f"{table.source}: no column '{label}' for matched coordinate '{c}'")
        out[:, k] = np.interp(frame_time, table.time, table.column(label))
    if not np.all(np.isfinite(out)):
        raise PrepareError(f"{table.source}: NaN inverse-dynamics values inside the window")
    return out
