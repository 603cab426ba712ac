"""Parquet results: one file per chunk of samples, written atomically, and a run manifest.

Layout of a run folder ``RUN`` (``RunLayout``, the one place these paths are built)::

    RUN/manifest.json                                                config, versions, plans, chunks
    RUN/results/trial=<trial>/condition=<cond>/chunk-00000.parquet   one row per (sample, frame)
    RUN/weights/trial=<trial>/chunk-00000.parquet                    one row per sample
    RUN/trials/<trial>.json                                          time, GRF, body weight, names
    RUN/sampler/trial=<trial>/draws.parquet                          Markov-chain provenance
    RUN/emg/<trial>-scales.json                                      fitted EMG scales (EMG-constrained runs)
    RUN/diagnostics/<trial>-<cond>.json                              ESS, R-hat, reserves, band width
    RUN/report.html, RUN/report.json, RUN/figures/                   written by ``report.build``

Result columns: ``sample, frame, time``, then ``act_<muscle>``,
``force_<muscle>`` (N), ``reserve_<coordinate>`` (N.m or N), ``jcf_<joint>_x|y|z|res`` (N, on
child in child frame unless configured otherwise), for each knee ``jcf_<knee>_medial|lateral`` (N,
compressive, ``contact.compartments``; with reactions on child in child frame only), per solution (repeated on its rows) the
analysed leg's largest reserve over the window ``leg_reserve_max_nm`` (N.m) and
``leg_reserve_max_pct`` (% of that coordinate's inverse-dynamics peak), and the solver's own
checks ``so_moment_residual`` (N.m) and ``so_iterations``. Weight columns: ``sample, w_<muscle>``.
Values are float32 (7 significant digits: 0.001 N at 5 kN); the solver works in float64.

``trial`` and ``condition`` are hive partitions: they live in the folder names only, never as
columns inside the files. A column of the same name inside the files clashes with the partition
field that pandas and ``pyarrow.dataset`` infer (``Unable to merge``), so the files leave them out
and every reader (pandas, polars, duckdb, pyarrow.dataset; ``read_results`` here) adds them from
the path. A reader of single files (MATLAB's ``parquetread``) takes them from the folder names.

A chunk file is complete or absent: it is written to a temporary name, its row count and
SHA-256 are recorded, and it is renamed into place. ``verify_chunk`` rejects truncated or
corrupted files, so a resumed run recomputes them.

The manifest carries a format marker (``FORMAT``): any other ``manifest.json`` is refused and left
alone, and ``claim_run_folder`` writes only into an absent, empty or marked folder without links.
This package's readers take only the chunks the manifest lists and verify each one's bytes
against its SHA-256 (``read_chunk_file``); trial information and sampler files are recorded and
verified the same way (``record_file``, ``read_verified``). Reading the folders directly with
pandas, polars or duckdb bypasses those checks.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from typing import TYPE_CHECKING

from .atomic import write_bytes_atomic, write_text_atomic  # noqa: F401  (write_text_atomic: re-exported)
from .digests import file_sha256
from .errors import RunError

if TYPE_CHECKING:  # readers of a run folder need none of the solver's imports
    from .contact import JointLoads
    from .solve import SOSolution
    from .trial import PreparedTrial

MANIFEST = "manifest.json"
#: zstd, the codec every Parquet reader has read from these files (pandas, polars, duckdb,
#: pyarrow, Spark). Its level is the writer's choice only (any zstd decoder reads every level):
#: tables of more than ``FAST_FROM_BYTES`` of values (a chunk's results) at the fast level -3,
#: a 500-sample chunk written in 36 ms of CPU instead of level 1's 53 ms and read in 23 instead
#: of 28, 12 % larger (6.9 against 6.1 MB); smaller ones (a chunk's weights, the sampler's
#: files) at zstd's default, as fast for them (3.3 ms) and 4x smaller than at -3. lz4 is no
#: faster here and is LZ4_RAW in Parquet, which older readers lack
COMPRESSION = "zstd"
COMPRESSION_LEVEL = -3
FAST_FROM_BYTES = 1 << 20
#: float columns that keep Parquet statistics (min/max per row group) besides every non-float
#: one: the keys readers filter on (``sample``, ``frame``, ``time``, a chain's ``step``). The 220
#: float32 measurements go without: a chunk file is one row group, so their min/max spares a
#: filter nothing, and computing them took 4 ms of a chunk's CPU
FLOAT_STATISTICS = ("time",)
#: Parquet's dictionary encoding is for repeated values; solver outputs (float32 forces,
#: activations, loads) hardly repeat, so pyarrow's default of trying a dictionary per column
#: first is wasted work: without it a 500-sample chunk writes 3x faster (0.20 -> 0.07 s CPU) and
#: is a third smaller (8.6 -> 5.9 MB), with the same values.
DICTIONARY = False


@dataclass(frozen=True)
class RunLayout:
    """Where every file of a run folder lives (see the module docstring)."""

    root: Path

    @property
    def manifest(self) -> Path:
        return Path(self.root) / MANIFEST

    @property
    def results_folder(self) -> Path:
        return Path(self.root) / "results"

    @property
    def weights_folder(self) -> Path:
        return Path(self.root) / "weights"

    def results(self, trial: str, condition: str, index: int) -> Path:
        return self.results_folder / f"trial={trial}" / f"condition={condition}" / f"chunk-{index:05d}.parquet"

    def weights(self, trial: str, index: int) -> Path:
        return self.weights_folder / f"trial={trial}" / f"chunk-{index:05d}.parquet"

    @property
    def trials(self) -> Path:
        """The folder of the trials' information files."""
        return Path(self.root) / "trials"

    def trial_info(self, trial: str) -> Path:
        return self.trials / f"{trial}.json"

    def emg_scales(self, trial: str) -> Path:
        """A trial's fitted EMG amplitude scales (``workflows.emg_scales``)."""
        return Path(self.root) / "emg" / f"{trial}-scales.json"

    def draws(self, trial: str) -> Path:
        return Path(self.root) / "sampler" / f"trial={trial}" / "draws.parquet"

    def states(self, trial: str) -> Path:
        """Replica exchange: the ladder and chain states per step."""
        return Path(self.root) / "sampler" / f"trial={trial}" / "states.parquet"

    def diagnostics(self, trial: str, condition: str) -> Path:
        return Path(self.root) / "diagnostics" / f"{trial}-{condition}.json"

    @property
    def figures(self) -> Path:
        return Path(self.root) / "figures"

    @property
    def report(self) -> Path:
        return Path(self.root) / "report.html"

    @property
    def exports(self) -> Path:
        """Where ``Run.export`` writes by default."""
        return Path(self.root) / "exports"


def plan_key(trial: str, condition: str) -> str:
    """The manifest's key of one (trial, condition) run: of its plan and its completion mark."""
    return f"{trial}/{condition}"


def split_plan_key(key: str) -> tuple[str, str]:
    """(trial, condition) of a ``plan_key`` (a condition has no "/", a trial name may)."""
    trial, condition = key.split("/", 1)
    return trial, condition


@dataclass(frozen=True)
class ChunkKey:
    trial: str
    condition: str
    index: int

    @property
    def manifest_key(self) -> str:
        """The key of the chunk's record in the manifest's ``chunks``."""
        return f"{plan_key(self.trial, self.condition)}/{self.index:05d}"

    def results_path(self, run: Path) -> Path:
        return RunLayout(run).results(self.trial, self.condition, self.index)

    def weights_path(self, run: Path) -> Path:
        return RunLayout(run).weights(self.trial, self.index)


def _arrow(values: np.ndarray) -> pa.Array:
    """A numeric vector as the Arrow array ``pa.array`` makes of it (no nulls, the same values,
    its buffer shared), without ``pa.array``'s checks for pandas objects, which import pandas
    (0.4 s of CPU in a run that never needs it)."""
    if values.dtype.kind == "b" and values.ndim == 1:  # bits in Arrow, not bytes (a tempered run's "accepted")
        return pa.Array.from_buffers(pa.bool_(), values.size, [None, pa.py_buffer(np.packbits(values, bitorder="little"))])
    if values.dtype.kind not in "iuf" or values.ndim != 1 or not values.dtype.isnative:
        return pa.array(values)  # other kinds as pyarrow makes them
    if not values.flags.c_contiguous:  # the columns ``result_columns`` makes already are
        values = np.ascontiguousarray(values)
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), values.size, [None, pa.py_buffer(values)])


def arrow_table(columns: dict[str, np.ndarray]) -> pa.Table:
    """``pa.table`` of numeric vectors (name -> values), without importing pandas (``_arrow``)."""
    return pa.Table.from_arrays([_arrow(np.asarray(v)) for v in columns.values()], names=list(columns))


#: rows per block of ``_columns``' transposing copy: a block (2048 rows of up to 80 float64) and
#: its transposed image stay in the core's cache; a whole chunk's transpose in one go (20k rows)
#: misses the cache on every element and took 4x longer (10 -> 2.6 ms per group of 80 columns)
_BLOCK_ROWS = 2048


def _columns(values: np.ndarray, dtype=np.float32) -> list[np.ndarray]:
    """(N, ...) values as one vector of N per trailing index (in C order: joint-major, then x,
    y, z), cast to ``dtype`` (the same rounding as ``astype``) while transposed.

    Each vector is a row of one C-contiguous block, so each becomes an Arrow array of its own
    buffer (``pa.py_buffer`` of the row), not a zero-copy slice of one Arrow array: a pickled
    slice carries its parent's whole buffer, and a tempered run's tasks send their tables back
    pickled (220 columns made a 29 MB block 450 MB, and the run three times slower)."""
    rows, axes = values.shape[0], (*range(1, values.ndim), 0)
    out = np.empty((*values.shape[1:], rows), dtype)  # values may be a strided view: no reshape
    for start in range(0, rows, _BLOCK_ROWS):
        out[..., start:start + _BLOCK_ROWS] = values[start:start + _BLOCK_ROWS].transpose(axes)
    return list(out.reshape(-1, rows))


def result_table(trial: PreparedTrial, condition: str, samples: np.ndarray, sol: SOSolution,
                 loads: JointLoads, report: str = "consistent") -> pa.Table:
    """Long table, sample-major: rows (s, f) for every sample s and frame f."""
    return arrow_table(result_columns(trial, samples, sol, loads, report))


def result_columns(trial: PreparedTrial, samples: np.ndarray, sol: SOSolution, loads: JointLoads,
                   report: str = "consistent") -> dict[str, np.ndarray]:
    """``result_table``'s columns as numpy vectors (name -> values, in the table's order and
    types), each C-contiguous (``arrow_table`` shares their buffers)."""
    S, F = sol.activations.shape[:2]
    acts, forces = sol.reported(report)
    # speed (issue 24): each group of columns from one blocked, casting transpose (``_columns``),
    # not from strided column views gathered one by one; the same float32 values
    group = lambda x: _columns(x.reshape(S * F, *x.shape[2:]))  # noqa: E731  (a view: S, F merge)
    cols: dict[str, np.ndarray] = {
        "sample": np.repeat(samples.astype(np.int32), F),
        "frame": np.tile(np.arange(F, dtype=np.int16), S),
        "time": np.tile(trial.time, S),
    }
    for name, col in zip(trial.muscles, group(acts), strict=True):
        cols[f"act_{name}"] = col
    for name, col in zip(trial.muscles, group(forces), strict=True):
        cols[f"force_{name}"] = col
    for name, col in zip(trial.coordinates, group(sol.reserve_actuation), strict=True):
        cols[f"reserve_{name}"] = col
    jf, jr = group(loads.forces), group(loads.resultant)  # jf joint-major, then x, y, z
    for j, name in enumerate(loads.joints):
        for k, axis in enumerate("xyz"):
            cols[f"jcf_{name}_{axis}"] = jf[3 * j + k]
        cols[f"jcf_{name}_res"] = jr[j]
    for name, (medial, lateral) in loads.compartments().items():  # the knees' two contact points
        cols[f"jcf_{name}_medial"] = medial.reshape(-1).astype(np.float32)
        cols[f"jcf_{name}_lateral"] = lateral.reshape(-1).astype(np.float32)
    # per solution, on each of its rows: the analysed leg's largest reserve over the window
    # (``feasibility.leg_reserve_max``), N.m and % of that coordinate's inverse-dynamics peak
    from .feasibility import leg_reserve_max

    nm, pct, _ = leg_reserve_max(sol.reserve_actuation, trial.id_moments, trial.coordinates, trial.leg)
    cols["leg_reserve_max_nm"] = np.repeat(nm.astype(np.float32), F)
    cols["leg_reserve_max_pct"] = np.repeat(pct.astype(np.float32), F)
    cols["so_moment_residual"] = sol.moment_residual.reshape(-1).astype(np.float32)
    cols["so_iterations"] = sol.iterations.reshape(-1).astype(np.int16)
    return cols


def stored_curves(trial: PreparedTrial, sol: SOSolution, loads: JointLoads, columns, report: str = "consistent") -> dict:
    """{column: (S, F) float32} of ``force_<muscle>``, ``act_<muscle>`` and ``jcf_<joint>_res``
    columns with the values ``result_table`` stores, without building the whole table."""
    out = {}
    for name in columns:
        kind, _, rest = name.partition("_")
        if kind in ("force", "act"):
            values = sol.reported(report)[1 if kind == "force" else 0]
            out[name] = values[:, :, trial.muscles.index(rest)].astype(np.float32)
        elif kind == "jcf" and rest.endswith("_res"):
            out[name] = loads.resultant[:, :, loads.joints.index(rest[: -len("_res")])].astype(np.float32)
        else:
            raise KeyError(f"stored_curves: no curve column {name!r}")
    return out


def weights_table(trial: PreparedTrial, samples: np.ndarray, weights: np.ndarray) -> pa.Table:
    cols = {"sample": samples.astype(np.int32)}
    for name, col in zip(trial.muscles, _columns(weights, np.float64), strict=True):
        cols[f"w_{name}"] = col
    return arrow_table(cols)


def compression_level(table: pa.Table) -> int | None:
    """The zstd level ``write_atomic`` writes ``table`` at (``COMPRESSION``); None: zstd's default."""
    return COMPRESSION_LEVEL if table.nbytes > FAST_FROM_BYTES else None


def write_atomic(table: pa.Table, path: Path) -> dict:
    """Write ``table`` to ``path`` via a temporary file + rename; return its record. The file is
    made in memory and written in one call, and its SHA-256 taken of those bytes (not of the file
    read back: 3 ms less per chunk, and the many small writes of a Parquet writer become one)."""
    statistics = [f.name for f in table.schema if f.name in FLOAT_STATISTICS or not pa.types.is_floating(f.type)]
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression=COMPRESSION, compression_level=compression_level(table),
                   use_dictionary=DICTIONARY, write_statistics=statistics)
    data = sink.getvalue()
    write_bytes_atomic(path, data)
    return {"path": str(path), "rows": table.num_rows, "sha256": hashlib.sha256(data).hexdigest(), "bytes": data.size}


def verify_chunk(path: Path, rows: int | None = None, sha256: str | None = None) -> bool:
    """A chunk is usable when it parses, has the expected rows, and (if known) the same hash."""
    try:
        if sha256 is not None and file_sha256(path) != sha256:
            return False
        meta = pq.read_metadata(path)
        return rows is None or meta.num_rows == rows
    except (OSError, pa.ArrowException):
        return False


# --- manifest ---------------------------------------------------------------------------------


#: what makes a folder a run folder: its manifest carries this marker. Any other manifest.json
#: (another tool's, or one written before the marker existed) is refused and left as it is
FORMAT_NAME = "mcmc_coord run folder"
FORMAT_VERSION = 1
FORMAT = {"name": FORMAT_NAME, "version": FORMAT_VERSION}
#: what a folder without a manifest may hold and still become a run folder: the lock a run
#: takes before its first manifest is written
FRESH_ENTRIES = {".lock"}


def _looks_like_ours(manifest: dict) -> bool:
    """A manifest written before the format marker: plans and chunk records of this layout."""
    chunks = manifest.get("chunks")
    return isinstance(manifest.get("plans"), dict) and isinstance(chunks, dict) and all(
        isinstance(r, dict) and "results" in r and "weights" in r for r in chunks.values())


def read_manifest(run: Path) -> dict | None:
    """The run folder's manifest; None when there is none. A manifest without this package's
    format marker, of a newer format version, damaged, or a symbolic link is a ``RunError``."""
    path = RunLayout(run).manifest
    if path.is_symlink():
        raise RunError(f"{path} is a symbolic link; a run folder's files are never followed elsewhere")
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        manifest = None
    if not isinstance(manifest, dict):
        raise RunError(f"{path} is damaged (not a JSON object); the chunk files are untouched: move the run "
                       "folder aside and run again into a new --out, or restore the manifest")
    fmt = manifest.get("format")
    if not (isinstance(fmt, dict) and fmt.get("name") == FORMAT_NAME):
        hint = (f"it was written before run folders carried a format marker: add \"format\": {json.dumps(FORMAT)} "
                "to it to use it" if fmt is None and _looks_like_ours(manifest) else
                "it belongs to something else; give another --out")
        raise RunError(f"{run} is not an mcmc_coord run folder ({MANIFEST} has no \"format\": {json.dumps(FORMAT)} "
                       f"marker); nothing in it was read or changed: {hint}")
    version = fmt.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= FORMAT_VERSION:
        raise RunError(f"{run}: run folder format version {version!r}; this mcmc_coord reads version "
                       f"{FORMAT_VERSION} (a newer release wrote it?)")
    return manifest


def refuse_links(run: Path) -> None:
    """A run folder holds no symbolic links: writing through one (the lock, a results folder)
    would write or truncate a file elsewhere, so a folder with one is refused."""
    run = Path(run)
    if run.is_symlink():
        return  # the folder itself may be a link (a scratch disk); what lies inside may not
    for top, dirs, files in os.walk(run):  # os.walk does not descend into linked folders
        for name in dirs + files:
            path = Path(top) / name
            if path.is_symlink():
                raise RunError(f"{path} is a symbolic link; a run folder's files are never followed "
                               "elsewhere: remove the link (or give another --out)")


def claim_run_folder(run: Path) -> dict | None:
    """Before anything is written into ``run``: it is absent, empty (but for the run's lock), or
    a run folder (its manifest, returned); never another folder, nor one holding symbolic links.
    A folder with files but no manifest (e.g. a deleted one) is refused: its stale chunks would
    otherwise sit beside the new run's."""
    run = Path(run)
    if run.exists() and not run.is_dir():
        raise RunError(f"{run} is not a folder; give a run folder (--out)")
    if not run.exists():
        return None
    manifest = read_manifest(run)
    refuse_links(run)
    if manifest is None:
        extra = sorted(p.name for p in run.iterdir() if p.name not in FRESH_ENTRIES)
        if extra:
            raise RunError(f"{run} holds files ({', '.join(extra[:4])}{', ...' if len(extra) > 4 else ''}) but no "
                           f"run {MANIFEST}: it is not a run folder, or its manifest was removed; nothing was "
                           "changed. Give an empty or new --out folder")
    return manifest


def mark_run_folder(run: Path) -> dict:
    """``claim_run_folder``; a folder that was absent or empty becomes a marked run folder (an
    empty manifest), so the files a run writes before its first chunk (the fitted EMG scales) sit
    in a run folder, and a later run accepts them."""
    manifest = claim_run_folder(run)
    if manifest is None:
        Path(run).mkdir(parents=True, exist_ok=True)
        manifest = {}
        write_manifest(run, manifest)
    return manifest


def record_files(run: Path, *paths: Path) -> None:
    """Enter existing run files into the folder's manifest (``record_file``) and write it."""
    manifest = read_manifest(run) or {}
    for path in paths:
        if Path(path).is_file():
            record_file(run, manifest, path)
    write_manifest(run, manifest)


def pick_pair(pairs, trial: str | None, condition: str | None, where, spell=None) -> tuple[str, str]:
    """The one (trial, condition) of ``pairs`` the arguments leave (None matches any), else a
    ``ConfigError`` listing the choices, each written by ``spell(trial, condition)``."""
    from .errors import ConfigError

    spell = spell or (lambda t, c: f"trial={t} condition={c}")
    left = [p for p in pairs if trial in (None, p[0]) and condition in (None, p[1])]
    if len(left) == 1:
        return left[0]
    what = f"nothing matches trial={trial} condition={condition}" if not left else "several trials/conditions match; name one"
    raise ConfigError(f"{where}: {what}; choices: {', '.join(spell(t, c) for t, c in pairs) or 'none'}")


def write_json_atomic(path: Path, obj) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=1, default=str))


def write_manifest(run: Path, manifest: dict) -> None:
    write_json_atomic(RunLayout(run).manifest, {"format": FORMAT, **manifest,
                                             "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def record_file(run: Path, manifest: dict, path: Path) -> None:
    """Enter a run file besides the chunks (trial information, sampler draws) with its SHA-256
    into ``manifest["files"]``, so readers verify it like a chunk."""
    rel = Path(path).resolve().relative_to(Path(run).resolve()).as_posix()
    manifest.setdefault("files", {})[rel] = {"sha256": file_sha256(path), "bytes": Path(path).stat().st_size}


def read_verified(run: Path, path: Path, sha256: str | None, what: str = "") -> bytes:
    """The bytes of a run file whose SHA-256 is ``sha256`` (read once, then checked: what is
    parsed is what was checked), else a ``RunError`` naming it."""
    run, path = Path(run), Path(path)
    rel = path.relative_to(run) if path.is_relative_to(run) else path
    if sha256 is None:
        raise RunError(f"{run}: {rel} is not recorded in the manifest ({what or 'file'} of unknown origin); run the "
                       "same `mcmc-coord run` command on this folder to record it")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise RunError(f"{run}: {rel} is missing; run the same `mcmc-coord run` command on this folder to "
                       "recompute it") from None
    except OSError as exc:
        raise RunError(f"{run}: cannot read {rel} ({exc.strerror}; a symbolic link?)") from None
    with os.fdopen(fd, "rb") as fh:
        data = fh.read()
    if hashlib.sha256(data).hexdigest() != sha256:
        raise RunError(f"{run}: {rel} fails its check against the manifest (SHA-256 differs: changed or damaged); "
                       "run the same `mcmc-coord run` command on this folder to recompute it")
    return data


def read_trial_info(run: Path, trial: str, manifest: dict | None = None) -> dict:
    """``RUN/trials/<trial>.json``, verified against the manifest and checked to be usable (a
    body weight of 0 would make every BW-normalised number inf or NaN)."""
    manifest = manifest if manifest is not None else _manifest_of(run)
    path = RunLayout(run).trial_info(trial)
    rel = path.relative_to(Path(run)).as_posix()
    rec = manifest.get("files", {}).get(rel)
    data = read_verified(run, path, rec.get("sha256") if isinstance(rec, dict) else None, "trial information")
    try:
        info = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunError(f"{run}: {rel} is not valid JSON ({exc})") from None
    bw = info.get("body_weight_n") if isinstance(info, dict) else None
    if not isinstance(bw, (int, float)) or isinstance(bw, bool) or not math.isfinite(bw) or bw <= 0:
        raise RunError(f"{run}: {rel} holds body weight {bw!r} N; expected a positive number")
    return info


def read_sampler_file(run: Path, path: Path, manifest: dict | None = None) -> pa.Table | None:
    """A sampler file (``draws.parquet``, ``states.parquet``) verified against the manifest;
    None when the run has none (iid and replay runs)."""
    manifest = manifest if manifest is not None else _manifest_of(run)
    rel = Path(path).relative_to(Path(run)).as_posix()
    rec = manifest.get("files", {}).get(rel)
    if rec is None and not Path(path).exists() and not Path(path).is_symlink():
        return None
    data = read_verified(run, path, rec.get("sha256") if isinstance(rec, dict) else None, "sampler file")
    return pq.read_table(pa.BufferReader(data))


def _manifest_of(run: Path) -> dict:
    manifest = read_manifest(run)
    if manifest is None:
        raise RunError(f"{run} is not a run folder (no {MANIFEST}); give the folder `mcmc-coord run` wrote")
    return manifest


@dataclass(frozen=True)
class RunStatus:
    """What a run folder holds against what its manifest promises."""

    plans: dict[str, dict]  # "trial/condition" -> {"chunks": expected, "verified": n, "complete": bool}
    corrupt: tuple[str, ...]  # chunk files whose size or SHA-256 differ from the manifest's record
    missing: tuple[str, ...]  # recorded chunk files that are gone

    @property
    def incomplete(self) -> tuple[str, ...]:
        return tuple(k for k, p in self.plans.items() if not p["complete"])

    @property
    def ok(self) -> bool:
        return not self.corrupt and not self.missing and not self.incomplete


def verify_run(run: Path) -> RunStatus:
    """Check every recorded chunk of a run folder against its SHA-256 (at the folder's own layout
    paths, so a copied folder is checked against its own files)."""
    run = Path(run)
    manifest = _manifest_of(run)
    corrupt, missing, plans = [], [], {}
    for key, plan in manifest.get("plans", {}).items():
        expected = -(-int(plan["samples"]) // int(plan["chunk_size"]))
        plans[key] = {"chunks": expected, "verified": 0}
    for rec in manifest.get("chunks", {}).values():
        ck = ChunkKey(rec["trial"], rec["condition"], int(rec["index"]))
        for part, path in (("results", ck.results_path(run)), ("weights", ck.weights_path(run))):
            if path.is_symlink():
                corrupt.append(str(path.relative_to(run)))
            elif not path.is_file():
                missing.append(str(path.relative_to(run)))
            elif not verify_chunk(path, rec[part]["rows"], rec[part]["sha256"]):
                corrupt.append(str(path.relative_to(run)))
        plan = plans.get(plan_key(rec["trial"], rec["condition"]))
        if plan is not None:
            plan["verified"] += 1
    for plan in plans.values():
        plan["complete"] = plan["verified"] >= plan["chunks"]
    return RunStatus(plans, tuple(sorted(set(corrupt))), tuple(sorted(set(missing))))


def check_run(run: Path, log=None) -> RunStatus:
    """``verify_run`` for readers: damaged or missing chunks are an error (their numbers would be
    wrong or absent without a word); an unfinished run is reported through ``log``."""
    status = verify_run(run)
    bad = status.corrupt + status.missing
    if bad:
        raise RunError(f"{run}: {len(bad)} chunk file(s) fail their check against the manifest "
                       f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}); run the same `mcmc-coord run` "
                       "command on this folder to recompute them")
    if status.incomplete and log:
        for key in status.incomplete:
            p = status.plans[key]
            log(f"warning: {run}: {key} is incomplete ({p['verified']} of {p['chunks']} chunks); the numbers cover "
                "the finished chunks only. Run the same command again to finish it")
    return status


# --- reading back -----------------------------------------------------------------------------


def chunk_records(run: Path, trial: str | None = None, condition: str | None = None,
                  manifest: dict | None = None) -> list[dict]:
    """The manifest's chunk records (of ``trial`` / ``condition`` when named), in file order.
    Readers take chunks from here only: a file the manifest does not list (copied in from
    another run, left over from an old one) is never read."""
    from .config import safe_name_problem  # the rule trial names were written under

    manifest = manifest if manifest is not None else _manifest_of(run)
    recs = [r for r in manifest.get("chunks", {}).values()
            if trial in (None, r["trial"]) and condition in (None, r["condition"])]
    for r in recs:  # record names become paths (and export file names): never outside the folder
        problem = next((p for k in ("trial", "condition")
                        if (p := safe_name_problem(str(r.get(k, "")), f"chunk record {k}"))), None)
        if problem:
            raise RunError(f"{run}: {MANIFEST}: {problem}")
    return sorted(recs, key=lambda r: (r["trial"], r["condition"], int(r["index"])))


def result_files(run: Path, trial: str | None = None, condition: str | None = None) -> list[Path]:
    """The result chunk files the manifest lists (not every file the folders hold)."""
    return [ChunkKey(r["trial"], r["condition"], int(r["index"])).results_path(Path(run))
            for r in chunk_records(run, trial, condition)]


PARTITIONS = ("trial", "condition")


def read_chunk_file(run: Path, rec: dict, part: str, columns: list[str] | None = None) -> pa.Table:
    """One listed chunk (``part`` "results" or "weights"), verified: its bytes' SHA-256 and row
    count are the manifest's, else a ``RunError`` naming the file. ``columns``: parse only those
    of them the file holds (the file is verified whole all the same); None: every column."""
    key = ChunkKey(rec["trial"], rec["condition"], int(rec["index"]))
    path = key.results_path(Path(run)) if part == "results" else key.weights_path(Path(run))
    data = read_verified(run, path, rec[part].get("sha256"), f"{part} chunk")
    try:
        file = pq.ParquetFile(pa.BufferReader(data))
        held = None if columns is None else [c for c in columns if c in file.schema_arrow.names]
        table = file.read(columns=held)
    except pa.ArrowException as exc:
        raise RunError(f"{run}: {path.relative_to(Path(run))} is not a readable Parquet file ({exc})") from None
    if table.num_rows != rec[part].get("rows"):
        raise RunError(f"{run}: {path.relative_to(Path(run))} holds {table.num_rows} rows, the manifest "
                       f"{rec[part].get('rows')}")
    return table


def _with_partitions(table: pa.Table, rec: dict, columns: list[str] | None) -> pa.Table:
    """A chunk with its partition columns first (from the record, as hive readers take them
    from the path)."""
    # run folders written before the partitions moved out of the files still carry the columns
    table = table.drop_columns([c for c in PARTITIONS if c in table.column_names])
    for i, name in enumerate(p for p in PARTITIONS if columns is None or p in columns):
        table = table.add_column(i, name, pa.array([rec[name]] * table.num_rows, pa.string()))
    if columns is not None:
        missing = [c for c in columns if c not in table.column_names]
        if missing:
            raise RunError(f"result chunk {ChunkKey(rec['trial'], rec['condition'], int(rec['index'])).manifest_key} has no "
                           f"column(s) {', '.join(missing)}")
        table = table.select(columns)
    return table


def read_results(run: Path, columns: list[str] | None = None, trial: str | None = None,
                 condition: str | None = None) -> pa.Table:
    """Concatenate the manifest's result chunks, each verified (``read_chunk_file``).

    ``trial`` and ``condition`` come from the partitions, as string columns."""
    recs = chunk_records(run, trial, condition)
    if not recs:
        raise FileNotFoundError(f"no result chunks under {RunLayout(run).results_folder} for trial={trial} condition={condition}")
    # only the asked columns are parsed (a chunk holds some 400): the partitions come from the record
    stored = None if columns is None else [c for c in columns if c not in PARTITIONS]
    return pa.concat_tables([_with_partitions(read_chunk_file(run, r, "results", stored), r, columns) for r in recs])


def read_weights(run: Path, trial: str | None = None) -> pa.Table:
    """The weight chunks of ``trial`` the manifest lists, verified; each chunk once (a trial run
    under two conditions holds the same weights twice)."""
    recs, seen = [], set()
    for r in chunk_records(run, trial):
        if (r["trial"], int(r["index"])) not in seen:
            seen.add((r["trial"], int(r["index"])))
            recs.append(r)
    if not recs:
        raise FileNotFoundError(f"no weight chunks under {RunLayout(run).weights_folder}")
    return pa.concat_tables([read_chunk_file(run, r, "weights") for r in recs])
