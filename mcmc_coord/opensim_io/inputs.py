"""The trial's input files and external loads, as the configuration names them.

``resolve_files`` turns the configuration's dataset-relative paths into checked absolute paths
(inside the data root); the external-force specs come from the dataset's ExternalLoads XML when
there is one, else from ``[[trial.external_forces]]``. Vertical GRF per foot is read at the frame
times for stance detection and reports.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import opensim as osim

from ..config import RunConfig
from .. import datasets
from ..digests import file_sha256
from ..errors import PrepareError
from ..formats import Table
from .model import external_force, read_external_loads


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
    """Every input file of the configuration, checked to exist inside its dataset folder (under
    ``root`` when given, else the data root)."""
    t = cfg.trial

    def need(rel: str, key: str, what: str) -> Path:
        path = datasets.path(cfg, rel, key, root)
        if not path.is_file():
            raise PrepareError(f"{what} file not found: {path} ({key} = {rel!r})")
        return path

    ext = need(t.external_loads, "trial.external_loads", "external_loads") if t.external_loads else None
    grf_rel = t.grf
    if not grf_rel and ext is not None:
        grf_rel = str(Path(t.external_loads).parent / read_external_loads(ext)[1])
    actuators = cfg.reserves.actuators
    return TrialFiles(
        model=need(t.model, "trial.model", "model"),
        coordinates=need(t.coordinates, "trial.coordinates", "coordinates"),
        grf=need(grf_rel, "trial.grf", "grf"),
        external_loads=ext,
        inverse_dynamics=(None if t.inverse_dynamics == "compute"
                          else need(t.inverse_dynamics, "trial.inverse_dynamics", "inverse_dynamics")),
        emg=need(t.emg, "trial.emg", "emg") if t.emg else None,
        actuators=need(actuators, "reserves.actuators", "actuator") if actuators else None,
    )


def external_force_specs(cfg: RunConfig, files: TrialFiles):
    if files.external_loads is not None:
        return read_external_loads(files.external_loads)[0]
    return cfg.trial.external_forces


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
