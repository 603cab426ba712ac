"""Export one strategy (one sample of a run) as OpenSim storage files, CSV or a MATLAB ``.mat``.

``export_strategy(run, sample, fmt, out)`` picks one sample of one (trial, condition) of a run
folder and writes four tables, read straight from the run's Parquet files:

- ``activation``: a states file the OpenSim GUI plays: every model coordinate's value
  (``/jointset/<joint>/<coordinate>/value``, rad or m, the filtered kinematics the run solved;
  ``inDegrees=no``), then the muscle activations (0-1), ``/forceset/<muscle>/activation``, as
  OpenSim's state names (Moco, StaticOptimization);
- ``force``: muscle tendon forces (N), then reserve actuations (N.m, N for translations), the
  columns of StaticOptimization's ``_force.sto``: a reserve is named as the configured actuator
  file (``reserves.actuators``, the dataset's ForceSet) names its CoordinateActuator, else
  ``<coordinate>_reserve`` as the model mcmc_coord builds names it;
- ``reaction``: joint contact forces (N) in JointReaction's ReactionLoads naming,
  ``<joint>_on_<body>_in_<frame>_fx|fy|fz``, plus ``..._resultant`` (the run's resultant, on
  which the knee selection is made). The run stores no reaction moments or application points,
  so ``_mx|my|mz`` and ``_px|py|pz`` are absent;
- ``weights``: the sample's weight per muscle (one row, ``w_<muscle>``).

Values are exactly the Parquet ones: every number is written as its shortest round-trip decimal
(float32 results as float32, time and weights as float64), so ``float32(value read back)`` is the
Parquet float32 bit for bit and time reads back as the same float64 (``formats.write_storage``
and ``formats.exact_text`` write them).

Nothing here imports OpenSim: the child/parent body names that ReactionLoads labels carry are
read from the configured model's XML (``manifest["config"]``) with ``xml.etree``.
"""
from __future__ import annotations

import csv
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .analysis.bands import trial_info
from .atomic import atomic_output
from .curves import joint_for, peak
from .errors import ConfigError, DataFileError
from .formats import exact_text, write_storage
from .store import (RunLayout, check_run, chunk_records, pick_pair, plan_key, read_chunk_file, read_manifest, read_results, read_weights,
                    write_json_atomic)

SAMPLE_NAMES = ("ref", "min-knee", "max-knee")
FORMATS = ("sto", "csv", "mat")


@dataclass(frozen=True)
class ExportTable:
    """One exported table: ``data[:, k]`` is column ``labels[k]`` at ``time`` (s; None: no time axis)."""

    name: str
    labels: tuple[str, ...]
    data: np.ndarray
    time: np.ndarray | None = None


@dataclass(frozen=True)
class ExportResult:
    """What ``export_strategy`` chose and wrote.

    sample: the exported sample number; selection: how it was asked for (``ref``, ``min-knee``,
    ``max-knee`` or the number); criterion: the rule that picked it; knee_peak_bw: that sample's
    peak resultant knee contact force over the window frames (body weights); files: table name
    -> written path; notes: limitations of this export (e.g. body names that could not be read).
    """

    run: Path
    trial: str
    condition: str
    sample: int
    selection: str
    criterion: str
    knee_joint: str
    knee_peak_bw: float
    fmt: str
    files: dict[str, Path] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def paths(self) -> tuple[Path, ...]:
        return tuple(self.files.values())

    def to_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in ("trial", "condition", "sample", "selection", "criterion",
                                                 "knee_joint", "knee_peak_bw", "fmt")},
                "run": str(self.run), "files": {k: str(v) for k, v in self.files.items()}, "notes": list(self.notes)}


# --- which trial, condition and sample ---------------------------------------------------------


def run_pairs(run: Path) -> list[tuple[str, str]]:
    """(trial, condition) pairs that have result chunks in the manifest."""
    return sorted({(r["trial"], r["condition"]) for r in chunk_records(run)})


def choose_pair(run: Path, trial: str | None, condition: str | None) -> tuple[str, str]:
    """The one (trial, condition) the arguments leave; ConfigError listing the choices otherwise."""
    pairs = run_pairs(run)
    if not pairs:
        raise ConfigError(f"{run} holds no results (no {RunLayout(run).results_folder}/trial=*/condition=*/chunk-*.parquet); "
                          "is it a run folder?")
    return pick_pair(pairs, trial, condition, run, lambda t, c: f"--trial {t} --condition {c}")


def knee_peaks(run: Path, trial: str, condition: str, info: dict) -> tuple[str, np.ndarray, np.ndarray]:
    """(knee joint, sample numbers (S,), peak resultant knee force over the window frames (S,) in BW).

    The statistic is the diagnostics' and the tempered targets' ``knee_peak`` (the analysed leg's
    knee, ``curves.peak`` over every frame of the window), not the report's "extreme
    strategies", which rank by impulse over the normalised stance.
    """
    knee = joint_for(info["joints"], "knee", info["leg"])
    column = f"jcf_{knee}_res"
    table = read_results(run, columns=["sample", "frame", column], trial=trial, condition=condition)
    samples, row = np.unique(table["sample"].to_numpy(), return_inverse=True)
    frames = len(info["time"])
    if table.num_rows != samples.size * frames:
        raise DataFileError(f"{run}: {table.num_rows} rows for {samples.size} samples x {frames} frames of "
                            f"{plan_key(trial, condition)}; is the run complete?")
    curves = np.full((samples.size, frames), np.nan)
    curves[row, table["frame"].to_numpy()] = table[column].to_numpy()
    return knee, samples, peak(curves / info["body_weight_n"])


def parse_sample(sample: str | int) -> str | int:
    """``ref``/``min-knee``/``max-knee`` or a non-negative sample number."""
    if isinstance(sample, (int, np.integer)) and not isinstance(sample, bool):
        value = int(sample)
    elif isinstance(sample, str) and sample.strip().lower() in SAMPLE_NAMES:
        return sample.strip().lower()
    elif isinstance(sample, str) and sample.strip().lstrip("-").isdigit():
        value = int(sample.strip())
    else:
        raise ConfigError(f"--sample must be {', '.join(SAMPLE_NAMES)} or a sample number, not {sample!r}")
    if value < 0:
        raise ConfigError(f"sample numbers start at 0, not {value}")
    return value


def choose_sample(samples: np.ndarray, peaks: np.ndarray, wanted: str | int, where: str = "the run") -> tuple[int, str]:
    """(sample number, criterion). Ties go to the lowest sample number."""
    if wanted == "ref":
        number, criterion = 0, "reference: sample 0, all weights 1"
    elif wanted in ("min-knee", "max-knee"):
        k = int(np.argmin(peaks) if wanted == "min-knee" else np.argmax(peaks))
        word = "lowest" if wanted == "min-knee" else "highest"
        return int(samples[k]), f"{word} peak resultant knee contact force over the window frames"
    else:
        number, criterion = int(wanted), "sample number"
    if number not in set(samples.tolist()):
        gaps = "" if samples.size == samples[-1] - samples[0] + 1 else f", {samples.size} of them (some missing)"
        raise ConfigError(f"sample {number} is not in {where}: valid samples are {samples[0]}-{samples[-1]}{gaps}")
    return number, criterion


# --- reading one sample ------------------------------------------------------------------------


def sample_rows(run: Path, trial: str, condition: str, sample: int, frames: int) -> pa.Table:
    """The result rows of one sample, in frame order."""
    # only the chunk(s) whose recorded sample range holds it are read, each verified
    recs = [r for r in chunk_records(run, trial, condition)
            if "first_sample" not in r or r["first_sample"] <= sample < r["first_sample"] + r["samples"]]
    parts = [t.filter(pc.equal(t["sample"], sample)) for t in (read_chunk_file(run, r, "results") for r in recs)]
    parts = [p.drop_columns([c for c in ("trial", "condition") if c in p.column_names]) for p in parts if p.num_rows]
    rows = pa.concat_tables(parts).sort_by("frame") if parts else None
    if rows is None or rows.num_rows != frames:
        raise DataFileError(f"{run}: sample {sample} of {plan_key(trial, condition)} has "
                            f"{0 if rows is None else rows.num_rows} rows, expected {frames} frames")
    return rows


def sample_weights(run: Path, trial: str, sample: int) -> tuple[tuple[str, ...], np.ndarray]:
    """(``w_<muscle>`` labels, weights (1, M)) of one sample."""
    table = read_weights(run, trial)
    table = table.filter(pc.equal(table["sample"], sample))
    if table.num_rows != 1:
        raise DataFileError(f"{run}: {table.num_rows} weight rows for sample {sample} of {trial}, expected 1")
    labels = tuple(c for c in table.column_names if c.startswith("w_"))
    return labels, np.array([[table[c][0].as_py() for c in labels]], dtype=float)


# --- body names for the ReactionLoads labels ---------------------------------------------------


def _last(path_text: str | None) -> str:
    return (path_text or "").strip().rstrip("/").split("/")[-1]


def _base_body(joint: ET.Element, frame: str) -> str:
    """Follow a joint's offset frames (``<frames>``) down to the body they sit on."""
    frames = {f.get("name"): f for f in joint.findall("frames/*")}
    for _ in range(len(frames) + 1):
        if frame not in frames:
            return frame
        frame = _last(frames[frame].findtext("socket_parent"))
    raise DataFileError(f"joint {joint.get('name')}: its frames form a loop")


def model_joint_bodies(model_path: Path) -> dict[str, tuple[str, str]]:
    """joint -> (parent body, child body), from an ``.osim`` file (OpenSim 4 and 3.3 formats)."""
    root = ET.parse(model_path).getroot()
    out = {}
    for joint in root.findall(".//JointSet/objects/*"):  # 4.x: joints own their offset frames
        out[joint.get("name")] = (_base_body(joint, _last(joint.findtext("socket_parent_frame"))),
                                  _base_body(joint, _last(joint.findtext("socket_child_frame"))))
    for body in root.findall(".//BodySet/objects/Body"):  # 3.3: the joint sits inside its child body
        joint = body.find("Joint/*")
        if joint is not None and joint.get("name"):
            out.setdefault(joint.get("name"), (_last(joint.findtext("parent_body")), body.get("name")))
    return out


def model_path(config: dict) -> Path | None:
    """The configured model file under the data root (None without a data root). The manifest's
    paths go through the same containment checks as a configuration's (``datasets.data_path``)."""
    from .datasets import data_path, data_root, ensure_inside

    root = data_root(required=False)
    trial = config.get("trial", {})
    if root is None or not trial.get("dataset") or not trial.get("model"):
        return None
    base = ensure_inside(Path(root), Path(root) / trial["dataset"], "trial.dataset")
    return data_path(base, trial["model"], "trial.model")


def model_coordinate_joints(model_path: Path) -> dict[str, str]:
    """coordinate -> its joint, from an ``.osim`` file (OpenSim 4 and 3.3 formats)."""
    root = ET.parse(model_path).getroot()
    out = {}
    for joint in root.findall(".//JointSet/objects/*"):  # 4.x
        for coord in joint.findall("coordinates/Coordinate"):
            out[coord.get("name")] = joint.get("name")
    for joint in root.findall(".//BodySet/objects/Body/Joint/*"):  # 3.3: CoordinateSet inside the joint
        for coord in joint.findall("CoordinateSet/objects/Coordinate"):
            out.setdefault(coord.get("name"), joint.get("name"))
    return out


def read_model_facts(config: dict, read) -> tuple[dict, Path | None, list[str]]:
    """``read(model path)`` of the run's model, the path, and a note when the model cannot be
    read (the export then falls back to generic labels rather than failing)."""
    path = None
    try:
        path = model_path(config)
        return (read(path) if path is not None else {}), path, []
    except (OSError, ET.ParseError, ConfigError) as exc:
        return {}, path, [f"model {path} could not be read ({exc.__class__.__name__})"]


def coordinate_labels(coordinates: list[str], config: dict) -> tuple[list[str], list[str]]:
    """``/jointset/<joint>/<coordinate>/value`` state names of the coordinates, and notes. Without
    the model the bare coordinate names are written (OpenSim's pre-4.0 column naming) with a note."""
    joints, path, notes = read_model_facts(config, model_coordinate_joints)
    missing = [c for c in coordinates if c not in joints]
    if missing:
        notes.append(f"joints of coordinate(s) {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} not "
                     f"found (model: {path or 'no data root'}); their state columns carry the bare coordinate name")
    return [f"/jointset/{joints[c]}/{c}/value" if c in joints else c for c in coordinates], notes


def reserve_labels(coordinates: list[str], config: dict) -> tuple[list[str], list[str]]:
    """The reserves' column names: the actuator file's CoordinateActuator of each coordinate (the
    dataset's own ForceSet names), else ``<coordinate>_reserve`` (the model mcmc_coord builds);
    and notes on the file's actuators that are no coordinate's reserve."""
    from .datasets import data_path, data_root, ensure_inside

    rel = config.get("reserves", {}).get("actuators")
    trial = config.get("trial", {})
    root = data_root(required=False)
    names, others, notes = {}, [], []
    if rel and root is not None and trial.get("dataset"):
        path = data_path(ensure_inside(Path(root), Path(root) / trial["dataset"], "trial.dataset"), rel,
                         "reserves.actuators")
        try:
            for node in ET.parse(path).getroot().iter():
                if node.tag == "CoordinateActuator" and (node.findtext("coordinate") or "").strip():
                    names[node.findtext("coordinate").strip()] = node.get("name")
                elif node.tag in ("PointActuator", "TorqueActuator") and node.get("name"):
                    others.append(node.get("name"))
        except (OSError, ET.ParseError) as exc:
            notes.append(f"actuator file {path} could not be read ({exc.__class__.__name__}); reserves are "
                         "named <coordinate>_reserve")
    labels = [names.get(c, f"{c}_reserve") for c in coordinates]
    if others:
        own = [lab for c, lab in zip(coordinates, labels) if c not in names]
        notes.append(f"{rel} also holds {', '.join(others)} (Point/TorqueActuators, not a coordinate's reserve): "
                     f"the run solved CoordinateActuators in their place, exported as {', '.join(own)}")
    return labels, notes


def reaction_prefixes(joints: list[str], config: dict) -> tuple[dict[str, str], list[str]]:
    """joint -> ``<joint>_on_<body>_in_<frame>`` as JointReaction names its columns, and notes.

    Body names come from the model the run was configured with; when it cannot be read the
    labels say ``child``/``parent`` instead, and a note says so.
    """
    reactions = config.get("reactions", {})
    on, expressed = reactions.get("on", "child"), reactions.get("expressed_in", "child")
    bodies, path, notes = read_model_facts(config, model_joint_bodies)
    missing = [j for j in joints if j not in bodies]
    if missing:
        notes.append(f"body names of {', '.join(missing)} not found (model: {path or 'no data root'}); "
                     "ReactionLoads labels say 'child'/'parent' instead")

    def body(joint: str, which: str) -> str:
        if which == "ground":
            return "ground"
        parent, child = bodies.get(joint, ("parent", "child"))
        return child if which == "child" else parent

    return {j: f"{j}_on_{body(j, on)}_in_{body(j, expressed)}" for j in joints}, notes


# --- the tables --------------------------------------------------------------------------------


def _columns(rows: pa.Table, names: list[str]) -> np.ndarray:
    """(F, K) in the Parquet dtype (float32 results), so the writers print the stored value."""
    return np.column_stack([rows[n].to_numpy() for n in names])


def strategy_tables(rows: pa.Table, info: dict, prefixes: dict[str, str],
                    weights: tuple[tuple[str, ...], np.ndarray], reserves: list[str] | None = None,
                    states: tuple[list[str], np.ndarray] | None = None) -> list[ExportTable]:
    """activation (coordinates ``states``, then activations), force (muscles then reserves, named
    ``reserves``), reaction and weights tables of one sample."""
    muscles, coords, joints = info["muscles"], info["coordinates"], info["joints"]
    reserves = reserves or [f"{c}_reserve" for c in coords]
    time = rows["time"].to_numpy()
    act_labels = [f"/forceset/{m}/activation" for m in muscles]
    act = _columns(rows, [f"act_{m}" for m in muscles])
    if states is not None:  # float64 coordinates before the float32 activations: each keeps its digits
        act_labels = states[0] + act_labels
        act = np.column_stack([np.asarray(states[1], dtype=np.float64), act.astype(np.float64)])
    reaction_labels, reaction_cols = [], []
    for j in joints:
        for axis, suffix in (("x", "fx"), ("y", "fy"), ("z", "fz"), ("res", "resultant")):
            reaction_labels.append(f"{prefixes[j]}_{suffix}")
            reaction_cols.append(f"jcf_{j}_{axis}")
    return [
        ExportTable("activation", tuple(act_labels), act, time),
        ExportTable("force", tuple(muscles) + tuple(reserves),
                    _columns(rows, [f"force_{m}" for m in muscles] + [f"reserve_{c}" for c in coords]), time),
        ExportTable("reaction", tuple(reaction_labels), _columns(rows, reaction_cols), time),
        ExportTable("weights", weights[0], weights[1]),
    ]


# --- writers -----------------------------------------------------------------------------------

STO_NAMES = {"activation": "activation.sto", "force": "force.sto", "reaction": "ReactionLoads.sto"}


def _rows(table: ExportTable, lead: np.ndarray) -> list[list[str]]:
    """Text rows: the leading column (time or the sample number), then the table's values."""
    return [[a, *b] for a, b in zip(exact_text(lead), (exact_text(row) for row in table.data))]


def write_csv(path: Path, table: ExportTable, first: tuple[str, np.ndarray]) -> Path:
    """CSV with a header row; ``first`` is the leading column (``time`` in s, or ``sample``)."""
    with atomic_output(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([first[0], *table.labels])
        writer.writerows(_rows(table, first[1]))
    return path


def write_sto(path: Path, table: ExportTable) -> Path:
    """OpenSim version-1 storage of one table (``formats.write_storage``: exact values)."""
    return write_storage(path, table.time, list(table.labels), table.data, name=f"mcmc_coord {table.name}")


def write_sto_set(tables: list[ExportTable], stem: Path, sample: int) -> dict[str, Path]:
    """OpenSim storages for the time series; the weights (no time axis) as CSV."""
    files = {}
    for t in tables:
        if t.time is None:
            files[t.name] = write_csv(stem.with_name(f"{stem.name}_{t.name}.csv"), t, ("sample", np.array([sample])))
        else:
            files[t.name] = write_sto(stem.with_name(f"{stem.name}_{STO_NAMES[t.name]}"), t)
    return files


def write_csv_set(tables: list[ExportTable], stem: Path, sample: int) -> dict[str, Path]:
    files = {}
    for t in tables:
        first = ("time", t.time) if t.time is not None else ("sample", np.array([sample]))
        files[t.name] = write_csv(stem.with_name(f"{stem.name}_{t.name}.csv"), t, first)
    return files


def write_mat(tables: list[ExportTable], stem: Path, info: dict) -> dict[str, Path]:
    """One ``.mat``: a struct per table (time column, data matrix, colheaders cell array)."""
    from scipy.io import savemat

    content = {}
    for t in tables:
        struct = {"data": t.data.astype(np.float64), "colheaders": np.array(t.labels, dtype=object)[None, :]}
        if t.time is not None:
            struct["time"] = t.time.astype(np.float64)[:, None]
        content[t.name] = struct
    content["info"] = info
    path = stem.with_name(f"{stem.name}.mat")
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        savemat(fh, content, oned_as="column")
    return {"mat": path}


# --- the entry point ---------------------------------------------------------------------------


def export_strategy(run: str | Path, sample: str | int = "ref", fmt: str = "sto", out: str | Path = ".",
                    trial: str | None = None, condition: str | None = None) -> ExportResult:
    """Write one sample of a run as ``fmt`` files into ``out``; see the module docstring.

    sample: ``ref`` (sample 0), ``min-knee``/``max-knee`` (lowest/highest peak resultant knee
    contact force of the analysed leg over the window frames) or a sample number. trial and
    condition may be left out when the run holds only one. Files are named
    ``<trial>_<condition>_sample<N>_<table>.<ext>`` (``.mat``: one file), next to a
    ``..._export.json`` with the choice. Raises ConfigError for an unknown choice.
    """
    run, out = Path(run), Path(out)
    if fmt not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    wanted = parse_sample(sample)
    check_run(run)  # every chunk against its hash, as report does: nothing damaged is exported
    trial, condition = choose_pair(run, trial, condition)
    info = trial_info(run, trial)
    knee, samples, peaks = knee_peaks(run, trial, condition, info)
    number, criterion = choose_sample(samples, peaks, wanted, plan_key(trial, condition))
    rows = sample_rows(run, trial, condition, number, len(info["time"]))
    config = (read_manifest(run) or {}).get("config", {})
    prefixes, notes = reaction_prefixes(info["joints"], config)
    notes.append("reaction moments (_mx, _my, _mz) and points (_px, _py, _pz) are not stored in the run")
    reserves, reserve_notes = reserve_labels(info["coordinates"], config)
    notes += reserve_notes
    states = None
    if "q" in info:
        labels, state_notes = coordinate_labels(info["all_coordinates"], config)
        states, notes = (labels, np.asarray(info["q"], dtype=float)), notes + state_notes
    else:
        notes.append("this run folder predates stored coordinates: the states file holds activations only "
                     "(run the same command again to add them)")
    tables = strategy_tables(rows, info, prefixes, sample_weights(run, trial, number), reserves, states)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{trial}_{condition}_sample{number}"
    result = ExportResult(run, trial, condition, number, str(wanted), criterion, knee,
                          float(peaks[np.searchsorted(samples, number)]), fmt, notes=tuple(notes))
    if fmt == "sto":
        files = write_sto_set(tables, stem, number)
    elif fmt == "csv":
        files = write_csv_set(tables, stem, number)
    else:
        about = {k: v for k, v in result.to_dict().items() if k != "files"}
        files = write_mat(tables, stem, {**about, "notes": np.array(about["notes"], dtype=object)})
    summary = stem.with_name(f"{stem.name}_export.json")
    result = replace(result, files={**files, "summary": summary})
    write_json_atomic(summary, result.to_dict())
    return result
