"""Plain readers and writers for the file formats biomechanics data comes in.

OpenSim storage files (``.sto``, ``.mot``) are read here without importing OpenSim, so the
analysis and diagnosis layers can read measured data on machines without it. Everything
returns numpy arrays; nothing here knows about models.
"""
from __future__ import annotations

import csv
import io
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from .errors import DataFileError
from .specs import ExternalForceSpec


@dataclass(frozen=True)
class Table:
    """A time series table: ``data[:, j]`` is column ``labels[j]`` sampled at ``time``."""

    time: np.ndarray
    labels: tuple[str, ...]
    data: np.ndarray
    in_degrees: bool = False
    source: str = ""
    header: dict[str, str] = field(default_factory=dict)

    def column(self, label: str) -> np.ndarray:
        try:
            return self.data[:, self.labels.index(label)]
        except ValueError:
            raise DataFileError(
                f"{self.source or 'table'}: no column '{label}' "
                f"(columns: {', '.join(self.labels[:12])}{' ...' if len(self.labels) > 12 else ''})"
            ) from None

    def has(self, label: str) -> bool:
        return label in self.labels

    def columns(self, labels) -> np.ndarray:
        return np.column_stack([self.column(lab) for lab in labels]) if labels else np.zeros((len(self.time), 0))

    def rate_hz(self) -> float:
        dt = np.diff(self.time)
        return float(1.0 / np.median(dt)) if dt.size else math.nan


def check_time(time: np.ndarray, source: str, lines: list[int] | None = None, what: str = "time") -> None:
    """A time axis every reader accepts: finite and strictly increasing. Interpolating on a
    reversed or repeated stretch reads values from the wrong rows without a word, so the error
    names the file, the first bad row (its line in the file when known) and the problem."""
    time = np.asarray(time, dtype=float)

    def where(i: int) -> str:
        return f"data row {i + 1}" + (f" (line {lines[i]})" if lines is not None and i < len(lines) else "")

    bad = np.flatnonzero(~np.isfinite(time))
    if bad.size:
        raise DataFileError(f"{source}: {what} is not a finite number at {where(int(bad[0]))} ({time[bad[0]]})")
    step = np.diff(time)
    back = np.flatnonzero(step <= 0)
    if back.size:
        i = int(back[0]) + 1
        problem = "repeats the row before" if step[i - 1] == 0 else "goes backwards"
        raise DataFileError(f"{source}: {what} {problem} at {where(i)}: {time[i]!r} after {time[i - 1]!r} "
                            f"(a {what} axis must be strictly increasing)")


def covers(table: Table, start: float, end: float, what: str = "", slack: float = 0.0) -> None:
    """``table``'s time spans the window [start, end] (s) to within ``slack`` s, or a
    ``DataFileError`` naming the file, its span and the window."""
    slack += 1e-9
    if table.time.size < 2 or table.time[0] > start + slack or table.time[-1] < end - slack:
        span = f"{table.time[0]:.4f}-{table.time[-1]:.4f} s" if table.time.size else "no rows"
        raise DataFileError(f"window {start}-{end} s lies outside the data of {table.source} "
                            f"({what + ': ' if what else ''}{span})")


def read_storage(path: str | Path) -> Table:
    """Read an OpenSim ``.sto``/``.mot`` file (versions 1 and 3, tab or space separated); its time
    column is checked (``check_time``)."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"file not found: {path}")
    text = _read_text(path)
    lines = text.splitlines()
    header: dict[str, str] = {}
    try:
        end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    except StopIteration:
        raise DataFileError(f"{path}: no 'endheader' line; not an OpenSim storage file") from None
    for line in lines[:end]:
        if "=" in line:
            key, _, value = line.partition("=")
            header[key.strip()] = value.strip()
    label_idx = end + 1
    while label_idx < len(lines) and not lines[label_idx].strip():
        label_idx += 1
    if label_idx >= len(lines):
        raise DataFileError(f"{path}: no column labels after 'endheader'")
    sep = "\t" if "\t" in lines[label_idx] else None
    labels = [lab.strip() for lab in lines[label_idx].split(sep) if lab.strip()]
    numbers = [i + 1 for i in range(label_idx + 1, len(lines)) if lines[i].strip()]  # file line of each row
    body = "\n".join(lines[n - 1] for n in numbers)
    try:
        values = np.loadtxt(io.StringIO(body), ndmin=2, delimiter=sep) if body else np.zeros((0, len(labels)))
    except ValueError as exc:
        raise DataFileError(f"{path}: malformed numeric data ({exc})") from None
    if values.shape[1] != len(labels):
        raise DataFileError(f"{path}: {len(labels)} column labels but {values.shape[1]} data columns")
    if labels[0].lower() != "time":
        raise DataFileError(f"{path}: first column is '{labels[0]}', expected 'time'")
    check_time(values[:, 0], str(path), numbers)
    in_degrees = header.get("inDegrees", "no").strip().lower() == "yes"
    return Table(values[:, 0].copy(), tuple(labels[1:]), values[:, 1:].copy(), in_degrees, str(path), header)


def csv_numbers(path, rows: list[list[str]], labels: list[str]) -> tuple[list[int], np.ndarray]:
    """The non-empty data rows of a CSV (``rows[0]`` is the header ``labels``): their line numbers
    and values; a ragged row or a text cell is a ``DataFileError`` naming the line and column."""
    numbers = [i + 1 for i, row in enumerate(rows) if i > 0 and row]
    values = np.zeros((len(numbers), len(labels)))
    for r, n in enumerate(numbers):
        row = rows[n - 1]
        if len(row) != len(labels):
            raise DataFileError(f"{path}: line {n} has {len(row)} cells, the header {len(labels)}")
        for j, cell in enumerate(row):
            try:
                values[r, j] = float(cell)
            except ValueError:
                raise DataFileError(f"{path}: line {n}, column '{labels[j]}': {cell!r} is not a number") from None
    return numbers, values


def read_csv_table(path: str | Path, time_column: str = "time") -> Table:
    """Read a CSV with a header row and a time (or percent-of-cycle) column."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"file not found: {path}")
    rows = list(csv.reader(io.StringIO(_read_text(path))))
    if len(rows) < 2:
        raise DataFileError(f"{path}: needs a header row and at least one data row")
    labels = [r.strip() for r in rows[0]]
    if time_column not in labels:
        raise DataFileError(f"{path}: no '{time_column}' column (columns: {', '.join(labels)})")
    numbers, values = csv_numbers(path, rows, labels)
    t = labels.index(time_column)
    check_time(values[:, t], str(path), numbers, time_column)
    keep = [j for j in range(len(labels)) if j != t]
    return Table(values[:, t].copy(), tuple(labels[j] for j in keep), values[:, keep].copy(), False, str(path))


def _read_text(path: Path) -> str:
    """A text file's content. Bytes that are not UTF-8 become U+FFFD: harmless in a header
    comment (a Latin-1 degree sign), and a number cell holding one fails to parse, named."""
    return path.read_bytes().decode("utf-8", errors="replace")


def read_table(path: str | Path, time_column: str = "time") -> Table:
    """Storage or CSV, chosen by extension."""
    suffix = Path(path).suffix.lower()
    if suffix in (".sto", ".mot"):
        return read_storage(path)
    if suffix == ".csv":
        return read_csv_table(path, time_column)
    raise DataFileError(f"{path}: unsupported table format '{suffix}' (use .sto, .mot or .csv)")


def exact_text(values: np.ndarray) -> list[str]:
    """Shortest decimals that read back as exactly the same values at the array's own precision
    (float32 as float32, float64 as float64; integers as integers)."""
    values = np.asarray(values)
    if values.dtype == np.float32:
        return [str(v) for v in values]  # numpy prints a float32 as its shortest round-trip form
    if values.dtype.kind == "f":
        return [repr(float(v)) for v in values]
    return [str(int(v)) for v in values]


def write_storage(path: str | Path, time: np.ndarray, labels, data: np.ndarray, name: str = "mcmc_coord",
                  in_degrees: bool = False) -> Path:
    """Write an OpenSim version-1 storage file (readable by OpenSim's Storage and TimeSeriesTable).
    Values are written exactly (``exact_text``), so a file read back holds the same numbers."""
    data = np.asarray(data)
    data = data if data.dtype.kind == "f" else data.astype(float)
    time = np.asarray(time, dtype=float)
    if data.shape != (time.size, len(labels)):
        raise ValueError(f"data shape {data.shape} does not match {time.size} times x {len(labels)} labels")
    out = io.StringIO()
    out.write(f"{name}\nversion=1\nnRows={time.size}\nnColumns={len(labels) + 1}\n")
    out.write(f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n")
    out.write("\t".join(["time", *labels]) + "\n")
    for t, row in zip(exact_text(time), data):
        out.write("\t".join([t, *exact_text(row)]) + "\n")
    from .atomic import write_text_atomic

    return write_text_atomic(path, out.getvalue())


def read_mat(path: str | Path) -> dict:
    """MATLAB ``.mat`` (v5/v7) through scipy; structs become nested dicts of arrays."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"file not found: {path}")
    try:
        return loadmat(str(path), squeeze_me=True, simplify_cells=True)
    except (NotImplementedError, ValueError) as exc:
        raise DataFileError(f"{path}: cannot read MATLAB file ({exc})") from None


def read_external_loads(xml_path: Path) -> tuple[tuple[ExternalForceSpec, ...], str]:
    """The ExternalForce entries of an OpenSim ExternalLoads XML, and its data file name."""
    try:
        root = ET.parse(xml_path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DataFileError(f"{xml_path}: cannot read ExternalLoads XML ({exc})") from None
    specs = []
    for node in root.iter("ExternalForce"):
        def text(tag, default=""):
            el = node.find(tag)
            return (el.text or "").strip() if el is not None and el.text else default
        specs.append(ExternalForceSpec(
            name=node.get("name", f"force{len(specs)}"),
            applied_to_body=text("applied_to_body"),
            force_identifier=text("force_identifier"),
            point_identifier=text("point_identifier"),
            torque_identifier=text("torque_identifier"),
            force_expressed_in_body=text("force_expressed_in_body", "ground"),
            point_expressed_in_body=text("point_expressed_in_body", "ground"),
        ))
    datafile = root.findtext(".//datafile", default="").strip()
    if not specs:
        raise DataFileError(f"{xml_path}: no ExternalForce entries")
    return tuple(specs), datafile
