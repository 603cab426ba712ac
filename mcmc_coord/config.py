"""Typed run configuration, read from TOML and validated before any work starts.

A configuration names one trial of one dataset (files relative to the dataset folder), how the
model is turned into a static-optimisation problem (tendons, reserves, contralateral leg,
coordinates left out of moment matching, joints whose reactions are mapped) and how the
Monte Carlo run samples weight vectors. Every field has the default a user would expect;
unknown keys are errors, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from .errors import ConfigError



CONDITIONS = ("unconstrained", "emg_constrained")
#: the allowed values of the [model] switches (the first is the default)
MODEL_CHOICES = {"tendon": ("compliant", "rigid"), "contralateral": ("muscles", "actuators"),
                 "muscle_model": ("equilibrium", "opensim_so"), "kinematics": ("filtfilt", "opensim"),
                 "coupled": ("skip", "project"), "activation_floor": ("zero", "min_activation"),
                 "moment_arms": ("all", "crossing")}
TARGETS = ("uniform", "knee_impulse_high", "knee_impulse_low", "knee_peak_high", "knee_peak_low")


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
class TrialSpec:
    dataset: str
    name: str
    model: str
    coordinates: str
    inverse_dynamics: str  # a file, or "compute": OpenSim inverse dynamics from the filtered kinematics
    grf: str
    start: float
    end: float
    leg: str
    external_loads: str = ""  # OpenSim ExternalLoads XML; alternative to external_forces
    external_forces: tuple[ExternalForceSpec, ...] = ()
    ik_lowpass_hz: float = 6.0  # 2nd-order Butterworth, zero lag; <= 0 switches filtering off
    frame_stride: int = 1  # analyse every n-th row of the coordinates file (e.g. 10 for 1000 Hz data)
    emg: str = ""
    body_mass_kg: float | None = None  # default: the model's total mass

    @property
    def contralateral_leg(self) -> str:
        return "r" if self.leg == "l" else "l"


@dataclass(frozen=True)
class ModelSpec:
    tendon: str = "compliant"  # "compliant": the reference procedure; "rigid": every tendon rigid
    contralateral: str = "muscles"  # "muscles" keeps them; "actuators" replaces them by reserves
    skip_coordinates: tuple[str, ...] = ()
    initial_activation: float = 0.125  # tendon state of the first frame (reference implementation)
    activation_grid: int = 48  # points of the per-frame equilibrium tables (compliant tendons)
    # "all": every muscle x matched coordinate from computeMomentArm, as the reference
    # implementation and OpenSim's own dynamics see them (the wrapping solver reports
    # sub-millimetre arms of the gastrocnemii about hip and pelvis); "crossing": only the
    # coordinates a muscle's path anatomically spans (fewer OpenSim calls, smaller blocks)
    moment_arms: str = "all"
    # "equilibrium": the muscles' own model, equilibrated (compliant tendons as the reference
    # implementation); "opensim_so": what OpenSim's StaticOptimization tool uses (rigid-tendon
    # active fibre force per unit activation, its pennation projection, no passive force)
    muscle_model: str = "equilibrium"
    # "filtfilt": Butterworth forwards-backwards + central differences (the reference
    # implementation); "opensim": OpenSim's AnalyzeTool (padded IIR low-pass, quintic GCV splines)
    kinematics: str = "filtfilt"
    # "skip": coupled coordinates (the patella's) are left out of moment matching; "project": their
    # generalised force is added to the independent coordinate through the coupler (what OpenSim's
    # StaticOptimization does by matching accelerations under the constraints)
    coupled: str = "skip"
    # lower bound of muscle activations in the optimisation: "zero" (the reference implementation)
    # or "min_activation" (the muscle's minimum, as OpenSim's StaticOptimization uses)
    activation_floor: str = "zero"


@dataclass(frozen=True)
class ReserveSpec:
    ipsilateral_strength: float = 1.0
    contralateral_strength: float = 100.0  # used when the contralateral muscles are replaced
    residual_strength: float = 100.0  # pelvis, lumbar and any coordinate no muscle crosses
    weight: float = 1.0


@dataclass(frozen=True)
class ReactionSpec:
    joints: tuple[str, ...] = ()  # empty: hip, knee, patellofemoral and ankle of both legs
    on: str = "child"
    expressed_in: str = "child"


@dataclass(frozen=True)
class RunSpec:
    samples: int = 10_000
    sampler: str = "iid"
    seed: int = 0
    condition: str = "unconstrained"
    report: str = "consistent"  # "consistent": forces that match the moments; "reference": post-hoc
    levels: tuple[float, ...] = (1.0, 10.0, 100.0)
    weight_file: str = ""
    chunk_size: int = 500
    # Metropolis-Hastings (sampler = "mcmc"): chains side by side, burn-in and thinning in steps,
    # proposal_size muscles change level per step; target "uniform" or a tempered target
    # exp(beta * statistic / statistic of the all-ones solution) that favours high or low knee loads
    chains: int = 8
    burn_in: int = 200
    thin: int = 13
    proposal_size: int = 3
    target: str = "uniform"
    beta: float = 10.0


@dataclass(frozen=True)
class EMGSpec:
    """Measured EMG and how it maps to muscles (see ``mcmc_coord.emg``)."""

    file: str = ""  # default: trial.emg
    channels: dict = field(default_factory=dict)  # channel -> [muscles]
    scale: dict = field(default_factory=dict)  # channel -> amplitude factor (EMG not normalised to MVC)
    tolerance: float = 0.02  # |a - emg| <= tolerance in the emg_constrained condition
    activation_dynamics: bool = False  # seed 000 eqs. 1-2 on the EMG before synchronisation
    c1: float = -0.5
    c2: float = -0.5
    shape: float = -0.1
    delay_s: float = 0.0
    # EMG-assisted mode (seed 000 eq. 5): weights of the moment error (per N.m^2), of the squared
    # activations and of the squared EMG deviation
    assisted_alpha: float = 1.0
    assisted_beta: float = 1.0
    assisted_gamma: float = 100.0


@dataclass(frozen=True)
class EffectSpec:
    """Changes applied to the prepared trial before solving (see ``mcmc_coord.effects``)."""

    label: str = ""  # appended to the trial name in the results: "<trial>+<label>"
    strength: dict = field(default_factory=dict)  # muscle group -> factor on max isometric force
    strength_leg: str = "both"  # "both", "l", "r", or "" for the analysed leg

    @property
    def active(self) -> bool:
        return bool(self.strength)


@dataclass(frozen=True)
class RunConfig:
    name: str
    trial: TrialSpec
    model: ModelSpec = field(default_factory=ModelSpec)
    reserves: ReserveSpec = field(default_factory=ReserveSpec)
    reactions: ReactionSpec = field(default_factory=ReactionSpec)
    run: RunSpec = field(default_factory=RunSpec)
    effects: EffectSpec = field(default_factory=EffectSpec)
    emg: EMGSpec = field(default_factory=EMGSpec)
    source: str = ""

    def prepare_key(self) -> dict[str, Any]:
        """Everything that changes what ``prepare`` extracts (not how the run samples)."""
        return {
            "trial": dataclasses.asdict(self.trial),
            "model": dataclasses.asdict(self.model),
            "reserves": dataclasses.asdict(self.reserves),
            "reactions": dataclasses.asdict(self.reactions),
        }

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def with_run(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))


def _build(cls, table: dict, where: str):
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"[{where}] unknown key(s): {', '.join(unknown)} (allowed: {', '.join(fields)})")
    kwargs = {}
    for key, value in table.items():
        if isinstance(value, dict):
            value = dict(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"[{where}] {exc}") from None


def config_from_dict(raw: dict, source: str = "") -> RunConfig:
    raw = dict(raw)
    unknown = sorted(set(raw) - {"name", "trial", "model", "reserves", "reactions", "run", "effects", "emg"})
    if unknown:
        raise ConfigError(f"{source}: unknown section(s): {', '.join(unknown)}")
    if "trial" not in raw:
        raise ConfigError(f"{source}: missing [trial] section")
    trial_raw = dict(raw["trial"])
    forces = tuple(_build(ExternalForceSpec, f, "trial.external_forces") for f in trial_raw.pop("external_forces", []))
    trial = _build(TrialSpec, {**trial_raw}, "trial")
    trial = dataclasses.replace(trial, external_forces=forces)
    cfg = RunConfig(
        name=str(raw.get("name") or Path(source).stem or trial.name),
        trial=trial,
        model=_build(ModelSpec, raw.get("model", {}), "model"),
        reserves=_build(ReserveSpec, raw.get("reserves", {}), "reserves"),
        reactions=_build(ReactionSpec, raw.get("reactions", {}), "reactions"),
        run=_build(RunSpec, raw.get("run", {}), "run"),
        effects=_build(EffectSpec, raw.get("effects", {}), "effects"),
        emg=_build(EMGSpec, raw.get("emg", {}), "emg"),
        source=source,
    )
    validate(cfg)
    return cfg


def load_config(path: str | Path) -> RunConfig:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"configuration file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    return config_from_dict(raw, str(path))


def validate(cfg: RunConfig) -> None:
    """Checks that need no data files; data-dependent checks happen in ``prepare``."""
    t, m, r, run = cfg.trial, cfg.model, cfg.reserves, cfg.run
    problems = []
    if t.leg not in ("l", "r"):
        problems.append(f"trial.leg must be 'l' or 'r', not {t.leg!r}")
    if not (t.end > t.start):
        problems.append(f"trial window is empty: start={t.start} end={t.end}")
    if t.frame_stride < 1:
        problems.append("trial.frame_stride must be at least 1")
    if bool(t.external_loads) == bool(t.external_forces):
        problems.append("give exactly one of trial.external_loads (XML) or [[trial.external_forces]]")
    for key, allowed in MODEL_CHOICES.items():
        if getattr(m, key) not in allowed:
            problems.append(f"model.{key} must be {' or '.join(map(repr, allowed))}, not {getattr(m, key)!r}")
    if not (0.0 < m.initial_activation <= 1.0):
        problems.append("model.initial_activation must be in (0, 1]")
    if m.activation_grid < 8:
        problems.append("model.activation_grid must be at least 8 points")
    for key in ("ipsilateral_strength", "contralateral_strength", "residual_strength", "weight"):
        if not getattr(r, key) > 0:
            problems.append(f"reserves.{key} must be positive")
    if cfg.reactions.on not in ("child", "parent"):
        problems.append("reactions.on must be 'child' or 'parent'")
    if cfg.reactions.expressed_in not in ("child", "parent", "ground"):
        problems.append("reactions.expressed_in must be 'child', 'parent' or 'ground'")
    if run.samples < 1:
        problems.append("run.samples must be at least 1")
    if run.sampler not in ("iid", "mcmc", "replay"):
        problems.append(f"run.sampler must be iid, mcmc or replay, not {run.sampler!r}")
    if run.sampler == "replay" and not run.weight_file:
        problems.append("run.sampler = 'replay' needs run.weight_file")
    if run.report not in ("consistent", "reference"):
        problems.append("run.report must be 'consistent' or 'reference'")
    if not run.levels or any(not (lv > 0) for lv in run.levels):
        problems.append("run.levels must be positive weights")
    if run.chunk_size < 1:
        problems.append("run.chunk_size must be at least 1")
    if run.target not in TARGETS:
        problems.append(f"run.target must be one of {', '.join(TARGETS)}, not {run.target!r}")
    if run.chains < 1 or run.thin < 1 or run.burn_in < 0 or run.proposal_size < 1:
        problems.append("run.chains, run.thin and run.proposal_size must be >= 1 and run.burn_in >= 0")
    if run.beta <= 0:
        problems.append("run.beta must be positive")
    if run.condition not in CONDITIONS:
        problems.append(f"run.condition must be one of {', '.join(CONDITIONS)}, not {run.condition!r}")
    if run.condition == "emg_constrained":
        if not cfg.emg.channels:
            problems.append("condition emg_constrained needs [emg.channels] (channel = [muscles])")
        if not (cfg.emg.file or t.emg):
            problems.append("condition emg_constrained needs an EMG file (trial.emg or emg.file)")
    if not cfg.emg.tolerance > 0:
        problems.append("emg.tolerance must be positive")
    for channel, muscles in cfg.emg.channels.items():
        if not isinstance(muscles, (list, tuple)) or not muscles:
            problems.append(f"emg.channels.{channel} must be a list of muscle names")
    eff = cfg.effects
    if eff.active and not eff.label:
        problems.append("[effects] needs a label (it names the changed trial in the results)")
    if any(not isinstance(v, (int, float)) or v <= 0 for v in eff.strength.values()):
        problems.append("[effects] strength factors must be positive numbers")
    if eff.strength_leg not in ("", "l", "r", "both"):
        problems.append("effects.strength_leg must be 'both', 'l', 'r' or '' (the analysed leg)")
    if problems:
        raise ConfigError(f"{cfg.source or cfg.name}: " + "; ".join(problems))


#: named sets of changes to a configuration
PRESETS = {
    # reproduce OpenSim's StaticOptimization tool: its muscle treatment, kinematics processing,
    # acceleration matching under the couplers, activation bounds; inverse dynamics from the same
    # kinematics (the tool matches accelerations, so no ID file enters)
    "opensim-so": {"model": {"muscle_model": "opensim_so", "kinematics": "opensim", "coupled": "project",
                             "activation_floor": "min_activation"},
                   "trial": {"inverse_dynamics": "compute"}},
}


def apply_preset(cfg: RunConfig, preset: str | None) -> RunConfig:
    if not preset:
        return cfg
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    changes = PRESETS[preset]
    out = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **changes.get("model", {})),
                              trial=dataclasses.replace(cfg.trial, **changes.get("trial", {})))
    validate(out)
    return out


def stable_hash(obj: Any) -> str:
    """Hash of a JSON-able object, independent of key order."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()
