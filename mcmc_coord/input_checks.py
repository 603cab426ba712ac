"""Checks of a run's input files that need no OpenSim, made before prepare spends a minute on them.

Every time series that enters (coordinates, inverse dynamics, ground reactions; EMG and measured
curves through the same reader) is read with ``formats.read_storage`` / ``read_table``, which
refuse a time axis that is not finite and strictly increasing. Here each is also checked to cover
the analysed window, the coordinates to be plausible in the unit their header declares, and the
model file to be a well-formed OpenSim XML document, so a bad file is named at once instead of
surfacing as a solver or equilibrium failure after prepare.
"""
from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .errors import DataFileError
from .formats import Table

#: the gait models' independent rotational coordinates (OpenSim's names in the gait2392,
#: Rajagopal and Lai models); coupled ones (``knee_angle_r_beta``) are computed from these by the
#: model, so a file's copy of them is not read and not checked
ANGLES = re.compile(r"(pelvis_(tilt|list|rotation)|hip_(flexion|adduction|rotation)_[lr]|knee_angle_[lr]|"
                    r"ankle_angle_[lr]|subtalar_angle_[lr]|lumbar_(extension|bending|rotation))")
#: the largest angle (rad) a gait coordinate plausibly takes: one full turn. A file in degrees
#: flagged ``inDegrees=no`` exceeds it at the knee alone (60 degrees read as 60 rad)
MAX_ANGLE_RAD = 2 * math.pi


def coordinate_name(label: str) -> str:
    """``/jointset/walker_knee_r/knee_angle_r/value`` -> ``knee_angle_r``; plain labels as they are."""
    parts = label.split("/")
    return parts[-2] if len(parts) > 2 and parts[-1] == "value" else parts[-1]


def check_model_file(path: Path) -> set[str]:
    """``path`` parses as XML with an OpenSimDocument holding a Model (a truncated or garbage
    .osim otherwise fails inside OpenSim with a C++ message, or crashes it); returns the names of
    its joints (any ``*Joint`` element with a name, OpenSim 3 and 4 layouts alike)."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise DataFileError(f"{path}: not a valid OpenSim model file (XML error: {exc})") from None
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a valid OpenSim model file ({exc.reason})") from None
    if root.tag != "OpenSimDocument" or root.find("Model") is None:
        raise DataFileError(f"{path}: not an OpenSim model file (root element <{root.tag}>, expected "
                            "<OpenSimDocument> with a <Model>)")
    return {e.get("name") for e in root.iter() if e.tag.endswith("Joint") and e.get("name")}


def check_reaction_joints(joints: tuple[str, ...], leg: str, model_joints: set[str], model: Path) -> None:
    """``reactions.joints`` (when given) name joints of the model, among them one knee of the
    analysed leg: the run's diagnostics, bands and exports read that knee, and found missing after
    prepare the run would fail with half a folder written."""
    from .curves import joint_for
    from .errors import ConfigError

    if not joints:
        return
    unknown = [j for j in joints if j not in model_joints]
    if unknown and model_joints:
        raise ConfigError(f"reactions.joints names unknown joint(s): {', '.join(unknown)} "
                          f"(model joints: {', '.join(sorted(model_joints))}; {model})")
    try:
        joint_for(joints, "knee", leg)
    except ValueError:
        raise ConfigError(f"reactions.joints must name one knee joint of the analysed leg {leg!r} (e.g. "
                          f"walker_knee_{leg} or knee_{leg}); it lists {', '.join(joints)}") from None


def check_coordinates_plausible(table: Table) -> None:
    """Angles within one turn in the unit the header declares (``inDegrees``)."""
    limit = MAX_ANGLE_RAD * (180 / math.pi if table.in_degrees else 1.0)
    for j, label in enumerate(table.labels):
        if not ANGLES.fullmatch(coordinate_name(label)):
            continue
        values = table.data[:, j]
        values = values[np.isfinite(values)]  # NaN frames are prepare's to name (with their time)
        peak = float(np.max(np.abs(values))) if values.size else 0.0
        if peak > limit:
            unit = "degrees" if table.in_degrees else "radians"
            hint = "" if table.in_degrees else " Is the file in degrees? Its header says inDegrees=no"
            raise DataFileError(f"{table.source}: column '{label}' reaches {peak:.4g}, more than a full turn in "
                                f"{unit}.{hint}")


def external_loads_datafile(path: Path) -> str | None:
    """The ``<datafile>`` an ExternalLoads XML names (relative to the XML's folder), if any."""
    try:
        node = ET.parse(path).getroot().find(".//ExternalLoads/datafile")
    except (ET.ParseError, UnicodeDecodeError) as exc:
        raise DataFileError(f"{path}: not a valid ExternalLoads XML file ({exc})") from None
    return node.text.strip() if node is not None and node.text and node.text.strip() else None
