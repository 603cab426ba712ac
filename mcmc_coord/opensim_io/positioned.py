"""The trial's OpenSim model, positioned at the frames of its analysis window.

``PositionedModel`` is the one place that builds the run's model (its muscles, the configured or
file-given reserves, the external loads) and its filtered kinematics: ``prepare`` extracts the
solver's arrays from it, length calibration re-tabulates muscles on it, and the yardstick
(``reference_tools.TrialModel``) asks OpenSim's own analyses through it. Frame ``f`` is row
``rows[f]`` of the coordinates file; ``set_frame`` sets q and q-dot there without assembly
(inverse kinematics already satisfies the model's constraints).
"""
from __future__ import annotations

import numpy as np

from ..errors import PrepareError
from ..formats import DataFileError, read_storage
from ..specs import PrepareSpec, TrialFiles
from .inputs import check_external_forces, external_force_specs
from .kinematics import Kinematics, window_kinematics
from .model import BuiltModel, ModelSetupError, build_model


def set_kinematics(built: BuiltModel, kin: Kinematics, row: int) -> None:
    """Coordinates and speeds of every unlocked coordinate at ``row``, realised to velocity."""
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


class PositionedModel:
    """The trial's model and kinematics; ``set_frame(f)`` positions it at window frame ``f``.

    Attributes: ``spec`` (the settings), ``files`` (the input paths), ``specs`` (external forces), ``grf_table`` (the
    force-plate storage), ``built`` (model, state, muscles, reserves, matched coordinates),
    ``kin_table`` (the coordinates file as read), ``kin`` (filtered kinematics over every row) and
    ``rows`` (the window's rows of that file).
    """

    def __init__(self, spec: PrepareSpec, files: TrialFiles):
        self.spec = spec
        self.files = files
        self.specs = external_force_specs(spec, files)
        self.grf_table = read_storage(self.files.grf)
        check_external_forces(self.grf_table, self.specs)
        try:
            self.built = build_model(spec, files, self.specs)
        except (ModelSetupError, DataFileError) as exc:
            raise PrepareError(str(exc)) from None
        self.kin_table, self.kin, self.rows = window_kinematics(spec, files, self.built.model)

    @property
    def frame_time(self) -> np.ndarray:
        """(F,) times of the window's frames (s)."""
        return self.kin.time[self.rows]

    @property
    def actuator_names(self) -> list[str]:
        """Muscles then reserves, the column order of the reaction map and of forces files."""
        return [m.getName() for m in self.built.muscles] + [r.getName() for r in self.built.reserves]

    def set_frame(self, frame: int) -> None:
        set_kinematics(self.built, self.kin, int(self.rows[frame]))
