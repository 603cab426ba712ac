"""The trial's external loads and ground reactions, from its resolved files.

The external-force specs come from the dataset's ExternalLoads XML when there is one, else from
``[[trial.external_forces]]``. Vertical GRF per foot is read at the frame times for stance
detection and reports. (The configuration's paths become ``TrialFiles`` in
``workflows.prepare.trial_files``.)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import opensim as osim

from ..errors import PrepareError
from ..formats import Table, read_external_loads
from ..specs import ExternalForceSpec, PrepareSpec, TrialFiles
from .model import external_force


def external_force_specs(spec: PrepareSpec, files: TrialFiles) -> tuple[ExternalForceSpec, ...]:
    """The dataset's ExternalLoads XML's forces when there is one, else ``[[trial.external_forces]]``."""
    if files.external_loads is not None:
        return read_external_loads(files.external_loads)[0]
    return spec.external_forces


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


def write_loads_xml(specs, grf: Path, path: Path) -> None:
    """An OpenSim ExternalLoads XML for the given forces, with an absolute data file path."""
    loads = osim.ExternalLoads()
    for spec in specs:
        loads.cloneAndAppend(external_force(spec))
    loads.setDataFileName(str(Path(grf).resolve()))
    loads.printToXML(str(path))
