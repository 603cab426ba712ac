"""The values the OpenSim extraction reads, resolved once from the configuration at the edge.

``TrialFiles`` holds the absolute paths of every file an extraction opens; ``PrepareSpec`` every
setting it reads, and nothing a run reads only when it solves (reserve weight, EMG, sampler,
objective, effects): so the prepared-trial cache key, ``PrepareSpec.key()`` with the content
digests of ``TrialFiles`` and the code and library versions, changes exactly when the extraction's
output can. ``mcmc_coord.workflows.prepare`` builds both from a ``RunConfig``.

``TemperingSettings`` (with ``TEMPERING_DEFAULTS``) is the one source of the replica-exchange
defaults: ``config.RunSpec`` and ``tempering.ReplicaExchange`` both read them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .digests import file_sha256, stable_hash

#: factors on optimal fibre and tendon slack length that length calibration searches and OpenSim
#: tabulates (the EMG-informed HJCF paper, Table 1)
LENGTH_BOUNDS = (0.85, 1.15)

#: activation dynamics (the EMG-informed HJCF paper, eqs. 1-2): the defaults of
#: ``emg.ActivationDynamics`` and of the configuration's [emg] c1, c2, shape, delay_s. Here, below
#: both, so the configuration (L1) need not import the EMG core (L2) to share them.
ACTIVATION_C1 = -0.5
ACTIVATION_C2 = -0.5
ACTIVATION_SHAPE = -0.1
ACTIVATION_DELAY_S = 0.0
#: valid C1, C2: the open interval of a stable recursive filter; valid A: the closed interval
ACTIVATION_C_RANGE = (-1.0, 1.0)
ACTIVATION_SHAPE_RANGE = (-3.0, 0.0)
#: the C1, C2 box calibration searches (Lloyd and Besier 2003), inside ``ACTIVATION_C_RANGE``
ACTIVATION_C_SEARCH = (-0.95, -0.05)

#: the EMG-assisted mode's (alpha, beta, gamma): moment error, squared activations, squared EMG
#: deviation (the EMG-informed HJCF paper, eq. 5). The defaults of ``emg_modes.emg_assisted``, the
#: calibration and the configuration's [emg] assisted_*; ``bench/assisted_weights.py`` sweeps them.
ASSISTED_WEIGHTS = (1.0, 1.0, 100.0)

#: distance between the knee's medial and lateral contact points (m), the default of
#: ``[reactions] knee_intercondylar_m`` (``contact.compartment_forces``): 40 mm, the distance
#: Winby et al. 2009 used; the shipped models have no contact geometry to read it from (GC5's has
#: only skin markers on the femoral epicondyles, 14 cm apart)
DEFAULT_INTERCONDYLAR_M = 0.040
#: plausible adult and child intercondylar distances (m): outside, a typo (mm for m)
INTERCONDYLAR_RANGE_M = (0.01, 0.15)


def activation_c_ok(c: float) -> bool:
    """C1 or C2 gives a stable filter."""
    return ACTIVATION_C_RANGE[0] < c < ACTIVATION_C_RANGE[1]


def activation_shape_ok(shape: float) -> bool:
    """A valid non-linear shape factor A."""
    return ACTIVATION_SHAPE_RANGE[0] <= shape <= ACTIVATION_SHAPE_RANGE[1]


@dataclass(frozen=True)
class ExternalForceSpec:
    """One OpenSim ExternalForce: columns ``<force_identifier>x/y/z`` etc. of the GRF file."""

    name: str
    applied_to_body: str
    force_identifier: str
    point_identifier: str
    torque_identifier: str = ""
    force_expressed_in_body: str = "ground"
    point_expressed_in_body: str = "ground"


@dataclass(frozen=True)
class TrialFiles:
    """The input files of one extraction, resolved and checked to exist."""

    model: Path
    coordinates: Path
    grf: Path
    external_loads: Path | None = None  # OpenSim ExternalLoads XML (else PrepareSpec.external_forces)
    inverse_dynamics: Path | None = None  # None: computed from the filtered kinematics
    actuators: Path | None = None  # reserves.actuators (an OpenSim ForceSet XML)

    def digests(self) -> dict[str, str]:
        """SHA-256 of each file by role: the content, not the path, enters the cache key."""
        return {f.name: file_sha256(getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}

    def to_dict(self) -> dict[str, str]:
        return {f.name: str(getattr(self, f.name)) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class PrepareSpec:
    """Every setting the extraction reads (the ``RunConfig`` fields named in the comments).

    No defaults: ``workflows.prepare.prepare_spec`` fills each from the configuration, whose
    defaults are the only ones.
    """

    # trial.*
    dataset: str
    trial: str  # trial.name: the prepared trial's name and its cache folder's
    leg: Literal["l", "r"]
    start: float
    end: float
    frame_stride: int
    ik_lowpass_hz: float
    body_mass_kg: float | None
    external_forces: tuple[ExternalForceSpec, ...]  # used when TrialFiles.external_loads is None
    # model.*
    tendon: Literal["compliant", "rigid"]
    contralateral: Literal["muscles", "actuators"]
    skip_coordinates: tuple[str, ...]
    initial_activation: float
    activation_grid: int
    moment_arms: Literal["all", "crossing"]
    muscle_model: Literal["equilibrium", "opensim_so"]
    kinematics: Literal["filtfilt", "opensim"]
    coupled: Literal["skip", "project"]
    # reserves.* (the strengths are the reserves' optimal forces, built into the model)
    ipsilateral_strength: float
    contralateral_strength: float
    residual_strength: float
    actuators_missing: Literal["default", "error"]
    # reactions.*
    reaction_joints: tuple[str, ...]  # empty: hip, knee, patellofemoral and ankle of both legs
    reactions_on: Literal["child", "parent"]
    reactions_expressed_in: Literal["child", "parent", "ground"]

    @property
    def contralateral_leg(self) -> str:
        return "r" if self.leg == "l" else "l"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def key(self) -> str:
        """Digest of every setting (with the file digests and versions: the cache key)."""
        return stable_hash(self.to_dict())


@dataclass(frozen=True)
class TemperingSettings:
    """The ladder and proposal of a replica-exchange run when nothing says otherwise: the one
    source of these defaults, read by ``ReplicaExchange`` and by the configuration's ``[run]``
    section (``config.RunSpec``), so a sampler built in code and a configured run agree."""

    rungs: int = 4
    #: replicas colder than the target, at inverse temperatures geometric from beta_max down to 1
    edge_rungs: int = 1
    beta_max: float = 3.0
    beta_min: float = 0.1
    swap_every: int = 1
    ladder: Literal["adaptive", "geometric"] = "adaptive"
    proposal: Literal["uniform", "marginal", "surrogate"] = "surrogate"
    proposal_tilt: float = 1.0


TEMPERING_DEFAULTS = TemperingSettings()
