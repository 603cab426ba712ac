"""OpenSim's own tools as yardsticks: JointReaction on given forces, direct muscle equilibria.

Tests compare the fast code against these; they are never used in a run's hot loop.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import opensim as osim

from ..config import RunConfig
from ..formats import Table, read_storage, write_storage
from .model import build_model
from .prepare import _muscle_forces, _set_kinematics, external_force_specs, resolve_files, window_kinematics


class TrialModel:
    """The run's OpenSim model positioned at the prepared trial's frames."""

    def __init__(self, cfg: RunConfig, data_root: Path | None = None):
        self.cfg = cfg
        self.files = resolve_files(cfg, data_root)
        self.built = build_model(cfg, self.files.model, self.files.grf, external_force_specs(cfg, self.files))
        _, self.kin, self.rows = window_kinematics(cfg, self.files, self.built.model)

    @property
    def actuator_names(self) -> list[str]:
        return [m.getName() for m in self.built.muscles] + [r.getName() for r in self.built.reserves]

    def set_frame(self, frame: int) -> None:
        _set_kinematics(self.built, self.kin, int(self.rows[frame]))

    def equilibrium(self, frame: int, activations: np.ndarray) -> dict[str, np.ndarray]:
        """OpenSim's equilibrium at the given per-muscle activations, read muscle by muscle."""
        self.set_frame(frame)
        s = self.built.state
        for mu, a in zip(self.built.muscles, activations):
            mu.setActivation(s, float(a))
        self.built.model.equilibrateMuscles(s)
        self.built.model.realizeDynamics(s)
        cap, passive, tendon = np.array([_muscle_forces(mu, s) for mu in self.built.muscles]).T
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
            on.append(self.cfg.reactions.on)
            frame.append(self.cfg.reactions.expressed_in)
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


def run_opensim_so(cfg: RunConfig, out_dir: Path, exponent: float = 2.0, strength: dict[str, float] | None = None,
                   joints=None, data_root: Path | None = None, name: str = "so",
                   convergence: float = 1e-4, max_iterations: int = 100) -> dict[str, Path]:
    """OpenSim's own StaticOptimization, then its JointReaction on the SO forces (two AnalyzeTool
    passes: JointReaction reads its forces file when the run starts).

    The model gets the run's reserves (the same actuators our solver has); ``strength`` scales
    named muscles' max isometric force (a model carrying an effect), ``exponent`` is the tool's
    activation exponent. Kinematics: the coordinates file with the configured low-pass (the tool's
    own padding, IIR filter and GCV splines); ground reactions from the trial's external forces.
    Returns the activation, force and reaction-load files. ``convergence`` and ``max_iterations``
    are the tool's IPOPT settings (defaults: the tool's own; at 1e-4 its solution can sit up to
    ~3 % BW of contact force away from the optimum in early stance, at 1e-7 it equals ours).
    """
    from .prepare import _write_loads_xml

    files = resolve_files(cfg, data_root)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = name.replace(".", "p")  # OpenSim takes anything after a dot for the file extension
    loads_xml = out_dir / "external_loads.xml"
    _write_loads_xml(external_force_specs(cfg, files), files.grf, loads_xml)
    joints = tuple(joints or ())

    def analyze(analysis, tool_name):
        built = build_model(cfg, files.model, files.grf, (), strength=strength, with_external=False)
        tool = osim.AnalyzeTool()
        tool.setName(tool_name)
        tool.getAnalysisSet().cloneAndAppend(analysis)  # before setModel, which copies them in
        tool.setModel(built.model)
        tool.setResultsDir(str(out_dir))
        tool.setCoordinatesFileName(str(files.coordinates))
        tool.setLowpassCutoffFrequency(cfg.trial.ik_lowpass_hz if cfg.trial.ik_lowpass_hz > 0 else -1)
        tool.setExternalLoadsFileName(str(loads_xml))
        tool.setInitialTime(cfg.trial.start)
        tool.setFinalTime(cfg.trial.end)
        tool.setSolveForEquilibrium(False)
        tool.setLoadModelAndInput(True)
        if not tool.run():
            raise RuntimeError(f"OpenSim AnalyzeTool {tool_name} failed")

    so = osim.StaticOptimization()
    so.setName("StaticOptimization")
    so.setStartTime(cfg.trial.start)
    so.setEndTime(cfg.trial.end)
    so.setUseModelForceSet(True)
    so.setActivationExponent(float(exponent))
    so.setUseMusclePhysiology(True)
    so.setConvergenceCriterion(float(convergence))
    so.setMaxIterations(int(max_iterations))
    analyze(so, name)
    force = out_dir / f"{name}_StaticOptimization_force.sto"
    jr = osim.JointReaction()
    jr.setName("JointReaction")
    jr.setStartTime(cfg.trial.start)
    jr.setEndTime(cfg.trial.end)
    jr.setForcesFileName(str(force))
    names, on, frame = osim.ArrayStr(), osim.ArrayStr(), osim.ArrayStr()
    for j in joints or ("all",):
        names.append(j)
    on.append(cfg.reactions.on)
    frame.append(cfg.reactions.expressed_in)
    jr.setJointNames(names)
    jr.setOnBody(on)
    jr.setInFrame(frame)
    analyze(jr, f"{name}_jr")
    out = {"activation": out_dir / f"{name}_StaticOptimization_activation.sto", "force": force,
           "reaction": out_dir / f"{name}_jr_JointReaction_ReactionLoads.sto"}
    missing = [str(p) for p in out.values() if not p.is_file()]
    if missing:
        raise RuntimeError(f"OpenSim did not write {', '.join(missing)}")
    return out
