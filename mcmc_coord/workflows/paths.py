"""A configuration's data paths: the one way a configured path becomes a file path (inside the
configuration's dataset folder, never outside it), and the checks of its trial files that need no
OpenSim.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import RunConfig
from ..datasets import data_path, dataset_dir, ensure_inside
from ..formats import covers, read_storage
from ..input_checks import check_coordinates_plausible, check_model_file, check_reaction_joints, external_loads_datafile


def dataset_base(cfg, data_root=None) -> Path:
    """The configuration's dataset folder (under ``data_root`` when given)."""
    if data_root is None:
        return dataset_dir(cfg.trial.dataset)
    return ensure_inside(Path(data_root), Path(data_root) / cfg.trial.dataset, "trial.dataset")


def config_path(cfg, rel: str, key: str, data_root=None) -> Path:
    """The one way a configured data path becomes a file path: ``rel`` inside the configuration's
    dataset folder (absolute paths as given), never outside it; ``key`` names the setting in errors."""
    return data_path(dataset_base(cfg, data_root), rel, key)


def check_trial_files(cfg: RunConfig, data_root=None) -> None:
    """The model, coordinates, inverse dynamics and GRF files of ``cfg``: each exists, parses,
    has an increasing time axis and covers the window (missing files are left to prepare's
    message, which names the setting)."""
    t = cfg.trial

    def file(rel: str, key: str) -> Path | None:
        path = config_path(cfg, rel, key, data_root)
        return path if path.is_file() else None

    model = file(t.model, "trial.model")
    if model is not None:
        check_reaction_joints(cfg.reactions.joints, t.leg, check_model_file(model), model)
    coordinates = file(t.coordinates, "trial.coordinates")
    slack = 0.0
    if coordinates is not None:
        kin = read_storage(coordinates)
        check_coordinates_plausible(kin)
        slack = 0.5 * float(np.median(np.diff(kin.time))) if kin.time.size > 1 else 0.0
        covers(kin, t.start, t.end, "coordinates", slack)
    if t.inverse_dynamics != "compute" and (moments := file(t.inverse_dynamics, "trial.inverse_dynamics")):
        covers(read_storage(moments), t.start, t.end, "inverse dynamics", slack)
    grf_rel = t.grf
    if not grf_rel and t.external_loads and (xml := file(t.external_loads, "trial.external_loads")):
        name = external_loads_datafile(xml)
        grf_rel = str(Path(t.external_loads).parent / name) if name and not Path(name).is_absolute() else name
    if grf_rel and (grf := file(grf_rel, "trial.grf")):
        covers(read_storage(grf), t.start, t.end, "ground reaction", slack)
