"""Plain readers and writers for the file formats biomechanics data comes in.

OpenSim storage files (``.sto``, ``.mot``) are read here without importing OpenSim, so the
analysis and diagnosis layers can read measured data on machines without it. Everything
returns numpy arrays; nothing here knows about models.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from .errors import DataFileError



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


def read_storage(path: str | Path) -> Table:
    """Read an OpenSim ``.sto``/``.mot`` file (versions 1 and 3, tab or space separated)."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"file not found: {path}")
    text = path.read_text(errors="replace")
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
    body = "\n".join(line for line in lines[label_idx + 1 :] if line.strip())
    try:
        values = np.loadtxt(io.StringIO(body), ndmin=2, delimiter=sep) if body else np.zeros((0, len(labels)))
    except ValueError as exc:
        raise DataFileError(f"{path}: malformed numeric data ({exc})") from None
    if values.shape[1] != len(labels):
        raise DataFileError(f"{path}: {len(labels)} column labels but {values.shape[1]} data columns")
    if labels[0].lower() != "time":
        raise DataFileError(f"{path}: first column is '{labels[0]}', expected 'time'")
    in_degrees = header.get("inDegrees", "no").strip().lower() == "yes"
    return Table(values[:, 0].copy(), tuple(labels[1:]), values[:, 1:].copy(), in_degrees, str(path), header)


def read_csv_table(path: str | Path, time_column: str = "time") -> Table:
    """Read a CSV with a header row and a time (or percent-of-cycle) column."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"file not found: {path}")
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        raise DataFileError(f"{path}: needs a header row and at least one data row")
    labels = [r.strip() for r in rows[0]]
    if time_column not in labels:
        raise DataFileError(f"{path}: no '{time_column}' column (columns: {', '.join(labels)})")
    try:
        values = np.array([[float(v) for v in row] for row in rows[1:] if row], dtype=float)
    except ValueError as exc:
        raise DataFileError(f"{path}: non-numeric value ({exc})") from None
    t = labels.index(time_column)
    keep = [j for j in range(len(labels)) if j != t]
    return Table(values[:, t].copy(), tuple(labels[j] for j in keep), values[:, keep].copy(), False, str(path))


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
    Path(path).write_text(out.getvalue())
    return Path(path)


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
