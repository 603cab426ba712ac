"""``extract``: run OpenSim once per trial and keep what the solver needs as plain arrays.

It takes the extraction's settings (``specs.PrepareSpec``) and resolved files
(``specs.TrialFiles``) only; ``workflows.prepare.prepare`` makes both from a configuration.

Per frame of the analysis window it extracts
- the moment arms of every muscle about every matched coordinate it can cross
  (``computeMomentArm``; it already includes the patella coupler);
- equilibrium tables over activation (``muscle_tables``): OpenSim equilibrates each compliant
  muscle at a grid of activations, and the active force capacity, passive force and tendon force
  are kept per grid point. A muscle's equilibrium depends on its own activation only, so the
  solver can later reproduce the reference procedure (equilibrate at the previous frame's
  activation, freeze) for any weight vector by interpolation, without OpenSim in the loop;
- the inverse-dynamics moments of the matched coordinates (``inverse_dynamics``);
- the affine map from actuator forces to joint reaction loads (``reactions``): reactions are
  computed with every actuator's force overridden, once at zero (base) and once per actuator at
  one unit. For fixed kinematics the reaction is exactly affine in those forces.

The model and kinematics come from ``positioned.PositionedModel``; results are kept in the
prepared-trial cache (``cache``), keyed by the settings and the files' contents only. A cache hit
imports no OpenSim (about 2 s of a run's start): the key reads OpenSim's version from its package
record (``cache.opensim_version``), and the modules that use OpenSim are imported by
``extract_trial`` when it runs.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import PrepareError
from ..formats import read_storage
from ..specs import PrepareSpec, TrialFiles
from ..trial import PreparedTrial
from . import cache as trial_cache

if TYPE_CHECKING:
    from .positioned import PositionedModel


def extract_trial(spec: PrepareSpec, files: TrialFiles, log=None) -> PreparedTrial:
    """Run OpenSim over the trial window. Pure extraction: nothing is written."""
    import opensim as osim  # here, not at the top: a cache hit never needs it

    from . import coupled
    from .inputs import grf_vertical
    from .muscle_tables import activation_grid, equilibrium_tables, moment_arms, opensim_so_tables
    from .positioned import PositionedModel
    from .reactions import ReactionProbe, reaction_joints

    log = log or (lambda msg: None)
    t0 = time.perf_counter()
    pm = PositionedModel(spec, files)
    built, kin, rows = pm.built, pm.kin, pm.rows
    model = built.model
    warnings = [p.message(files.coordinates.name) for p in coupled.check(model, pm.kin_table)]
    for w in warnings:
        log(f"warning: {w}")
    frame_time = pm.frame_time
    moments = _matched_moments(spec, pm)
    grf_table = pm.grf_table
    if frame_time[0] < grf_table.time[0] - 1e-9 or frame_time[-1] > grf_table.time[-1] + 1e-9:
        raise PrepareError(f"GRF data in {files.grf} does not cover the window")
    grf = grf_vertical(grf_table, pm.specs, frame_time)

    joints = reaction_joints(model, spec.reaction_joints)
    probe = ReactionProbe(built, joints, spec.reactions_on, spec.reactions_expressed_in)
    min_act = np.array([osim.Millard2012EquilibriumMuscle.safeDownCast(mu).get_minimum_activation()
                        if osim.Millard2012EquilibriumMuscle.safeDownCast(mu) else 0.0 for mu in built.muscles])
    low = float(max(min_act.min(), 1e-3))
    so_model = spec.muscle_model == "opensim_so"
    grid = (activation_grid(spec.activation_grid, low) if spec.tendon == "compliant" and not so_model
            else np.array([low, 1.0]))
    F, M, C, J = rows.size, len(built.muscles), len(built.coordinates), len(joints)
    arrays = {
        "moment_arms": np.zeros((F, M, C)), "active_capacity": np.zeros((F, grid.size, M)),
        "passive_force": np.zeros((F, grid.size, M)), "tendon_force": np.zeros((F, grid.size, M)),
        "reaction_base": np.zeros((F, J, 6)), "reaction_map": np.zeros((F, J, 6, M + C)),
    }
    for f in range(F):
        pm.set_frame(f)
        arrays["moment_arms"][f] = moment_arms(built, spec.moment_arms)
        try:
            cap, passive, tendon = opensim_so_tables(built, grid) if so_model else equilibrium_tables(built, grid)
        except RuntimeError as exc:
            raise PrepareError(f"muscle equilibrium failed at t={frame_time[f]:.4f} s: {exc}") from None
        arrays["active_capacity"][f], arrays["passive_force"][f], arrays["tendon_force"][f] = cap, passive, tendon
        probe.override(True)
        arrays["reaction_base"][f], arrays["reaction_map"][f] = probe.affine_map()
        probe.override(False)
        log(f"prepare {spec.trial}: frame {f + 1}/{F}")
    gravity = np.linalg.norm(model.getGravity().to_numpy())
    mass = spec.body_mass_kg or model.getTotalMass(built.state)
    meta = {
        "spec": spec.to_dict(),
        "input_sha256": files.digests(),
        # the key's versions, and OpenSim's own build string for a reader
        "versions": {**trial_cache.versions(), "opensim_build": osim.GetVersion()},
        "external_forces": [vars(s) for s in pm.specs],
        "frame_rows": [int(rows[0]), int(rows[-1])],
        "coordinates_span_s": [float(kin.time[0]), float(kin.time[-1])],
        "ik_rate_hz": pm.kin_table.rate_hz(),
        "prepare_seconds": round(time.perf_counter() - t0, 2),
        "crossing": built.crossing.tolist(),
        "muscle_tendon_rigid": [bool(mu.get_ignore_tendon_compliance()) for mu in built.muscles],
        "coordinate_motion": {c: model.getCoordinateSet().get(c).getMotionType() for c in built.coordinates},
        "reserve_strength": dict(zip(built.coordinates, built.reserve_strength.tolist())),
        # inputs OpenSim's own tools would misread (this extraction is not affected): see opensim_io.coupled
        "warnings": warnings,
    }
    return PreparedTrial(
        name=spec.trial, muscles=built.muscle_names, coordinates=built.coordinates,
        all_coordinates=kin.names, joints=joints, leg=spec.leg, body_weight_n=float(mass * gravity),
        tendon="rigid" if so_model else spec.tendon, initial_activation=spec.initial_activation,
        time=frame_time, q=kin.q[rows], qdot=kin.qdot[rows], id_moments=moments,
        activation_grid=grid, max_isometric_force=np.array([mu.getMaxIsometricForce() for mu in built.muscles]),
        min_activation=min_act, reserve_strength=built.reserve_strength, grf_vertical=grf, meta=meta, **arrays,
    )


def _matched_moments(spec: PrepareSpec, pm: PositionedModel) -> np.ndarray:
    """(F, C) generalised forces of the matched coordinates, coupled (patella) coordinates'
    projected onto their independent ones when ``model.coupled = "project"``."""
    from .inverse_dynamics import compute_inverse_dynamics, id_moments, project_coupled
    from .model import coupled_coordinates

    built, kin, rows = pm.built, pm.kin, pm.rows
    couplers = coupled_coordinates(built.model)
    dependent = tuple(couplers) if spec.coupled == "project" else ()
    if pm.files.inverse_dynamics is None:
        everything = compute_inverse_dynamics(built, kin, rows, dependent)
    else:
        everything = id_moments(built.model, read_storage(pm.files.inverse_dynamics), built.coordinates + dependent,
                                pm.frame_time)
    moments = everything[:, : len(built.coordinates)]
    for k, dep in enumerate(dependent):
        project_coupled(moments, everything[:, len(built.coordinates) + k], dep, couplers[dep], built.coordinates,
                        kin, rows)
    return moments


def extract(spec: PrepareSpec, files: TrialFiles, cache: Path | None = None, force: bool = False, log=None,
            before_extraction=None) -> tuple[PreparedTrial, Path]:
    """The prepared trial and its cache folder: from the cache when the settings and the files'
    contents are unchanged, else extracted by OpenSim (``force`` extracts anyway).

    ``before_extraction()``: called on a miss before OpenSim reads anything (the workflow's input
    checks, which name a bad file faster and better than OpenSim would).
    """
    log = log or (lambda msg: None)
    key = trial_cache.cache_key(spec, files)
    folder = trial_cache.entry(spec, key, cache)
    trial = None if force else trial_cache.load(folder, log)
    if trial is not None:
        return trial, folder
    if before_extraction is not None:
        before_extraction()
    trial = extract_trial(spec, files, log)
    trial.meta["cache_key"] = key
    trial_cache.store(trial, spec, files, folder)
    return trial, folder
