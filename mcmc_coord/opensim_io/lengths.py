"""OpenSim equilibrium tables of some muscles with other optimal fibre and tendon slack lengths.

Used by length calibration: a grid of factors once before the search (the surrogate of
``solve.variants``), and the calibrated lengths exactly after it. Changing the two properties
needs a new system (``initSystem``, about 0.03 s for a gait model); each muscle is then
equilibrated on its own (``muscle_tables.equilibrium_tables``, about 5 ms per frame for seven muscles over the
48-point activation grid), so a 7 x 7 grid over four strides takes well under a minute.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import opensim as osim

from ..digests import stable_hash
from ..errors import PrepareError
from ..solve.variants import TABLES, LengthTables
from ..specs import LENGTH_BOUNDS, PrepareSpec, TrialFiles
from ..trial import PreparedTrial
from .muscle_tables import equilibrium_tables
from .positioned import PositionedModel


class LengthTabulator(PositionedModel):
    """The trial's model, positioned frame by frame, with settable lengths of ``muscles``."""

    def __init__(self, spec: PrepareSpec, files: TrialFiles, trial: PreparedTrial, muscles):
        if spec.muscle_model != "equilibrium":
            raise PrepareError("length calibration needs muscle_model = \"equilibrium\" (the prepared muscle tables)")
        super().__init__(spec, files)
        frame_time = self.frame_time
        if frame_time.shape != trial.time.shape or not np.allclose(frame_time, trial.time, atol=1e-9):
            raise PrepareError(f"{trial.name}: the configuration's frames are not the prepared trial's")
        self.grid = trial.activation_grid
        self.muscles = tuple(muscles)
        found = self.built.model.getMuscles()
        self.handles = []
        for name in self.muscles:
            if found.getIndex(name) < 0:
                raise PrepareError(f"muscle {name!r} is not in the model")
            mu = osim.Millard2012EquilibriumMuscle.safeDownCast(found.get(name))
            if mu is None:
                raise PrepareError(f"{name}: length calibration supports Millard2012EquilibriumMuscle only")
            self.handles.append(mu)
        self.base = np.array([[mu.getOptimalFiberLength(), mu.getTendonSlackLength()] for mu in self.handles])

    def tables(self, fibre: np.ndarray, tendon: np.ndarray) -> np.ndarray:
        """(3, F, G, k): active capacity, passive and tendon force with lengths scaled by the factors."""
        fibre, tendon = np.broadcast_to(fibre, len(self.muscles)), np.broadcast_to(tendon, len(self.muscles))
        for mu, (l_opt, l_slack), f, t in zip(self.handles, self.base, fibre, tendon):
            mu.setOptimalFiberLength(float(l_opt * f))
            mu.setTendonSlackLength(float(l_slack * t))
        self.built.state = self.built.model.initSystem()
        out = np.zeros((3, self.rows.size, self.grid.size, len(self.muscles)))
        for frame in range(self.rows.size):
            self.set_frame(frame)
            try:
                out[:, frame] = equilibrium_tables(self.built, self.grid, self.handles)
            except RuntimeError as exc:
                raise PrepareError(f"muscle equilibrium failed at frame {frame} with fibre factors {fibre} and "
                                   f"tendon factors {tendon}: {exc}") from None
        return out


def length_tables(spec: PrepareSpec | None, files: TrialFiles | None, trial: PreparedTrial, muscles, points=(7, 25),
                  bounds=LENGTH_BOUNDS, log=None, cache: Path | None = None) -> LengthTables:
    """Tables of ``muscles`` on a grid of (fibre, tendon) factors within ``bounds``, ``points``
    per axis. The tendon axis needs more: for long-tendon muscles (gastrocnemii, soleus) a few
    per cent of tendon slack length move the fibre across much of its force-length curve.

    ``cache``: the prepared trial's folder. Its name already changes with the trial's inputs and
    with this package's OpenSim code, so tables kept under it are never stale (``spec`` and
    ``files`` are only read when the tables are not there yet).
    """
    path = None
    if cache is not None:
        key = stable_hash({"muscles": list(muscles), "points": list(np.atleast_1d(points)), "bounds": list(bounds)})
        path = Path(cache) / "lengths" / f"{key[:16]}.npz"
        if path.is_file():
            return _load(path)
    tables = _tabulate(spec, files, trial, muscles, points, bounds, log)
    if path is not None:
        _save(tables, path)
    return tables


def _save(tables: LengthTables, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez(tmp, muscles=np.array(tables.muscles), fibre_factors=tables.fibre_factors,
             tendon_factors=tables.tendon_factors, **{name: getattr(tables, name) for name in TABLES})
    os.replace(tmp, path)  # a killed run leaves no half-written entry


def _load(path: Path) -> LengthTables:
    with np.load(path, allow_pickle=False) as z:
        return LengthTables(tuple(str(m) for m in z["muscles"]), z["fibre_factors"], z["tendon_factors"],
                            *(z[name] for name in TABLES))


def _tabulate(spec, files, trial, muscles, points, bounds, log) -> LengthTables:
    t0 = time.perf_counter()
    tab = LengthTabulator(spec, files, trial, muscles)
    n_fibre, n_tendon = (points, points) if np.isscalar(points) else points
    fibre, tendon = np.linspace(*bounds, n_fibre), np.linspace(*bounds, n_tendon)
    k = len(tab.muscles)
    out = np.zeros((3, n_fibre, n_tendon, trial.n_frames, trial.activation_grid.size, k))
    for i, f in enumerate(fibre):
        for j, t in enumerate(tendon):
            out[:, i, j] = tab.tables(np.full(k, f), np.full(k, t))
        if log:
            log(f"length tables {trial.name}: {(i + 1) * n_tendon}/{n_fibre * n_tendon} grid points "
                f"({time.perf_counter() - t0:.0f} s)")
    return LengthTables(tab.muscles, fibre, tendon, out[0], out[1], out[2])


def with_lengths(spec: PrepareSpec, files: TrialFiles, trial: PreparedTrial,
                 lengths: dict[str, tuple[float, float]]) -> PreparedTrial:
    """The prepared trial with the named muscles' tables made by OpenSim at (fibre, tendon) factors."""
    names = tuple(lengths)
    tab = LengthTabulator(spec, files, trial, names)
    fibre, tendon = (np.array([lengths[m][i] for m in names]) for i in (0, 1))
    cap, passive, tendon_force = tab.tables(fibre, tendon)
    index = [trial.muscles.index(m) for m in names]
    arrays = {}
    for name, new in (("active_capacity", cap), ("passive_force", passive), ("tendon_force", tendon_force)):
        table = getattr(trial, name).copy()
        table[:, :, index] = new
        arrays[name] = table
    meta = dict(trial.meta, lengths={m: {"fibre": float(f), "tendon": float(t)} for m, (f, t) in lengths.items()})
    return dataclasses.replace(trial, meta=meta, **arrays)
