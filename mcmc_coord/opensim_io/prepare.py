"""``prepare``: run OpenSim once per trial and keep what the solver needs as plain arrays.

Per frame of the analysis window it extracts
- the moment arms of every muscle about every matched coordinate it can cross
  (``computeMomentArm``; it already includes the patella coupler);
- equilibrium tables over activation: OpenSim equilibrates each compliant muscle at a grid of
  activations, and the active force capacity, passive force and tendon force are kept per grid
  point. A muscle's equilibrium depends on its own activation only, so the solver can later
  reproduce the reference procedure (equilibrate at the previous frame's activation, freeze)
  for any weight vector by interpolation, without OpenSim in the loop;
- the inverse-dynamics moments of the matched coordinates;
- the affine map from actuator forces to joint reaction loads: reactions are computed with every
  actuator's force overridden, once at zero (base) and once per actuator at one unit. For fixed
  kinematics the reaction is exactly affine in those forces.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim
from scipy.signal import butter, filtfilt

from .. import __version__
from ..config import RunConfig, stable_hash
from ..datasets import data_path, dataset_dir, ensure_inside, file_sha256
from ..errors import PrepareError
from ..formats import DataFileError, Table, read_storage
from ..trial import FORMAT_VERSION, PreparedTrial, PreparedTrialError
from . import coupled
from .model import (BuiltModel, ModelSetupError, build_model, coupled_coordinates, external_force,
                    read_external_loads)

DEFAULT_JOINTS = ("hip", "walker_knee", "knee", "patellofemoral", "ankle")



@dataclass
class Kinematics:
    time: np.ndarray
    names: tuple[str, ...]
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray


@dataclass
class TrialFiles:
    model: Path
    coordinates: Path
    grf: Path
    external_loads: Path | None
    inverse_dynamics: Path | None
    emg: Path | None
    actuators: Path | None = None  # reserves.actuators (an OpenSim ForceSet XML)

    def hashes(self) -> dict[str, str]:
        return {k: file_sha256(v) for k, v in vars(self).items() if v is not None}


def resolve_files(cfg: RunConfig, root: Path | None = None) -> TrialFiles:
    t = cfg.trial
    base = Path(root) / t.dataset if root else dataset_dir(t.dataset)

    def need(rel: str, what: str) -> Path:
        path = data_path(base, rel, f"trial.{what}")
        if not path.is_file():
            raise PrepareError(f"{what} file not found: {path} (trial.{what} = {rel!r})")
        return path

    ext = need(t.external_loads, "external_loads") if t.external_loads else None
    grf_rel = t.grf
    if not grf_rel and ext is not None:
        grf_rel = str(Path(t.external_loads).parent / read_external_loads(ext)[1])
    return TrialFiles(
        model=need(t.model, "model"),
        coordinates=need(t.coordinates, "coordinates"),
        grf=need(grf_rel, "grf"),
        external_loads=ext,
        inverse_dynamics=None if t.inverse_dynamics == "compute" else need(t.inverse_dynamics, "inverse_dynamics"),
        emg=need(t.emg, "emg") if t.emg else None,
        actuators=_need_actuators(cfg, base),
    )


def _need_actuators(cfg: RunConfig, base: Path) -> Path | None:
    rel = cfg.reserves.actuators
    if not rel:
        return None
    path = data_path(base, rel, "reserves.actuators")
    if not path.is_file():
        raise PrepareError(f"actuator file not found: {path} (reserves.actuators = {rel!r})")
    return path


# --- kinematics ------------------------------------------------------------------------------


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


# --- inverse dynamics ------------------------------------------------------------------------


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


def write_loads_xml(specs, grf: Path, path: Path) -> None:
    """An OpenSim ExternalLoads XML for the given forces, with an absolute data file path."""
    loads = osim.ExternalLoads()
    for spec in specs:
        loads.cloneAndAppend(external_force(spec))
    loads.setDataFileName(str(Path(grf).resolve()))
    loads.printToXML(str(path))


def external_force_specs(cfg: RunConfig, files: TrialFiles):
    if files.external_loads is not None:
        return read_external_loads(files.external_loads)[0]
    return cfg.trial.external_forces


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


def check_external_forces(table: Table, specs) -> None:
    """Every external force must find its x/y/z columns (OpenSim's own message is cryptic)."""
    for spec in specs:
        for what, prefix in (("force", spec.force_identifier), ("point", spec.point_identifier),
                             ("torque", spec.torque_identifier)):
            if what == "torque" and not prefix:
                continue
            missing = [prefix + a for a in "xyz" if not table.has(prefix + a)]
            if missing:
                raise PrepareError(f"{table.source}: external force '{spec.name}' needs {what} column(s) "
                                   f"{', '.join(missing)}, which the file lacks")


def grf_vertical(table: Table, specs, frame_time: np.ndarray) -> np.ndarray:
    """Vertical GRF (ground y) under the left and right foot at the frame times."""
    out = np.zeros((frame_time.size, 2))
    for spec in specs:
        body = spec.applied_to_body
        side = 0 if body.endswith("_l") else 1 if body.endswith("_r") else None
        if side is None:
            continue
        label = spec.force_identifier + "y"
        if not table.has(label):
            raise PrepareError(f"{table.source}: no column '{label}' for external force '{spec.name}'")
        out[:, side] += np.interp(frame_time, table.time, table.column(label))
    return out


# --- per-frame extraction --------------------------------------------------------------------


def activation_grid(n: int, low: float) -> np.ndarray:
    """Denser at low activations, where gait spends most of its time."""
    u = np.linspace(0.0, 1.0, n)
    return low + (1.0 - low) * u ** 1.6


def reaction_joints(model: osim.Model, cfg: RunConfig) -> tuple[str, ...]:
    names = [j.getName() for j in model.getJointSet()]
    if cfg.reactions.joints:
        unknown = [j for j in cfg.reactions.joints if j not in names]
        if unknown:
            raise PrepareError(f"reactions.joints names unknown joint(s): {', '.join(unknown)} "
                               f"(model joints: {', '.join(names)})")
        return tuple(cfg.reactions.joints)
    return tuple(f"{base}_{side}" for side in ("l", "r") for base in DEFAULT_JOINTS if f"{base}_{side}" in names)


def set_kinematics(built: BuiltModel, kin: Kinematics, row: int) -> None:
    s = built.state
    s.setTime(float(kin.time[row]))
    cset = built.model.getCoordinateSet()
    for k, name in enumerate(kin.names):
        c = cset.get(name)
        if c.get_locked():
            continue
        c.setValue(s, float(kin.q[row, k]), False)  # no assembly: IK already satisfies the model
        c.setSpeedValue(s, float(kin.qdot[row, k]))
    built.model.realizeVelocity(s)


def _rotation(frame, state) -> np.ndarray:
    m = frame.getTransformInGround(state).R().asMat33()
    return np.array([[m.get(i, j) for j in range(3)] for i in range(3)])


class ReactionProbe:
    """Joint reactions with every actuator's force overridden."""

    def __init__(self, built: BuiltModel, joint_names, on: str, expressed_in: str):
        self.built = built
        model = built.model
        self.actuators = [osim.ScalarActuator.safeDownCast(a) for a in built.muscles + built.reserves]
        self.joints = [model.getJointSet().get(j) for j in joint_names]
        self.on_child = on == "child"
        self.expressed_in = expressed_in

    def _frames(self, joint):
        if self.expressed_in == "ground":
            return None
        frame = joint.getChildFrame() if self.expressed_in == "child" else joint.getParentFrame()
        return frame.findBaseFrame()

    def override(self, enabled: bool) -> None:
        for act in self.actuators:
            act.overrideActuation(self.built.state, enabled)

    def reactions(self, forces: np.ndarray) -> np.ndarray:
        s = self.built.state
        for act, f in zip(self.actuators, forces):
            act.setOverrideActuation(s, float(f))
        self.built.model.realizeAcceleration(s)
        out = np.zeros((len(self.joints), 6))
        for i, joint in enumerate(self.joints):
            sv = joint.calcReactionOnChildExpressedInGround(s) if self.on_child else joint.calcReactionOnParentExpressedInGround(s)
            moment, force = sv.get(0).to_numpy(), sv.get(1).to_numpy()
            frame = self._frames(joint)
            if frame is not None:
                R = _rotation(frame, s)
                moment, force = R.T @ moment, R.T @ force
            out[i, :3], out[i, 3:] = moment, force
        return out

    def affine_map(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.actuators)
        base = self.reactions(np.zeros(n))
        columns = np.zeros(base.shape + (n,))
        unit = np.zeros(n)
        for a in range(n):
            unit[a] = 1.0
            columns[..., a] = self.reactions(unit) - base
            unit[a] = 0.0
        return base, columns


def muscle_forces(mu, s) -> tuple[float, float, float]:
    """Active capacity (force per unit activation along the tendon), passive force along the
    tendon and tendon force of an equilibrated muscle."""
    cos_alpha = mu.getCosPennationAngle(s)
    cap = mu.getActiveForceLengthMultiplier(s) * mu.getForceVelocityMultiplier(s) * mu.getMaxIsometricForce() * cos_alpha
    return cap, max(mu.getPassiveFiberForce(s), 0.0) * cos_alpha, mu.getTendonForce(s)


def equilibrium_tables(built: BuiltModel, grid: np.ndarray, muscles: list | None = None):
    """Active capacity, passive force and tendon force of every muscle at each grid activation.

    ``muscles``: some Millard muscles only, each equilibrated on its own (a muscle's equilibrium
    depends on its own state only): the same values at a fraction of the model-wide cost.
    """
    s, model = built.state, built.model
    chosen = built.muscles if muscles is None else muscles
    out = np.zeros((3, grid.size, len(chosen)))
    for g, a in enumerate(grid):
        for mu in chosen:
            mu.setActivation(s, float(a))
            if muscles is not None:
                mu.computeInitialFiberEquilibrium(s)
        if muscles is None:
            model.equilibrateMuscles(s)
            model.realizeDynamics(s)
        else:
            model.realizeVelocity(s)
        for m, mu in enumerate(chosen):
            out[:, g, m] = muscle_forces(mu, s)
    return out[0], out[1], out[2]


def _opensim_so_tables(built: BuiltModel, grid: np.ndarray):
    """OpenSim StaticOptimization's force per unit activation (rigid tendon, its pennation
    projection, no passive force), constant in activation: tabulated at the grid's two ends."""
    s = built.state
    f1 = np.array([mu.calcInextensibleTendonActiveFiberForce(s, 1.0) for mu in built.muscles])
    cap = np.tile(f1, (grid.size, 1))
    return cap, np.zeros_like(cap), grid[:, None] * cap


def _moment_arms(built: BuiltModel, pairs: str) -> np.ndarray:
    s = built.state
    cset = built.model.getCoordinateSet()
    coords = [cset.get(c) for c in built.coordinates]
    out = np.zeros(built.crossing.shape)
    mask = built.crossing if pairs == "crossing" else np.ones_like(built.crossing)
    for m, c in zip(*np.nonzero(mask)):
        out[m, c] = built.muscles[m].computeMomentArm(s, coords[c])
    return out


def window_kinematics(cfg: RunConfig, files: TrialFiles, model: osim.Model):
    """The coordinates table, the filtered kinematics and the rows of the analysis window."""
    kin_table = read_storage(files.coordinates)
    if cfg.model.kinematics == "opensim":
        kin = opensim_kinematics(model, files.coordinates, kin_table, cfg.trial.ik_lowpass_hz, cfg.model.skip_coordinates)
    else:
        kin = load_kinematics(model, kin_table, cfg.trial.ik_lowpass_hz, cfg.model.skip_coordinates)
    rows = window_rows(kin.time, cfg.trial.start, cfg.trial.end, str(files.coordinates), cfg.trial.frame_stride)
    return kin_table, kin, rows


def extract(cfg: RunConfig, files: TrialFiles, log=None) -> PreparedTrial:
    """Run OpenSim over the trial window. Pure extraction: nothing is written."""
    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    specs = external_force_specs(cfg, files)
    grf_table = read_storage(files.grf)
    check_external_forces(grf_table, specs)
    try:
        built = build_model(cfg, files.model, files.grf, specs, actuators=files.actuators)
    except (ModelSetupError, DataFileError) as exc:
        raise PrepareError(str(exc)) from None
    model = built.model
    kin_table, kin, rows = window_kinematics(cfg, files, model)
    warnings = [p.message(files.coordinates.name) for p in coupled.check(model, kin_table)]
    for w in warnings:
        log(f"warning: {w}")
    frame_time = kin.time[rows]
    couplers = coupled_coordinates(model)
    dependent = tuple(couplers) if cfg.model.coupled == "project" else ()
    if files.inverse_dynamics is None:
        everything = compute_inverse_dynamics(built, kin, rows, dependent)
    else:
        everything = id_moments(model, read_storage(files.inverse_dynamics), built.coordinates + dependent, frame_time)
    moments = everything[:, : len(built.coordinates)]
    for k, dep in enumerate(dependent):
        project_coupled(moments, everything[:, len(built.coordinates) + k], dep, couplers[dep], built.coordinates,
                        kin, rows)
    if frame_time[0] < grf_table.time[0] - 1e-9 or frame_time[-1] > grf_table.time[-1] + 1e-9:
        raise PrepareError(f"GRF data in {files.grf} does not cover the window")
    grf = grf_vertical(grf_table, specs, frame_time)

    joints = reaction_joints(model, cfg)
    probe = ReactionProbe(built, joints, cfg.reactions.on, cfg.reactions.expressed_in)
    min_act = np.array([osim.Millard2012EquilibriumMuscle.safeDownCast(mu).get_minimum_activation()
                        if osim.Millard2012EquilibriumMuscle.safeDownCast(mu) else 0.0 for mu in built.muscles])
    low = float(max(min_act.min(), 1e-3))
    so_model = cfg.model.muscle_model == "opensim_so"
    grid = (activation_grid(cfg.model.activation_grid, low) if cfg.model.tendon == "compliant" and not so_model
            else np.array([low, 1.0]))
    F, M, C, J = rows.size, len(built.muscles), len(built.coordinates), len(joints)
    arrays = {
        "moment_arms": np.zeros((F, M, C)), "active_capacity": np.zeros((F, grid.size, M)),
        "passive_force": np.zeros((F, grid.size, M)), "tendon_force": np.zeros((F, grid.size, M)),
        "reaction_base": np.zeros((F, J, 6)), "reaction_map": np.zeros((F, J, 6, M + C)),
    }
    for f, row in enumerate(rows):
        set_kinematics(built, kin, int(row))
        arrays["moment_arms"][f] = _moment_arms(built, cfg.model.moment_arms)
        try:
            cap, passive, tendon = _opensim_so_tables(built, grid) if so_model else equilibrium_tables(built, grid)
        except RuntimeError as exc:
            raise PrepareError(f"muscle equilibrium failed at t={frame_time[f]:.4f} s: {exc}") from None
        arrays["active_capacity"][f], arrays["passive_force"][f], arrays["tendon_force"][f] = cap, passive, tendon
        probe.override(True)
        arrays["reaction_base"][f], arrays["reaction_map"][f] = probe.affine_map()
        probe.override(False)
        log(f"prepare {cfg.trial.name}: frame {f + 1}/{F}")
    gravity = np.linalg.norm(model.getGravity().to_numpy())
    mass = cfg.trial.body_mass_kg or model.getTotalMass(built.state)
    meta = {
        "config": cfg.prepare_key(),
        "input_sha256": files.hashes(),
        "versions": versions(),
        "external_forces": [vars(s) for s in specs],
        "frame_rows": [int(rows[0]), int(rows[-1])],
        "coordinates_span_s": [float(kin.time[0]), float(kin.time[-1])],
        "ik_rate_hz": kin_table.rate_hz(),
        "prepare_seconds": round(time.perf_counter() - t0, 2),
        "crossing": built.crossing.tolist(),
        "muscle_tendon_rigid": [bool(mu.get_ignore_tendon_compliance()) for mu in built.muscles],
        "coordinate_motion": {c: model.getCoordinateSet().get(c).getMotionType() for c in built.coordinates},
        "reserve_strength": dict(zip(built.coordinates, built.reserve_strength.tolist())),
        # inputs OpenSim's own tools would misread (this extraction is not affected): see opensim_io.coupled
        "warnings": warnings,
    }
    all_names = kin.names
    return PreparedTrial(
        name=cfg.trial.name, muscles=built.muscle_names, coordinates=built.coordinates,
        all_coordinates=all_names, joints=joints, leg=cfg.trial.leg, body_weight_n=float(mass * gravity),
        tendon="rigid" if so_model else cfg.model.tendon, initial_activation=cfg.model.initial_activation,
        time=frame_time, q=kin.q[rows], qdot=kin.qdot[rows], id_moments=moments,
        activation_grid=grid, max_isometric_force=np.array([mu.getMaxIsometricForce() for mu in built.muscles]),
        min_activation=min_act, reserve_strength=built.reserve_strength, grf_vertical=grf, meta=meta, **arrays,
    )


def versions() -> dict[str, str]:
    import scipy

    return {"mcmc_coord": __version__, "opensim": osim.GetVersion(), "numpy": np.__version__,
            "scipy": scipy.__version__, "python": sys.version.split()[0], "trial_format": str(FORMAT_VERSION),
            "extraction_code": _code_digest()}


EXTRACTION_FILES = ("__init__.py", "coupled.py", "lengths.py", "model.py", "prepare.py")


def _code_digest() -> str:
    """Hash of the extraction code, so a changed extraction never reuses an old cache entry. The
    yardstick and withheld-data modules (reference_tools.py, withheld.py) do not extract, so they
    are left out: editing them must not invalidate every prepared trial."""
    import hashlib

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in [here / n for n in EXTRACTION_FILES] + [here.parent / "trial.py", here.parent / "formats.py"]:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    return Path(os.environ.get("MCMC_COORD_CACHE", Path.cwd() / "cache"))


def prepare(cfg: RunConfig, cache: Path | None = None, force: bool = False, log=None,
            data_root: Path | None = None) -> tuple[PreparedTrial, Path]:
    """The prepared trial for ``cfg``: from the cache when the inputs are unchanged, else OpenSim.

    The cache key covers the prepare-relevant configuration, the SHA-256 of every input file and
    the versions of OpenSim and of this package, so any change triggers a new extraction.
    """
    log = log or (lambda msg: None)
    files = resolve_files(cfg, data_root)
    key = stable_hash({"config": cfg.prepare_key(), "inputs": files.hashes(), "versions": versions()})
    folder = Path(cache or cache_root()) / "prepared" / f"{cfg.trial.dataset}-{cfg.trial.name}-{key[:16]}"
    ensure_inside(Path(cache or cache_root()) / "prepared", folder, "trial name")  # it may be rmtree'd below
    if not force and (folder / "trial.json").is_file():
        try:
            trial = PreparedTrial.load(folder)
            for w in trial.meta.get("warnings", []):  # said again on every use, not only when extracted
                log(f"warning: {w}")
            return trial, folder
        except PreparedTrialError as exc:
            log(f"cached trial unusable ({exc}); preparing again")
    trial = extract(cfg, files, log)
    trial.meta["cache_key"] = key
    tmp = folder.with_name(folder.name + ".partial")
    trial.save(tmp)
    if folder.exists():
        import shutil

        shutil.rmtree(folder)
    tmp.rename(folder)
    (folder / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1, default=str))
    return trial, folder
