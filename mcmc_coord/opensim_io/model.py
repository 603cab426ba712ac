"""Build the OpenSim model a static-optimisation run needs, from a trial's files and settings.

What changes relative to the model file, and why:
- every non-muscle actuator of the file is removed (the reference implementation deletes the
  lumbar coordinate actuators) and one reserve ``CoordinateActuator`` is appended per matched
  coordinate, so the actuator set is exactly muscles + reserves;
- with ``contralateral = "actuators"`` the contralateral leg's muscles are removed; its
  coordinates are then driven by strong reserves (the published Monte Carlo runs);
- with ``tendon = "rigid"`` every muscle ignores tendon compliance;
- the trial's ground reaction forces are attached as ``ExternalForce`` objects.

Reserve strengths (optimal forces) come from the configuration (``[reserves]``) or, with
``reserves.actuators``, from an OpenSim actuator file (a ForceSet XML of CoordinateActuators, as
OpenSim's tools take it): a coordinate with a CoordinateActuator in the file gets that optimal
force. A muscle-crossed coordinate the file lacks gets the configured strength
(``reserves.actuators_missing = "default"``) or is an error (``"error"``); pelvis, lumbar and
coordinates no muscle crosses always take ``residual_strength`` when the file has no
CoordinateActuator for them (the file's Point/TorqueActuator residuals act on the same fully
determined pelvis degrees of freedom, so they cannot change any muscle force).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim

from ..errors import ModelSetupError
from ..formats import DataFileError
from ..specs import ExternalForceSpec, PrepareSpec, TrialFiles
from . import quiet_requested


def quiet_opensim() -> None:
    """OpenSim's log at "error" unless its user chose another level than OpenSim's default
    ("info", which prints every step of loading and posing a model). The entry points call it
    through ``opensim_io.quiet_opensim`` (the command line without ``-v``, the API's functions
    that prepare), which defers it until OpenSim is loaded; importing the package sets nothing. (A level set and later restored would print OpenSim's "Set log level" line.)"""
    if osim.Logger.getLevelString() == "Info":
        osim.Logger.setLevelString("error")


if quiet_requested():  # an entry point asked before OpenSim was loaded (opensim_io.quiet_opensim)
    quiet_opensim()


RESIDUAL_PREFIXES = ("pelvis_", "lumbar_")


@dataclass
class BuiltModel:
    model: osim.Model
    state: osim.State
    muscles: list  # osim.Muscle, in force-set order
    muscle_names: tuple[str, ...]
    coordinates: tuple[str, ...]  # matched (reserve) coordinates
    reserve_strength: np.ndarray
    reserves: list  # osim.CoordinateActuator, aligned with coordinates
    crossing: np.ndarray  # (muscles, coordinates) bool: muscle can have a moment arm
    external_forces: tuple[ExternalForceSpec, ...]
    grf_source: osim.Storage  # the external forces hold a reference to it: keep it alive


def read_actuator_file(path: Path) -> dict[str, float]:
    """Coordinate -> optimal force (N.m or N per unit control) of every CoordinateActuator of an
    OpenSim ForceSet XML. Other actuators (Point/TorqueActuator residuals) are not reserves of a
    coordinate and are left out."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DataFileError(f"{path}: cannot read actuator (ForceSet) XML ({exc})") from None
    out = {}
    for node in root.iter("CoordinateActuator"):
        coord = (node.findtext("coordinate") or "").strip()
        force = (node.findtext("optimal_force") or "").strip()
        if not coord:
            continue
        try:
            value = float(force)
        except ValueError:
            raise DataFileError(f"{path}: CoordinateActuator {node.get('name')!r} has no numeric optimal_force") from None
        if not (np.isfinite(value) and value > 0):
            raise DataFileError(f"{path}: CoordinateActuator {node.get('name')!r} optimal_force must be positive")
        out[coord] = value
    if not out:
        raise DataFileError(f"{path}: no CoordinateActuator entries (expected an OpenSim ForceSet of reserves)")
    return out


def reserve_strengths(spec: PrepareSpec, coordinates: tuple[str, ...], crossing: np.ndarray,
                      from_file: dict[str, float] | None, source: Path | None = None) -> np.ndarray:
    """Optimal force of each coordinate's reserve: the actuator file's (``source``) where it has
    one, else the configured strength (see the module docstring for coordinates the file lacks)."""
    contra = spec.contralateral_leg
    out, missing = [], []
    for k, name in enumerate(coordinates):
        residual = name.startswith(RESIDUAL_PREFIXES) or not crossing[:, k].any()
        if from_file is not None and name in from_file:
            out.append(from_file[name])
            continue
        if from_file is not None and not residual:
            missing.append(name)
        if residual:
            contralateral = name.endswith("_" + contra) and spec.contralateral == "actuators"
            out.append(spec.contralateral_strength if contralateral else spec.residual_strength)
        else:
            out.append(spec.ipsilateral_strength)
    if missing and spec.actuators_missing == "error":
        named = f" ({source})" if source is not None else ""
        raise ModelSetupError(f"reserves.actuators{named} has no CoordinateActuator for "
                              f"muscle-crossed coordinate(s) {', '.join(missing)} (reserves.actuators_missing = "
                              "'error'; 'default' gives them the configured strength)")
    return np.asarray(out, dtype=float)


def coupled_coordinates(model: osim.Model) -> dict[str, tuple[osim.Function, tuple[str, ...]]]:
    """Dependent coordinate -> (coupler function, independent coordinates)."""
    out = {}
    for i in range(model.getConstraintSet().getSize()):
        con = osim.CoordinateCouplerConstraint.safeDownCast(model.getConstraintSet().get(i))
        if con is None or not con.get_isEnforced():
            continue
        names = con.getIndependentCoordinateNames()
        out[con.getDependentCoordinateName()] = (con.getFunction(), tuple(names.get(k) for k in range(names.getSize())))
    return out


def matched_coordinates(model: osim.Model, skip: tuple[str, ...]) -> tuple[str, ...]:
    """Coordinates whose inverse-dynamics moment the actuators must match."""
    names = [c.getName() for c in model.getCoordinateSet()]
    unknown = [s for s in skip if s not in names]
    if unknown:
        raise ModelSetupError(f"model.skip_coordinates names unknown coordinate(s): {', '.join(unknown)}")
    dependent = coupled_coordinates(model)
    out = []
    for c in model.getCoordinateSet():
        name = c.getName()
        if c.get_locked() or c.get_prescribed() or name in dependent or name in skip:
            continue
        out.append(name)
    return tuple(out)


def _body_chain(model: osim.Model) -> dict[str, tuple[str, str]]:
    """child body -> (joint name, parent body)."""
    chain = {}
    for joint in model.getJointSet():
        chain[joint.getChildFrame().findBaseFrame().getName()] = (
            joint.getName(), joint.getParentFrame().findBaseFrame().getName())
    return chain


def _joints_between(chain, bodies: set[str]) -> set[str]:
    """Joints on the tree paths connecting all the given bodies."""
    def ancestors(body):
        out = [body]
        while body in chain:
            body = chain[body][1]
            out.append(body)
        return out
    paths = [ancestors(b) for b in bodies]
    common = set(paths[0]).intersection(*map(set, paths[1:])) if paths else set()
    joints = set()
    for path in paths:
        for body in path:
            if body in common:
                break
            joints.add(chain[body][0])
    return joints


def crossing_matrix(model: osim.Model, muscles, coordinates: tuple[str, ...]) -> np.ndarray:
    """Which muscle can have a moment arm about which coordinate, from the model's topology.

    A muscle spans the joints between the bodies its path points sit on; coordinates coupled
    to those (the patella's) pull in their independent coordinates; moving path points add the
    coordinates that move them. Only these pairs are sent to ``computeMomentArm``.
    """
    chain = _body_chain(model)
    joint_coords = {}
    for joint in model.getJointSet():
        joint_coords[joint.getName()] = {joint.get_coordinates(i).getName() for i in range(joint.numCoordinates())}
    couplers = coupled_coordinates(model)
    index = {c: k for k, c in enumerate(coordinates)}
    out = np.zeros((len(muscles), len(coordinates)), dtype=bool)
    for m, muscle in enumerate(muscles):
        path = osim.GeometryPath.safeDownCast(muscle.getPath()) if hasattr(muscle, "getPath") else None
        if path is None:
            out[m, :] = True  # unknown path type: let the moment arms decide
            continue
        points = path.getPathPointSet()
        bodies, coords = set(), set()
        for p in range(points.getSize()):
            point = points.get(p)
            bodies.add(point.getParentFrame().findBaseFrame().getName())
            moving = osim.MovingPathPoint.safeDownCast(point)
            if moving is not None:
                for getter in ("getXCoordinate", "getYCoordinate", "getZCoordinate"):
                    try:
                        coords.add(getattr(moving, getter)().getName())
                    except Exception:  # noqa: BLE001 - an unset axis coordinate
                        pass
            conditional = osim.ConditionalPathPoint.safeDownCast(point)
            if conditional is not None:
                coords.add(conditional.getCoordinate().getName())
        for joint in _joints_between(chain, bodies):
            coords |= joint_coords[joint]
        for dep, (_, independent) in couplers.items():
            if dep in coords:
                coords |= set(independent)
        for c in coords:
            if c in index:
                out[m, index[c]] = True
    return out


def external_force(spec: ExternalForceSpec) -> osim.ExternalForce:
    ef = osim.ExternalForce()
    ef.setName(spec.name)
    ef.set_applied_to_body(spec.applied_to_body)
    ef.set_force_expressed_in_body(spec.force_expressed_in_body)
    ef.set_point_expressed_in_body(spec.point_expressed_in_body)
    ef.set_force_identifier(spec.force_identifier)
    ef.set_point_identifier(spec.point_identifier)
    if spec.torque_identifier:
        ef.set_torque_identifier(spec.torque_identifier)
    return ef


def build_model(spec: PrepareSpec, files: TrialFiles, external_forces=(),
                strength: dict[str, float] | None = None) -> BuiltModel:
    """The model of ``files.model`` with the reserves (optimal forces from ``files.actuators`` when
    given) and ``external_forces`` attached (none: a tool that applies its own ground reactions);
    ``strength``: factors on named muscles' max isometric force (a model carrying an effect)."""
    model_path, grf_path, actuators = files.model, files.grf, files.actuators
    if not model_path.is_file():
        raise DataFileError(f"model file not found: {model_path}")
    model = osim.Model(str(model_path))
    model.finalizeConnections()
    contra = spec.contralateral_leg
    forces = model.updForceSet()

    to_remove = []
    for i in range(forces.getSize()):
        f = forces.get(i)
        is_muscle = osim.Muscle.safeDownCast(f) is not None
        if is_muscle:
            if spec.contralateral == "actuators" and f.getName().endswith("_" + contra):
                to_remove.append(f.getName())
        elif osim.Actuator.safeDownCast(f) is not None:
            to_remove.append(f.getName())
        else:
            raise ModelSetupError(
                f"{model_path.name}: force '{f.getName()}' ({f.getConcreteClassName()}) is neither a muscle "
                "nor an actuator; passive force elements are not supported by the static-optimisation map")
    for name in to_remove:
        forces.remove(forces.getIndex(name))

    muscles = [model.getMuscles().get(i) for i in range(model.getMuscles().getSize())]
    for name, factor in (strength or {}).items():
        mu = model.getMuscles().get(name)
        mu.setMaxIsometricForce(mu.getMaxIsometricForce() * float(factor))
    if not muscles:
        raise ModelSetupError(f"{model_path.name}: no muscles left in the model")
    if spec.tendon == "rigid":
        for mu in muscles:
            mu.set_ignore_tendon_compliance(True)

    coordinates = matched_coordinates(model, spec.skip_coordinates)
    crossing = crossing_matrix(model, muscles, coordinates)
    strength = reserve_strengths(spec, coordinates, crossing, read_actuator_file(actuators) if actuators else None,
                                 actuators)
    reserves = []
    for name, s in zip(coordinates, strength):
        act = osim.CoordinateActuator(name)
        act.setName(f"{name}_reserve")
        act.setOptimalForce(float(s))
        act.setMinControl(-np.inf)
        act.setMaxControl(np.inf)
        model.addForce(act)
        reserves.append(act)

    source = osim.Storage(str(grf_path))
    bodies = {model.getBodySet().get(i).getName() for i in range(model.getBodySet().getSize())} | {"ground"}
    for force in external_forces:
        for body in (force.applied_to_body, force.force_expressed_in_body, force.point_expressed_in_body):
            if body not in bodies:
                raise ModelSetupError(f"external force '{force.name}' names unknown body '{body}'")
        ef = external_force(force)
        ef.setDataSource(source)
        model.addForce(ef)

    try:
        state = model.initSystem()
    except RuntimeError as exc:
        raise ModelSetupError(f"{model_path.name}: OpenSim could not initialise the model: {exc}") from None
    muscles = [model.getMuscles().get(i) for i in range(model.getMuscles().getSize())]
    reserves = [osim.CoordinateActuator.safeDownCast(model.getForceSet().get(f"{c}_reserve")) for c in coordinates]
    return BuiltModel(model, state, muscles, tuple(m.getName() for m in muscles), coordinates,
                      np.asarray(strength, dtype=float), reserves, crossing, tuple(external_forces), source)
