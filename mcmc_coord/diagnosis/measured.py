"""Measured data to compare simulations with, aligned to a trial's frames.

A measured file is recognised by its content, never by its name (``identify``):

- the Grand Challenge in-vivo contact forces: a ``.mat`` holding the ``eTibia_data.GC5.ngait_og``
  struct (101 points over the gait cycle, trials named ``..._ss1.c3d``): the total force
  (``F_total_magnitude``) as ``knee``, and the compartments ``F_medial`` and ``F_lateral`` as
  ``knee_medial`` and ``knee_lateral`` (``COMPARTMENT_COLUMNS``; the simulation's are
  ``contact.compartments``, the two-point split of the knee reaction);
- an OpenSim JointReaction storage: a ``.sto`` whose columns are
  ``<joint>_on_<body>_in_<frame>_fx|fy|fz``; the resultant of fx, fy, fz per joint is used;
- a curve: a CSV/``.sto``/``.mot`` with a ``time`` column (s) or a ``pct`` column (% of the
  cycle) and the force of each joint in a column named after it (``hip``, ``knee``, ``ankle``),
  or in columns named on the command line: ``FILE:knee=F_total`` (several:
  ``FILE:knee=a,hip=b``);
- EMG (``--measured emg``, through ``mcmc_coord.emg``).

Anything else (an inverse-kinematics or inverse-dynamics file, a curve without a named joint
column) is a ConfigError that says what was found and what is accepted. Every measured series
must be finite and look like a force in newtons (peak |F| within ``FORCE_RANGE_N``): a
coordinate in degrees, a moment or a force in body weights is refused, not scored.

Alignment: a curve given in % of the cycle is mapped onto time over the trial's *cycle*, by
default the time span of its coordinates file (the GC5 files hold exactly one gait cycle, from
left heel strike), and interpolated linearly at the analysed frames. A time-based curve is
interpolated at the frame times. Frames outside the measured range get NaN and are left out of
every metric.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataFileError
from ..formats import Table, read_mat, read_storage, read_table

KINDS = ("hip", "knee", "ankle")
#: the knee's compartments as measured kinds, and their columns in the GC5 struct
COMPARTMENT_KINDS = ("knee_medial", "knee_lateral")
ETIBIA_COLUMNS = {"knee": "F_total_magnitude", "knee_medial": "F_medial", "knee_lateral": "F_lateral"}
#: peak |F| of a plausible measured joint contact force in walking, N (a 20 kg child's ankle to
#: 10 BW of a heavy adult); degrees, radians, N.m of small joints and BW fall below
FORCE_RANGE_N = (100.0, 30_000.0)
REACTION_LABEL = re.compile(r"^(?P<joint>.+)_on_(?P<body>.+)_in_(?P<frame>.+)_f[xyz]$")
ACCEPTED = ("accepted: eTibia_data.mat (the GC5 struct), an OpenSim JointReaction storage (columns "
            "<joint>_on_<body>_in_<frame>_fx/fy/fz), a CSV/.sto curve with a 'time' or 'pct' column and a "
            "column named hip, knee or ankle (or FILE:knee=COLUMN), or 'emg'")


@dataclass
class MeasuredLoads:
    """Measured resultant contact force per joint kind ("knee", "hip", "ankle"; the knee's
    compartments "knee_medial", "knee_lateral"), in newtons, for one trial, on the source's own
    axis: ``basis`` "time" (s) or "pct" (% of the cycle)."""

    source: str
    basis: str
    axis: np.ndarray
    joints: dict[str, np.ndarray] = field(default_factory=dict)

    def at_frames(self, time: np.ndarray, cycle: tuple[float, float]) -> dict[str, np.ndarray]:
        if self.basis == "pct":
            x = (time - cycle[0]) / (cycle[1] - cycle[0]) * 100.0
        else:
            x = time
        out = {}
        for kind, values in self.joints.items():
            v = np.interp(x, self.axis, values, left=np.nan, right=np.nan)
            out[kind] = v
        return out

    def check(self) -> MeasuredLoads:
        """Finite, and a force in newtons (see module docstring)."""
        for kind, values in self.joints.items():
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                raise DataFileError(f"{self.source}: measured {kind} force is {values[bad[0]]} at "
                                    f"{self.basis}={self.axis[bad[0]]:g}")
            peak = float(np.abs(values).max())
            lo, hi = FORCE_RANGE_N
            if not lo <= peak <= hi:
                raise DataFileError(f"{self.source}: measured {kind} force peaks at {peak:.4g}, expected a contact "
                                    f"force in newtons ({lo:g}-{hi:g} N at its peak); is it degrees, N.m or body weights?")
        return self


@dataclass(frozen=True)
class MeasuredSpec:
    """A ``--measured`` argument: the file, and for a curve the column of each joint kind."""

    path: Path
    columns: dict[str, str] = field(default_factory=dict)

    @staticmethod
    def parse(text: str) -> MeasuredSpec:
        """``FILE`` or ``FILE:kind=column[,kind=column]``."""
        head, sep, tail = str(text).rpartition(":")
        if not sep or "=" not in tail or not head:
            return MeasuredSpec(Path(text))
        columns = {}
        for item in tail.split(","):
            kind, _, column = (s.strip() for s in item.partition("="))
            if kind not in KINDS or not column:
                raise ConfigError(f"--measured {text}: expected FILE:JOINT=COLUMN with JOINT one of "
                                  f"{', '.join(KINDS)}, got {item!r}")
            columns[kind] = column
        return MeasuredSpec(Path(head), columns)


def _etibia_block(data: dict):
    try:
        return data["eTibia_data"]["GC5"]["ngait_og"]
    except (KeyError, TypeError):
        return None


def read_etibia(path: str | Path, trial: str, columns: dict[str, str] | None = None) -> MeasuredLoads:
    """The GC5 in-vivo knee forces of one trial (``trial`` like "GC5_ss1" or "ss1"): kind -> column
    of the struct (default ``ETIBIA_COLUMNS``: total, medial and lateral)."""
    data = read_mat(path)
    block = _etibia_block(data)
    if block is None:
        raise DataFileError(f"{path}: expected eTibia_data.GC5.ngait_og")
    names = [str(n) for n in np.atleast_1d(block["trial_names"])]
    headers = [str(h) for h in np.atleast_1d(block["colheaders"])]
    key = trial.split("_")[-1]
    matches = [i for i, n in enumerate(names) if re.search(rf"_{re.escape(key)}\.c3d$", n)]
    if len(matches) != 1:
        raise DataFileError(f"{path}: no unique trial {trial!r} (trials: {', '.join(names)})")
    data = np.asarray(block["data"], dtype=float)
    out = {}
    for kind, column in (columns or ETIBIA_COLUMNS).items():
        if column not in headers:
            raise DataFileError(f"{path}: no column {column!r} (columns: {', '.join(headers)})")
        out[kind] = data[:, headers.index(column), matches[0]]
    return MeasuredLoads(str(path), "pct", np.linspace(0.0, 100.0, data.shape[0]), out)


def reaction_joints(labels) -> tuple[str, ...]:
    """Joint names of a JointReaction storage's ``<joint>_on_<body>_in_<frame>_f?`` columns."""
    return tuple(dict.fromkeys(m["joint"] for lab in labels if (m := REACTION_LABEL.match(lab))))


def read_reaction_storage(path: str | Path, joints: dict[str, str]) -> MeasuredLoads:
    """Resultants of an OpenSim JointReaction storage; ``joints``: kind -> joint name."""
    table = read_storage(path)
    out = {}
    for kind, joint in joints.items():
        prefix = next((lab[:-3] for lab in table.labels if lab.startswith(f"{joint}_on_") and lab.endswith("_fx")), None)
        if prefix is None:
            continue
        out[kind] = np.linalg.norm(table.columns([prefix + "_fx", prefix + "_fy", prefix + "_fz"]), axis=1)
    if not out:
        raise DataFileError(f"{path}: no reaction columns for joints {', '.join(joints.values())} "
                            f"(the file has joints {', '.join(reaction_joints(table.labels))})")
    return MeasuredLoads(str(path), "time", table.time, out)


def _curve_table(path: Path) -> tuple[Table, str]:
    try:
        return read_table(path, "time"), "time"
    except DataFileError:
        if path.suffix.lower() != ".csv":
            raise
        return read_table(path, "pct"), "pct"


def read_curve(path: str | Path, columns: dict[str, str] | None = None) -> MeasuredLoads:
    """A curve with a ``time`` or ``pct`` column; ``columns``: kind -> column (default: the
    columns named hip, knee, ankle)."""
    path = Path(path)
    table, basis = _curve_table(path)
    columns = dict(columns) if columns else {k: k for k in KINDS if table.has(k)}
    if not columns:
        raise ConfigError(f"{path}: a measured curve needs a column named hip, knee or ankle, or "
                          f"FILE:knee=COLUMN (columns: {', '.join(table.labels[:12])})")
    return MeasuredLoads(str(path), basis, table.time, {k: table.column(c) for k, c in columns.items()})


def _looks_like(table: Table) -> str:
    """A short description of a storage that is not measured loads, for the error."""
    labels = table.labels
    if any(lab.endswith(("_moment", "_force")) for lab in labels):
        return "an inverse-dynamics file (generalised forces such as " + ", ".join(labels[:3]) + ")"
    if table.in_degrees or any(lab.startswith("pelvis_") or lab.endswith("_angle") for lab in labels):
        return "a kinematics (IK/coordinates) file (columns such as " + ", ".join(labels[:3]) + ")"
    return "a table without joint force columns (columns: " + ", ".join(labels[:6]) + ")"


def identify(spec: MeasuredSpec) -> str:
    """"etibia", "reaction" or "curve", from the file's content; ConfigError for anything else."""
    path = spec.path
    if not path.is_file():
        raise DataFileError(f"measured data file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".mat":
        data = read_mat(path)
        if _etibia_block(data) is None:
            found = ", ".join(k for k in data if not k.startswith("__"))
            raise ConfigError(f"{path}: a .mat without the eTibia_data.GC5.ngait_og struct (variables: {found}); {ACCEPTED}")
        return "etibia"
    if suffix not in (".sto", ".mot", ".csv"):
        raise ConfigError(f"{path}: unsupported measured file type '{suffix}'; {ACCEPTED}")
    table, _ = _curve_table(path)
    if suffix != ".csv" and reaction_joints(table.labels):
        if spec.columns:
            raise ConfigError(f"{path}: a JointReaction storage picks its joints itself; drop ':{spec.columns}'")
        return "reaction"
    if spec.columns or any(table.has(k) for k in KINDS):
        return "curve"
    raise ConfigError(f"{path}: {_looks_like(table)}, not measured joint loads; {ACCEPTED}")


def read_measured(source: str | Path | MeasuredSpec, trial: str, joints: dict[str, str]) -> MeasuredLoads:
    """The measured loads of ``trial`` from a ``--measured`` argument (see module docstring),
    checked for finiteness and units."""
    spec = source if isinstance(source, MeasuredSpec) else MeasuredSpec.parse(str(source))
    kind = identify(spec)
    if kind == "etibia":
        loads = read_etibia(spec.path, trial)
    elif kind == "reaction":
        loads = read_reaction_storage(spec.path, joints)
    else:
        loads = read_curve(spec.path, spec.columns)
    return loads.check()


def check_measured(spec: MeasuredSpec, trial: str) -> str:
    """What ``read_measured`` can check before the trial is prepared: the file's kind, and for
    a GC5 .mat or a curve the series themselves (a JointReaction storage's joints are picked by
    the model's joint names, so its series are checked when read)."""
    kind = identify(spec)
    if kind != "reaction":
        read_measured(spec, trial, {})
    return kind
