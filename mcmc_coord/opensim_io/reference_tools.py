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
from .prepare import _set_kinematics, external_force_specs, load_kinematics, resolve_files, window_rows


class TrialModel:
    """The run's OpenSim model positioned at the prepared trial's frames."""

    def __init__(self, cfg: RunConfig, data_root: Path | None = None):
        self.cfg = cfg
        self.files = resolve_files(cfg, data_root)
        self.built = build_model(cfg, self.files.model, self.files.grf, external_force_specs(cfg, self.files))
        self.kin = load_kinematics(self.built.model, read_storage(self.files.coordinates), cfg.trial.ik_lowpass_hz,
                                   cfg.model.skip_coordinates)
        self.rows = window_rows(self.kin.time, cfg.trial.start, cfg.trial.end, str(self.files.coordinates),
                                cfg.trial.frame_stride)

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
        out = {"capacity": [], "passive": [], "tendon": []}
        for mu in self.built.muscles:
            cos_alpha = mu.getCosPennationAngle(s)
            out["capacity"].append(mu.getActiveForceLengthMultiplier(s) * mu.getForceVelocityMultiplier(s)
                                   * mu.getMaxIsometricForce() * cos_alpha)
            out["passive"].append(max(mu.getPassiveFiberForce(s), 0.0) * cos_alpha)
            out["tendon"].append(mu.getTendonForce(s))
        return {k: np.asarray(v) for k, v in out.items()}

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
