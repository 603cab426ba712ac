"""Parquet results: one file per chunk of samples, written atomically, and a run manifest.

Layout of a run folder ``RUN`` (``RunLayout``, the one place these paths are built)::

    RUN/manifest.json                                                config, versions, plans, chunks
    RUN/results/trial=<trial>/condition=<cond>/chunk-00000.parquet   one row per (sample, frame)
    RUN/weights/trial=<trial>/chunk-00000.parquet                    one row per sample
    RUN/trials/<trial>.json                                          time, GRF, body weight, names
    RUN/sampler/trial=<trial>/draws.parquet                          Markov-chain provenance
    RUN/diagnostics/<trial>-<cond>.json                              ESS, R-hat, reserves, band width
    RUN/report.html, RUN/report.json, RUN/figures/                   written by ``report.build``

Result columns: ``sample, frame, time``, then ``act_<muscle>``,
``force_<muscle>`` (N), ``reserve_<coordinate>`` (N.m or N), ``jcf_<joint>_x|y|z|res`` (N, on
child in child frame unless configured otherwise), per solution (repeated on its rows) the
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
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from typing import TYPE_CHECKING

from .datasets import file_sha256
from .errors import RunError

if TYPE_CHECKING:  # readers of a run folder need none of the solver's imports
    from .contact import JointLoads
    from .solve import SOSolution
    from .trial import PreparedTrial

MANIFEST = "manifest.json"
COMPRESSION = "zstd"


@dataclass(frozen=True)
class RunLayout:
    """Where every file of a run folder lives (see the module docstring)."""

    root: Path

    @property
    def manifest(self) -> Path:
        return Path(self.root) / MANIFEST

    def results(self, trial: str, condition: str, index: int) -> Path:
        return Path(self.root) / "results" / f"trial={trial}" / f"condition={condition}" / f"chunk-{index:05d}.parquet"

    def weights(self, trial: str, index: int) -> Path:
        return Path(self.root) / "weights" / f"trial={trial}" / f"chunk-{index:05d}.parquet"

    def trial_info(self, trial: str) -> Path:
        return Path(self.root) / "trials" / f"{trial}.json"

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


@dataclass(frozen=True)
class ChunkKey:
    trial: str
    condition: str
    index: int

    def results_path(self, run: Path) -> Path:
        return RunLayout(run).results(self.trial, self.condition, self.index)

    def weights_path(self, run: Path) -> Path:
        return RunLayout(run).weights(self.trial, self.index)


def result_table(trial: PreparedTrial, condition: str, samples: np.ndarray, sol: SOSolution,
                 loads: JointLoads, report: str = "consistent") -> pa.Table:
    """Long table, sample-major: rows (s, f) for every sample s and frame f."""
    S, F = sol.activations.shape[:2]
    acts, forces = sol.reported(report)
    flat = lambda x: np.ascontiguousarray(x.reshape(S * F, *x.shape[2:]), dtype=np.float32)  # noqa: E731
    cols: dict[str, pa.Array] = {
        "sample": pa.array(np.repeat(samples.astype(np.int32), F)),
        "frame": pa.array(np.tile(np.arange(F, dtype=np.int16), S)),
        "time": pa.array(np.tile(trial.time, S)),
    }
    a, fm = flat(acts), flat(forces)
    for m, name in enumerate(trial.muscles):
        cols[f"act_{name}"] = pa.array(a[:, m])
    for m, name in enumerate(trial.muscles):
        cols[f"force_{name}"] = pa.array(fm[:, m])
    res = flat(sol.reserve_actuation)
    for c, name in enumerate(trial.coordinates):
        cols[f"reserve_{name}"] = pa.array(res[:, c])
    jf, jr = flat(loads.forces), flat(loads.resultant)
    for j, name in enumerate(loads.joints):
        for k, axis in enumerate("xyz"):
            cols[f"jcf_{name}_{axis}"] = pa.array(jf[:, j, k])
        cols[f"jcf_{name}_res"] = pa.array(jr[:, j])
    # per solution, on each of its rows: the analysed leg's largest reserve over the window
    # (``feasibility.leg_reserve_max``), N.m and % of that coordinate's inverse-dynamics peak
    from .feasibility import leg_reserve_max

    nm, pct, _ = leg_reserve_max(sol.reserve_actuation, trial.id_moments, trial.coordinates, trial.leg)
    cols["leg_reserve_max_nm"] = pa.array(np.repeat(nm.astype(np.float32), F))
    cols["leg_reserve_max_pct"] = pa.array(np.repeat(pct.astype(np.float32), F))
    cols["so_moment_residual"] = pa.array(flat(sol.moment_residual))
    cols["so_iterations"] = pa.array(sol.iterations.reshape(-1).astype(np.int16))
    return pa.table(cols)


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
    cols = {"sample": pa.array(samples.astype(np.int32))}
    for m, name in enumerate(trial.muscles):
        cols[f"w_{name}"] = pa.array(weights[:, m].astype(np.float64))
    return pa.table(cols)


def write_atomic(table: pa.Table, path: Path) -> dict:
    """Write ``table`` to ``path`` via a temporary file + rename; return its record."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp, compression=COMPRESSION)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    digest = file_sha256(tmp)
    tmp.replace(path)
    return {"path": str(path), "rows": table.num_rows, "sha256": digest, "bytes": path.stat().st_size}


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


def read_manifest(run: Path) -> dict | None:
    path = Path(run) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        manifest = None
    if not isinstance(manifest, dict):
        raise RunError(f"{path} is damaged (not a JSON object); the chunk files are untouched: move the run "
                       "folder aside and run again into a new --out, or restore the manifest")
    return manifest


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


def write_text_atomic(path: Path, text: str) -> Path:
    """Write a text file through a temporary file, fsync and rename: a reader sees the old or the
    new file, never half of one (a kill or a full disk mid-write leaves the old one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_json_atomic(path: Path, obj) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=1, default=str))


def write_manifest(run: Path, manifest: dict) -> None:
    write_json_atomic(Path(run) / MANIFEST, {**manifest, "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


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
    manifest = read_manifest(run)
    if manifest is None:
        raise RunError(f"{run} is not a run folder (no {MANIFEST})")
    corrupt, missing, plans = [], [], {}
    for key, plan in manifest.get("plans", {}).items():
        expected = -(-int(plan["samples"]) // int(plan["chunk_size"]))
        plans[key] = {"chunks": expected, "verified": 0}
    for rec in manifest.get("chunks", {}).values():
        ck = ChunkKey(rec["trial"], rec["condition"], int(rec["index"]))
        for part, path in (("results", ck.results_path(run)), ("weights", ck.weights_path(run))):
            if not path.is_file():
                missing.append(str(path.relative_to(run)))
            elif not verify_chunk(path, rec[part]["rows"], rec[part]["sha256"]):
                corrupt.append(str(path.relative_to(run)))
        plan = plans.get(f"{rec['trial']}/{rec['condition']}")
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


def result_files(run: Path, trial: str | None = None, condition: str | None = None) -> list[Path]:
    base = Path(run) / "results"
    pattern = f"trial={trial or '*'}/condition={condition or '*'}/chunk-*.parquet"
    return sorted(base.glob(pattern))


PARTITIONS = ("trial", "condition")


def _partition_values(path: Path) -> dict[str, str]:
    """``trial=<t>/condition=<c>`` folder names of a chunk file."""
    return dict(part.split("=", 1) for part in path.parent.parts[-2:] if "=" in part)


def _read_chunk(path: Path, columns: list[str] | None) -> pa.Table:
    """One chunk with its partition columns first (from the path, as hive readers do)."""
    wanted = None if columns is None else [c for c in columns if c not in PARTITIONS]
    table = pq.read_table(path, columns=wanted)
    # run folders written before the partitions moved out of the files still carry the columns
    table = table.drop_columns([c for c in PARTITIONS if c in table.column_names])
    values = _partition_values(path)
    for i, name in enumerate(p for p in PARTITIONS if columns is None or p in columns):
        table = table.add_column(i, name, pa.array([values[name]] * table.num_rows, pa.string()))
    if columns is not None:
        table = table.select(columns)
    return table


def read_results(run: Path, columns: list[str] | None = None, trial: str | None = None,
                 condition: str | None = None) -> pa.Table:
    """Concatenate the chunk files (only the requested columns are read from disk).

    ``trial`` and ``condition`` come from the partition folders, as string columns."""
    files = result_files(run, trial, condition)
    if not files:
        raise FileNotFoundError(f"no result chunks under {Path(run) / 'results'} for trial={trial} condition={condition}")
    return pa.concat_tables([_read_chunk(f, columns) for f in files])


def read_weights(run: Path, trial: str | None = None) -> pa.Table:
    files = sorted((Path(run) / "weights").glob(f"trial={trial or '*'}/chunk-*.parquet"))
    if not files:
        raise FileNotFoundError(f"no weight chunks under {Path(run) / 'weights'}")
    return pa.concat_tables([pq.read_table(f) for f in files])
