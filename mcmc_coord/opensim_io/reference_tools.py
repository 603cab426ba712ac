"""OpenSim's own tools as yardsticks: JointReaction on given forces, direct muscle equilibria.

Tests compare the fast code against these; they are never used in a run's hot loop.
"""
from __future__ import annotations

import re
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim

from ..formats import Table, read_storage, write_storage
from ..specs import PrepareSpec, TrialFiles
from . import coupled
from .inputs import external_force_specs, write_loads_xml
from .model import build_model
from .muscle_tables import muscle_forces
from .positioned import PositionedModel


class TrialModel(PositionedModel):
    """The run's OpenSim model positioned at the prepared trial's frames, with OpenSim's own
    analyses (muscle equilibrium, JointReaction) as yardsticks."""

    def equilibrium(self, frame: int, activations: np.ndarray) -> dict[str, np.ndarray]:
        """OpenSim's equilibrium at the given per-muscle activations, read muscle by muscle."""
        self.set_frame(frame)
        s = self.built.state
        for mu, a in zip(self.built.muscles, activations):
            mu.setActivation(s, float(a))
        self.built.model.equilibrateMuscles(s)
        self.built.model.realizeDynamics(s)
        cap, passive, tendon = np.array([muscle_forces(mu, s) for mu in self.built.muscles]).T
        return {"capacity": cap, "passive": passive, "tendon": tendon}

    def joint_reaction_analysis(self, actuator_forces: np.ndarray, joints, frames=None) -> Table:
        """OpenSim's JointReaction analysis with its forces file (F, M + C) and our kinematics.

        The analysis reads every actuator's force from the file, overrides it, realises the
        accelerations and reports the reactions on child, in child frame.
        """
        frames = np.arange(self.rows.size) if frames is None else np.asarray(frames)
        times = self.kin.time[self.rows[frames]]
        with tempfile.TemporaryDirectory(prefix="mcmc_coord_jr_") as tmp:
            forces_file = Path(tmp) / "forces.sto"
            write_storage(forces_file, times, self.actuator_names, actuator_forces, name="forces")
            model, s = self.built.model, self.built.state
            jr = osim.JointReaction()
            jr.setName("JointRxn")
            names = osim.ArrayStr()
            for j in joints:
                names.append(j)
            jr.setJointNames(names)
            on, frame = osim.ArrayStr(), osim.ArrayStr()
            on.append(self.spec.reactions_on)
            frame.append(self.spec.reactions_expressed_in)
            jr.setOnBody(on)
            jr.setInFrame(frame)
            jr.setForcesFileName(str(forces_file))
            jr.setModel(model)
            for k, f in enumerate(frames):
                self.set_frame(int(f))
                if k == 0:
                    jr.begin(s)
                else:
                    jr.step(s, k)
            jr.printResults("jr", tmp)
            result = next(Path(tmp).glob("jr_JointRxn_ReactionLoads.sto"))
            return read_storage(result)


@dataclass
class ToolRun:
    """Files and facts of one OpenSim StaticOptimization + JointReaction run."""

    activation: Path
    force: Path
    reaction: Path
    coordinates: Path  # the coordinates file the tool was given
    failed_times: tuple[float, ...]  # frames where IPOPT reported no solution (s)
    seconds: float

    def __getitem__(self, key: str) -> Path:  # the old dict interface: out["reaction"]
        return getattr(self, key)


FAILED = re.compile(r"could not find a solution at time = ([-+\d.eE]+)")


def tool_coordinates(files: TrialFiles, out_dir: Path, model: osim.Model, clean: bool = True) -> Path:
    """The coordinates file to give OpenSim's tools: a cleaned copy (``coupled.write_clean``:
    rotational and coupler-dependent columns in radians, dependent columns from their coupler)
    unless ``clean=False`` (the file as it is, e.g. to show what OpenSim does with it)."""
    if not clean:
        return files.coordinates
    return coupled.write_clean(model, read_storage(files.coordinates), Path(out_dir) / "coordinates_clean.sto")


def _external_loads_file(spec: PrepareSpec, files: TrialFiles, out_dir: Path) -> Path:
    """The dataset's ExternalLoads XML with its data file made absolute, else one written from the
    configured [[trial.external_forces]]."""
    path = Path(out_dir) / "external_loads.xml"
    if files.external_loads is not None:
        root = ET.parse(files.external_loads)
        node = root.getroot().find(".//datafile")
        node.text = str(files.grf)
        root.write(path)
    else:
        write_loads_xml(external_force_specs(spec, files), files.grf, path)
    return path


def run_opensim_so(spec: PrepareSpec, files: TrialFiles, out_dir: Path, exponent: float = 2.0,
                   strength: dict[str, float] | None = None, joints=None, name: str = "so",
                   convergence: float = 1e-4, max_iterations: int = 100, clean_coordinates: bool = True) -> ToolRun:
    """OpenSim's own StaticOptimization, then its JointReaction on the SO forces (two AnalyzeTool
    passes: JointReaction reads its forces file when the run starts), set up as a user would.

    The model is the dataset's, with the run's reserves (optimal forces from ``reserves.actuators``
    where configured, e.g. the dataset's ForceSet.xml, else the configured strengths: the same
    actuators our solver has) and the tool's ``use_model_force_set``; ``strength`` scales named
    muscles' max isometric force (a model carrying an effect); ``exponent`` is the tool's activation exponent. Kinematics: a cleaned copy of the coordinates
    file (``tool_coordinates``; ``clean_coordinates=False`` gives the tool the file unchanged, which
    on files with coupled columns in degrees makes its patella speeds 57x too large), the
    configured low-pass (the tool's padding, IIR filter and GCV splines), every
    ``trial.frame_stride``-th row; ground reactions from the dataset's ExternalLoads XML (or the
    configured external forces). ``convergence`` and ``max_iterations`` are the tool's IPOPT
    settings (defaults: the tool's own; at 1e-4 its solution can sit up to ~3 % BW of contact force
    away from the optimum in early stance). Frames where IPOPT reports no solution are counted
    from the tool's log (``failed_times``).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = name.replace(".", "p")  # OpenSim takes anything after a dot for the file extension
    loads_xml = _external_loads_file(spec, files, out_dir)
    joints = tuple(joints or ())
    probe = build_model(spec, files)  # no external forces: the tool applies its own (loads_xml)
    coords = tool_coordinates(files, out_dir, probe.model, clean_coordinates)
    log_file = out_dir / f"{name}_opensim.log"

    def analyze(analysis, tool_name):
        built = build_model(spec, files, strength=strength)
        tool = osim.AnalyzeTool()
        tool.setName(tool_name)
        tool.getAnalysisSet().cloneAndAppend(analysis)  # before setModel, which copies them in
        tool.setModel(built.model)
        tool.setResultsDir(str(out_dir))
        tool.setCoordinatesFileName(str(coords))
        tool.setLowpassCutoffFrequency(spec.ik_lowpass_hz if spec.ik_lowpass_hz > 0 else -1)
        tool.setExternalLoadsFileName(str(loads_xml))
        tool.setInitialTime(spec.start)
        tool.setFinalTime(spec.end)
        tool.setSolveForEquilibrium(False)
        tool.setLoadModelAndInput(True)
        if not tool.run():
            raise RuntimeError(f"OpenSim AnalyzeTool {tool_name} failed")

    so = osim.StaticOptimization()
    so.setName("StaticOptimization")
    so.setStartTime(spec.start)
    so.setEndTime(spec.end)
    so.setStepInterval(int(spec.frame_stride))
    so.setUseModelForceSet(True)
    so.setActivationExponent(float(exponent))
    so.setUseMusclePhysiology(True)
    so.setConvergenceCriterion(float(convergence))
    so.setMaxIterations(int(max_iterations))
    level = osim.Logger.getLevelString()
    log_file.unlink(missing_ok=True)
    osim.Logger.setLevelString("warn")  # the "could not find a solution" lines are warnings
    osim.Logger.addFileSink(str(log_file))
    try:
        analyze(so, name)
    finally:
        osim.Logger.removeFileSink()
        osim.Logger.setLevelString(level)
    force = out_dir / f"{name}_StaticOptimization_force.sto"
    jr = osim.JointReaction()
    jr.setName("JointReaction")
    jr.setStartTime(spec.start)
    jr.setEndTime(spec.end)
    jr.setStepInterval(int(spec.frame_stride))
    jr.setForcesFileName(str(force))
    names, on, frame = osim.ArrayStr(), osim.ArrayStr(), osim.ArrayStr()
    for j in joints or ("all",):
        names.append(j)
    on.append(spec.reactions_on)
    frame.append(spec.reactions_expressed_in)
    jr.setJointNames(names)
    jr.setOnBody(on)
    jr.setInFrame(frame)
    analyze(jr, f"{name}_jr")
    failed = tuple(float(x.rstrip(".")) for x in FAILED.findall(log_file.read_text())) if log_file.is_file() else ()
    out = ToolRun(out_dir / f"{name}_StaticOptimization_activation.sto", force,
                  out_dir / f"{name}_jr_JointReaction_ReactionLoads.sto", coords, failed,
                  round(time.perf_counter() - t0, 1))
    missing = [str(p) for p in (out.activation, out.force, out.reaction) if not p.is_file()]
    if missing:
        raise RuntimeError(f"OpenSim did not write {', '.join(missing)}")
    return out
