"""Typed run configuration, read from TOML and validated before any work starts.

A configuration names one trial of one dataset (files relative to the dataset folder), how the
model is turned into a static-optimisation problem (tendons, reserves, contralateral leg,
coordinates left out of moment matching, joints whose reactions are mapped) and how the
Monte Carlo run samples weight vectors. Every field has the default a user would expect;
unknown keys are errors, so a typo never silently falls back to a default.

Validation (``validate``) has three layers, all before any data is read:

1. types, derived from the dataclass annotations (``check_types``): an ``int`` field takes
   integers only (not 2.5, "2" or true), a ``float`` field integers or finite floats (never a
   string, a bool, nan or inf), tuples and tables are checked element by element, ``Literal``
   fields take one of their values;
2. physical ranges, one declarative table (``RULES``): masses, frequencies, tolerances, weights,
   levels, strengths positive, counts at least 1, ...;
3. relations between fields (start < end, replay needs a weight file, ...), and names that end
   up in file and folder names (``safe_name``) or data paths that must stay in the dataset
   folder (``datasets.data_path``).

Every message names the key path (``run.samples``), the value and what is expected.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin
from .errors import ConfigError
from .specs import (ACTIVATION_C1, ACTIVATION_C2, ACTIVATION_DELAY_S, ACTIVATION_SHAPE, ASSISTED_WEIGHTS,
                    DEFAULT_INTERCONDYLAR_M, INTERCONDYLAR_RANGE_M, LENGTH_BOUNDS, ExternalForceSpec, activation_c_ok, activation_shape_ok)
from .specs import TEMPERING_DEFAULTS as TEMPERING

Condition = Literal["unconstrained", "emg_constrained"]
Sampler = Literal["iid", "mcmc", "replay", "tempering"]
CONDITIONS = get_args(Condition)
#: the named targets (string forms of one joint); ``run.target`` also takes muscle and table forms
#: (``targets.parse_target``)
TARGETS = ("uniform",) + tuple(f"{j}_{s}_{d}" for j in ("knee", "hip", "ankle", "patellofemoral")
                              for s in ("impulse", "peak") for d in ("high", "low"))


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
    leg: Literal["l", "r"]
    external_loads: str = ""  # OpenSim ExternalLoads XML; alternative to external_forces
    external_forces: tuple[ExternalForceSpec, ...] = ()
    ik_lowpass_hz: float = 6.0  # 2nd-order Butterworth, zero lag; 0 switches filtering off
    frame_stride: int = 1  # analyse every n-th row of the coordinates file (e.g. 10 for 1000 Hz data)
    emg: str = ""
    body_mass_kg: float | None = None  # default: the model's total mass

    @property
    def contralateral_leg(self) -> str:
        return "r" if self.leg == "l" else "l"


@dataclass(frozen=True)
class ModelSpec:
    tendon: Literal["compliant", "rigid"] = "compliant"  # "compliant": the reference procedure; "rigid": every tendon rigid
    contralateral: Literal["muscles", "actuators"] = "muscles"  # "muscles" keeps them; "actuators" replaces them by reserves
    skip_coordinates: tuple[str, ...] = ()
    initial_activation: float = 0.125  # tendon state of the first frame (reference implementation)
    activation_grid: int = 48  # points of the per-frame equilibrium tables (compliant tendons)
    # "all": every muscle x matched coordinate from computeMomentArm, as the reference
    # implementation and OpenSim's own dynamics see them (the wrapping solver reports
    # sub-millimetre arms of the gastrocnemii about hip and pelvis); "crossing": only the
    # coordinates a muscle's path anatomically spans (fewer OpenSim calls, smaller blocks)
    moment_arms: Literal["all", "crossing"] = "all"
    # "equilibrium": the muscles' own model, equilibrated (compliant tendons as the reference
    # implementation); "opensim_so": what OpenSim's StaticOptimization tool uses (rigid-tendon
    # active fibre force per unit activation, its pennation projection, no passive force)
    muscle_model: Literal["equilibrium", "opensim_so"] = "equilibrium"
    # "filtfilt": Butterworth forwards-backwards + central differences (the reference
    # implementation); "opensim": OpenSim's AnalyzeTool (padded IIR low-pass, quintic GCV splines)
    kinematics: Literal["filtfilt", "opensim"] = "filtfilt"
    # "skip": coupled coordinates (the patella's) are left out of moment matching; "project": their
    # generalised force is added to the independent coordinate through the coupler (what OpenSim's
    # StaticOptimization does by matching accelerations under the constraints)
    coupled: Literal["skip", "project"] = "skip"
    # lower bound of muscle activations in the optimisation: "zero" (the reference implementation)
    # or "min_activation" (the muscle's minimum, as OpenSim's StaticOptimization uses)
    activation_floor: Literal["zero", "min_activation"] = "zero"


@dataclass(frozen=True)
class ReserveSpec:
    ipsilateral_strength: float = 1.0
    contralateral_strength: float = 100.0  # used when the contralateral muscles are replaced
    residual_strength: float = 100.0  # pelvis, lumbar and any coordinate no muscle crosses
    weight: float = 1.0
    # an OpenSim actuator file (ForceSet XML, as OpenSim's tools take it, e.g. "0_xml/ForceSet.xml"):
    # each coordinate's reserve gets the optimal force of the file's CoordinateActuator on it
    actuators: str = ""
    # a muscle-crossed coordinate the file lacks: "default" = the configured strength above,
    # "error" = refuse the configuration (residual coordinates always fall back to residual_strength)
    actuators_missing: Literal["default", "error"] = "default"


@dataclass(frozen=True)
class ReactionSpec:
    joints: tuple[str, ...] = ()  # empty: hip, knee, patellofemoral and ankle of both legs
    on: Literal["child", "parent"] = "child"
    expressed_in: Literal["child", "parent", "ground"] = "child"
    # distance between the knee's medial and lateral contact points (m), centred on the joint
    # centre: the medial/lateral split of the knee force (contact.compartment_forces)
    knee_intercondylar_m: float = DEFAULT_INTERCONDYLAR_M


@dataclass(frozen=True)
class RunSpec:
    samples: int = 10_000
    sampler: Sampler = "iid"
    seed: int = 0
    condition: Condition = "unconstrained"
    # reserves above this flag a solution (``mcmc_coord.feasibility``): "auto" = max(2 N.m, 1.1 x the
    # unconstrained run's largest analysed-leg reserve), a number of N.m, or "P%" of each
    # coordinate's inverse-dynamics peak; it changes no result (it is left out of the run's plan)
    reserve_threshold: float | str = "auto"
    report: Literal["consistent", "reference"] = "consistent"  # "consistent": forces that match the moments; "reference": post-hoc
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
    # a string (knee_impulse_low, hip_peak_high, force:glmed_impulse_high) or a table
    # {joint|terms|muscles, statistic, direction}; see mcmc_coord.targets
    target: str | dict[str, Any] = "uniform"
    beta: float = 10.0
    # replica exchange (sampler = "tempering", mcmc_coord.tempering): `chains` ensembles of `rungs`
    # replicas; every step solves chains x (edge_rungs + rungs) proposals in `pieces` parallel batches
    # (so run.samples must be a multiple of that; a chunk file is a block of steps, edge_run.BLOCK_STEPS);
    # neighbouring rungs try to swap every `swap_every` steps; inverse temperatures run from 1 (the
    # target) to beta_min, spaced
    # geometrically or adapted toward equal swap rates during the first adapt_fraction of the steps
    # (then frozen; those steps are left out of the chain diagnostics, their solutions are kept)
    rungs: int = TEMPERING.rungs
    # replicas colder than the target (inverse temperatures geometric from beta_max down to 1,
    # fixed): they sample the target tilted further toward the edge and reach past it, while the
    # rung at 1 (the cold chain of the diagnostics) still samples the target exactly
    edge_rungs: int = TEMPERING.edge_rungs
    beta_max: float = TEMPERING.beta_max
    swap_every: int = TEMPERING.swap_every
    ladder: Literal["adaptive", "geometric"] = TEMPERING.ladder
    beta_min: float = TEMPERING.beta_min
    adapt_fraction: float = 0.2
    pieces: int = 2
    # "marginal": changed muscles draw levels from the rung's learned level frequencies
    # (Hastings-corrected; mixes far better on near-additive statistics); "surrogate": from an
    # additive fit of the target to every proposal solved while adapting, raised to
    # proposal_tilt x the rung's beta (tilt > 1 proposes past the target; the chain stays exact);
    # "uniform": symmetric
    proposal: Literal["marginal", "surrogate", "uniform"] = TEMPERING.proposal
    proposal_tilt: float = TEMPERING.proposal_tilt

    @property
    def tempering_batch(self) -> int:
        """Solves per replica-exchange step: every replica of every chain."""
        return self.chains * (self.edge_rungs + self.rungs)


@dataclass(frozen=True)
class EMGSpec:
    """Measured EMG and how it maps to muscles (see ``mcmc_coord.emg``)."""

    file: str = ""  # default: trial.emg
    channels: dict[str, tuple[str, ...]] = field(default_factory=dict)  # channel -> [muscles]
    # amplitude factor per channel on the processed EMG (``mcmc_coord.emg_scale``): "none" (1), a
    # table channel -> factor, or "fit": fitted once per subject, on calibration stances held out
    # from the analysed one (``calibration_strides`` of them; the analysed stance itself, flagged
    # in-sample, when the recording holds no other), within ``scale_bounds``, then fixed for the run
    scale: dict[str, float] | Literal["fit", "none"] = "none"
    scale_bounds: tuple[float, float] = (0.2, 5.0)
    calibration_strides: int = 2
    # "held_out": fit on stances other than the analysed one (the analysed one when there is no
    # other); "analysed": fit on the analysed stance itself (in-sample; recorded as such)
    scale_calibration: Literal["held_out", "analysed"] = "held_out"
    scale_reserve_weight: float = 1000.0  # the fit's reserve weight (heavy: feasibility first)
    scale_gamma: float = 10.0  # the fit's weight of (a - s EMG)^2 (ties between equally feasible scales)
    # the fit's effort weight of muscles no channel drives: "max_level" (the run's highest weight
    # level, 100) asks the banded muscles to carry the moments even where a sample makes the
    # others expensive, so the reserves stay low over the whole weight space; or a number
    scale_unmapped_weight: float | Literal["max_level"] = "max_level"
    # raw EMG (``processing = "raw"``): the Monte Carlo seed's chain (``mcmc_coord.emg_processing``):
    # band-pass, full-wave rectification, low-pass, normalisation to each channel's maximum over
    # ``normalise_over`` (the subject's trials: EMG files in the dataset; default: this file);
    # "processed" (the default) takes the file as envelopes already normalised
    processing: Literal["processed", "raw"] = "processed"
    bandpass_hz: tuple[float, float] = (30.0, 300.0)
    lowpass_hz: float = 6.0
    normalise_over: tuple[str, ...] = ()
    electromechanical_delay_s: float = 0.0  # raw route: the envelope at t drives the muscle at t + delay
    tolerance: float = 0.02  # |a - emg| <= tolerance in the emg_constrained condition
    activation_dynamics: bool = False  # the EMG-informed HJCF paper, eqs. 1-2 on the EMG before synchronisation
    c1: float = ACTIVATION_C1  # activation dynamics' parameters: emg.ActivationDynamics, defaults in specs
    c2: float = ACTIVATION_C2
    shape: float = ACTIVATION_SHAPE
    delay_s: float = ACTIVATION_DELAY_S
    # EMG-assisted mode (the EMG-informed HJCF paper, eq. 5): weights of the moment error (per N.m^2), of the squared
    # activations and of the squared EMG deviation
    assisted_alpha: float = ASSISTED_WEIGHTS[0]
    assisted_beta: float = ASSISTED_WEIGHTS[1]
    assisted_gamma: float = ASSISTED_WEIGHTS[2]
    # the published MATLAB implementation's optional pair constraints, applied in the emg_constrained
    # condition (``mcmc_coord.emg.pair_ties``): ratio_pairs = [[m1, m2, ratio], ...] holds
    # a_m1 = ratio * a_m2 exactly, ratio a positive number or "emg" (EMG_m1 / EMG_m2 per frame, the
    # MATLAB EMG1/(EMG1+EMG2) fraction); equal_pairs = [[m1, m2], ...] holds a_m1 = a_m2. An "emg"
    # pair is dropped at frames where EMG_m1 + EMG_m2 <= ratio_threshold (MATLAB's emgSumThreshold)
    # or either EMG is zero. A muscle may appear in one pair only.
    ratio_pairs: tuple[tuple[str | float, ...], ...] = ()
    equal_pairs: tuple[tuple[str, ...], ...] = ()
    ratio_threshold: float = 0.0

    def __post_init__(self):  # TOML gives nested lists; keep the frozen spec hashable
        for name in ("ratio_pairs", "equal_pairs"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                object.__setattr__(self, name, tuple(tuple(v) if isinstance(v, (list, tuple)) else v for v in value))
        for name in ("scale_bounds", "bandpass_hz", "normalise_over"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))


@dataclass(frozen=True)
class ContactSpec:
    """A joint-contact-force term in the SO objective (Amiri and Bull 2022, eq. 1, FreeBody):
    ``sum w a^2 + alpha * |F_joint| / BW`` (form "linear", as the paper) or
    ``+ alpha * |F_joint|^2 / BW^2`` (form "squared"); alpha = 0 switches it off (plain SO)."""

    joint: Literal["hip", "knee"] = "hip"  # the analysed leg's joint
    form: Literal["linear", "squared"] = "linear"
    alpha: float = 0.0


@dataclass(frozen=True)
class ObjectiveSpec:
    """Terms added to the weighted-SO objective of runs and modes (see ``mcmc_coord.solve``)."""

    contact: ContactSpec = field(default_factory=ContactSpec)

    @property
    def active(self) -> bool:
        return self.contact.alpha > 0


@dataclass(frozen=True)
class CalibratedSpec:
    """Per-muscle results of ``mcmc-coord calibrate --write-config`` (the EMG-informed HJCF paper):
    factors on the maximum isometric force of named muscles, applied by every solve of runs (the
    Markov samplers' target solves too), modes and diagnose (exact for Millard muscles); factors on
    the optimal fibre and tendon slack lengths, applied by ``workflows.prepare.prepare`` (OpenSim
    re-tabulates those muscles' tables), so every workflow gets them. ``source`` says what
    produced them."""

    strength: dict[str, float] = field(default_factory=dict)  # muscle -> factor on max isometric force
    fibre_length: dict[str, float] = field(default_factory=dict)  # muscle -> factor on optimal fibre length
    tendon_slack_length: dict[str, float] = field(default_factory=dict)  # muscle -> factor on tendon slack length
    source: str = ""

    @property
    def active(self) -> bool:
        return bool(self.strength or self.lengths)

    @property
    def lengths(self) -> dict[str, tuple[float, float]]:
        """muscle -> (fibre, tendon slack) factors of every muscle either names (1 for the other)."""
        names = sorted(set(self.fibre_length) | set(self.tendon_slack_length))
        return {m: (float(self.fibre_length.get(m, 1.0)), float(self.tendon_slack_length.get(m, 1.0)))
                for m in names}


@dataclass(frozen=True)
class EffectSpec:
    """Changes applied to the prepared trial before solving (see ``mcmc_coord.effects``)."""

    label: str = ""  # appended to the trial name in the results: "<trial>+<label>"
    strength: dict[str, float] = field(default_factory=dict)  # muscle group -> factor on max isometric force
    strength_leg: Literal["both", "l", "r", ""] = "both"  # "both", "l", "r", or "" for the analysed leg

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
    objective: ObjectiveSpec = field(default_factory=ObjectiveSpec)
    calibrated: CalibratedSpec = field(default_factory=CalibratedSpec)
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        # the [calibrated] lengths only when set: an uncalibrated configuration's dict (a run's
        # recorded settings and plan, which a resume must match) is what it was before they existed
        for key in ("fibre_length", "tendon_slack_length"):
            if not out["calibrated"][key]:
                del out["calibrated"][key]
        return out

    def with_run(self, **changes) -> RunConfig:
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))


def _build(cls, table: dict, where: str):
    """The section's dataclass from its TOML table; only unknown and missing keys are checked here
    (types and ranges are ``validate``'s, so CLI overrides get the same checks)."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, not {table!r}")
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


SECTIONS = ("trial", "model", "reserves", "reactions", "run", "effects", "emg", "objective", "calibrated")


def _build_objective(table, where: str = "objective") -> ObjectiveSpec:
    """[objective] with its nested ``contact = {joint, form, alpha}`` table."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, not {table!r}")
    table = dict(table)
    contact = table.pop("contact", {})
    spec = _build(ObjectiveSpec, table, where)
    return dataclasses.replace(spec, contact=_build(ContactSpec, contact, f"{where}.contact"))


def config_from_dict(raw: dict, source: str = "") -> RunConfig:
    raw = dict(raw)
    unknown = sorted(set(raw) - {"name", *SECTIONS})
    if unknown:
        raise ConfigError(f"{source}: unknown section(s): {', '.join(unknown)}")
    if "trial" not in raw:
        raise ConfigError(f"{source}: missing [trial] section")
    if not isinstance(raw["trial"], dict):
        raise ConfigError(f"{source}: [trial] must be a table")
    trial_raw = dict(raw["trial"])
    forces_raw = trial_raw.pop("external_forces", [])
    if not isinstance(forces_raw, list):
        raise ConfigError(f"{source}: trial.external_forces must be [[trial.external_forces]] tables")
    forces = tuple(_build(ExternalForceSpec, f, "trial.external_forces") for f in forces_raw)
    trial = _build(TrialSpec, {**trial_raw}, "trial")
    trial = dataclasses.replace(trial, external_forces=forces)
    cfg = RunConfig(
        name=raw.get("name") or Path(source).stem or trial.name,  # not str(): a number is reported
        trial=trial,
        model=_build(ModelSpec, raw.get("model", {}), "model"),
        reserves=_build(ReserveSpec, raw.get("reserves", {}), "reserves"),
        reactions=_build(ReactionSpec, raw.get("reactions", {}), "reactions"),
        run=_build(RunSpec, raw.get("run", {}), "run"),
        effects=_build(EffectSpec, raw.get("effects", {}), "effects"),
        emg=_build(EMGSpec, raw.get("emg", {}), "emg"),
        objective=_build_objective(raw.get("objective", {})),
        calibrated=_build(CalibratedSpec, raw.get("calibrated", {}), "calibrated"),
        source=source,
    )
    validate(cfg)
    return cfg


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Read and validate a TOML configuration; ``overrides`` maps dotted keys (``run.samples``,
    ``emg.tolerance``) to values that replace the file's before validation."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"configuration file not found: {path} (the shipped ones: `mcmc-coord configs list`, "
                          "then `mcmc-coord configs copy NAME .`)")
    raw = read_toml(path)
    for key, value in (overrides or {}).items():
        _set_dotted(raw, key, value)
    return config_from_dict(raw, str(path))


def read_toml(path: Path, what: str = "configuration") -> dict:
    """A TOML file's table; a file that is not UTF-8 or not TOML is one ``ConfigError`` line."""
    try:
        return tomllib.loads(Path(path).read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text {what} file (byte {exc.start} is not UTF-8)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} file ({exc.strerror})") from None


def _set_dotted(raw: dict, key: str, value: Any) -> None:
    *sections, leaf = key.split(".")
    table = raw
    for name in sections:
        table = table.setdefault(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"--set {key}: {name} is not a section")
    table[leaf] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with a TOML value (``run.samples=500``, ``run.levels=[1, 10]``); a value that is
    not TOML is taken as a string (``trial.leg=l``)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set expects key=value (e.g. run.samples=500), got {text!r}")
    if any(not part.strip() for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: the key {key.strip()!r} has an empty part; give a dotted key such as "
                          "run.samples")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key.strip(), parsed


# --- layer 1: types from the annotations -------------------------------------------------------


def _describe(tp) -> str:
    """What a value of annotation ``tp`` looks like, for messages."""
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(map(repr, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    if origin is tuple:
        return f"a list of {_plural(args[0])}"
    if origin is dict:
        return f"a table of {_plural(args[1])}"
    return {int: "an integer", float: "a finite number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _plural(tp) -> str:
    if get_origin(tp) is tuple:
        return f"lists of {_plural(get_args(tp)[0])}"
    return {int: "integers", float: "finite numbers", str: "strings"}.get(tp, _describe(tp))


def _show(value) -> str:
    """A value as the TOML file spelled it (lists, true/false), for messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    return repr(value)


def _type_ok(value, tp) -> bool:
    """Shallow: containers are checked element by element in ``_type_problems``."""
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:
        return True
    if origin is Literal:
        return isinstance(value, str) and value in args
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:  # bool is an int subclass: `samples = true` must not mean 1
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:  # nan and inf pass every `> 0` test the wrong way, so they stop here
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, dict)
    if dataclasses.is_dataclass(tp):
        return isinstance(value, tp)
    return isinstance(value, tp)


def _type_problems(value, tp, key: str) -> list[str]:
    if not _type_ok(value, tp):
        return [f"{key} must be {_describe(tp)}, not {_show(value)}"]
    origin, args = get_origin(tp), get_args(tp)
    if dataclasses.is_dataclass(value):
        return check_types(value, key)
    if origin is tuple:
        return [p for i, v in enumerate(value) for p in _type_problems(v, args[0], f"{key}[{i}]")]
    if origin is dict:
        return [p for k, v in value.items() for p in
                _type_problems(k, str, f"{key} key") + _type_problems(v, args[1], f"{key}.{k}")]
    return []


def check_types(obj, where: str = "") -> list[str]:
    """Every field of the dataclass ``obj`` (recursively) against its annotation."""
    hints = typing.get_type_hints(type(obj))
    out = []
    for f in dataclasses.fields(obj):
        out += _type_problems(getattr(obj, f.name), hints[f.name], f"{where}.{f.name}" if where else f.name)
    return out


# --- layer 2: physical ranges --------------------------------------------------------------------


@dataclass(frozen=True)
class Rule:
    """``key`` (a dotted path into RunConfig) must satisfy ``ok``; ``each``: every element of a
    list, or every value of a table, must."""

    key: str
    ok: Callable[[Any], bool]
    expected: str
    each: bool = False


def _positive(v) -> bool:
    return v > 0


#: the span of weights, strengths and factors the float64 solver takes: a weight of 1e-300 or a
#: strength of 1e308 passes "positive" but overflows or makes the problem singular (NaN, a solver
#: failure after the prepare). Six decades either side of 1 hold every published setting.
SOLVER_SPAN = (1e-6, 1e6)
#: the most weight vectors one run holds: its weights (samples x muscles x 8 bytes) stay in
#: memory while the chunks are made (1e7 x 80 muscles: 6.4 GB)
MAX_SAMPLES = 10_000_000


def _in_span(v) -> bool:
    return SOLVER_SPAN[0] <= v <= SOLVER_SPAN[1]


_SPAN = f"between {SOLVER_SPAN[0]:g} and {SOLVER_SPAN[1]:g}"


def _at_least(n):
    return lambda v: v >= n


def _threshold_problem(value):
    from .feasibility import threshold_problem  # light: numpy only

    return threshold_problem(value)


def _target_problem(value) -> str | None:
    from .target_spec import TargetError, parse_target  # light: no solver imports

    try:
        parse_target(value)
    except TargetError as exc:
        return str(exc)
    return None


_TARGET_FORMS = ("'uniform', '<joint>_<peak|impulse>_<high|low>' (hip, knee, ankle, patellofemoral), "
                 "'force:<muscle>[+<muscle>]_<peak|impulse>_<high|low>' or a table {joint|terms|muscles, "
                 "statistic, direction}")


RULES: tuple[Rule, ...] = (
    Rule("trial.body_mass_kg", lambda v: v is None or v > 0, "a positive mass in kg (or leave it out: the model's)"),
    Rule("trial.ik_lowpass_hz", _at_least(0), "a cut-off frequency >= 0 Hz (0: no filtering)"),
    Rule("trial.frame_stride", _at_least(1), "at least 1"),
    Rule("model.initial_activation", lambda v: 0 < v <= 1, "an activation in (0, 1]"),
    Rule("model.activation_grid", _at_least(8), "at least 8 grid points"),
    Rule("reserves.ipsilateral_strength", _in_span, f"a positive strength (N.m per unit control) {_SPAN}"),
    Rule("reserves.contralateral_strength", _in_span, f"a positive strength (N.m per unit control) {_SPAN}"),
    Rule("reserves.residual_strength", _in_span, f"a positive strength (N.m per unit control) {_SPAN}"),
    Rule("reserves.weight", _in_span, f"a positive weight {_SPAN}"),
    Rule("run.samples", _at_least(1), "at least 1"),
    Rule("run.samples", lambda v: v <= MAX_SAMPLES, f"at most {MAX_SAMPLES:,} (their weights stay in memory; split "
         "larger runs by seed)"),
    Rule("run.seed", _at_least(0), "at least 0"),
    Rule("run.levels", bool, "a non-empty list of positive weights"),
    Rule("run.levels", _in_span, f"a positive weight {_SPAN}", each=True),
    Rule("run.chunk_size", lambda v: 1 <= v <= 100_000, "at least 1 and at most 100,000 samples per chunk"),
    Rule("run.chains", _at_least(1), "at least 1"),
    Rule("run.burn_in", _at_least(0), "at least 0"),
    Rule("run.thin", _at_least(1), "at least 1"),
    Rule("run.proposal_size", _at_least(1), "at least 1"),
    Rule("run.beta", _in_span, f"a positive inverse temperature {_SPAN}"),
    Rule("run.target", lambda v: _target_problem(v) is None, "one of " + _TARGET_FORMS),
    Rule("run.rungs", _at_least(1), "at least 1"),
    Rule("run.edge_rungs", _at_least(0), "at least 0"),
    Rule("run.beta_max", lambda v: v > 1, "an inverse temperature above 1 (the coldest edge rung's)"),
    Rule("run.swap_every", _at_least(1), "at least 1"),
    Rule("run.beta_min", lambda v: 0 < v < 1, "an inverse temperature in (0, 1) (the hottest rung's)"),
    Rule("run.proposal_tilt", _positive, "a positive factor on the rung's beta (1: the rung's own target)"),
    Rule("run.adapt_fraction", lambda v: 0 <= v <= 0.9, "a fraction of the steps in [0, 0.9]"),
    Rule("run.pieces", _at_least(1), "at least 1"),
    Rule("emg.tolerance", _positive, "a positive activation tolerance"),
    Rule("emg.scale", lambda v: isinstance(v, dict) or v in ("fit", "none"),
         "\"fit\", \"none\" or a table of channel = positive amplitude factor"),
    Rule("emg.scale_bounds", lambda v: len(v) == 2 and 0 < v[0] <= 1.0 <= v[1],
         "[lower, upper] with 0 < lower <= 1 <= upper"),
    Rule("emg.calibration_strides", _at_least(1), "at least 1"),
    Rule("emg.scale_reserve_weight", _positive, "a positive weight"),
    Rule("emg.scale_gamma", _positive, "a positive weight"),
    Rule("emg.scale_unmapped_weight", lambda v: v == "max_level" or (not isinstance(v, (str, bool)) and v > 0),
         "\"max_level\" or a positive weight"),
    Rule("emg.bandpass_hz", lambda v: len(v) == 2 and 0 < v[0] < v[1], "[low, high] with 0 < low < high (Hz)"),
    Rule("emg.lowpass_hz", _positive, "a positive cut-off (Hz)"),
    Rule("run.reserve_threshold", lambda v: _threshold_problem(v) is None,
         "\"auto\", a positive number of N.m or \"P%\" of the coordinate's ID peak"),
    Rule("emg.electromechanical_delay_s", _at_least(0), "a delay >= 0 s"),
    Rule("emg.channels", bool, "a non-empty list of muscle names", each=True),
    Rule("emg.c1", activation_c_ok, "a coefficient in (-1, 1) (stable filter)"),
    Rule("emg.c2", activation_c_ok, "a coefficient in (-1, 1) (stable filter)"),
    Rule("emg.shape", activation_shape_ok, "a shape factor A in [-3, 0]"),
    Rule("emg.delay_s", _at_least(0), "a delay >= 0 s"),
    Rule("emg.assisted_alpha", _positive, "a positive weight"),
    Rule("emg.assisted_beta", _positive, "a positive weight"),
    Rule("emg.assisted_gamma", _at_least(0), "a weight >= 0"),
    Rule("effects.strength", lambda v: 1e-3 <= v <= 1e3, "a positive factor on the maximum isometric force, between 0.001 and 1000",
         each=True),
    Rule("emg.ratio_threshold", _at_least(0), "an EMG sum >= 0"),
    Rule("emg.ratio_pairs", lambda v: len(v) == 3 and all(isinstance(m, str) for m in v[:2])
         and (v[2] == "emg" or (not isinstance(v[2], (str, bool)) and v[2] > 0)),
         "[muscle, muscle, ratio] with a positive ratio or \"emg\"", each=True),
    Rule("emg.equal_pairs", lambda v: len(v) == 2 and all(isinstance(m, str) for m in v),
         "[muscle, muscle]", each=True),
    Rule("objective.contact.alpha", lambda v: 0 <= v <= SOLVER_SPAN[1], f"a weight from 0 to {SOLVER_SPAN[1]:g} (0: no contact-force term)"),
    Rule("calibrated.strength", lambda v: 1e-3 <= v <= 1e3,
         "a positive factor on the maximum isometric force, between 0.001 and 1000", each=True),
    # the span calibration searches and OpenSim's tables were checked on (specs.LENGTH_BOUNDS)
    Rule("calibrated.fibre_length", lambda v: LENGTH_BOUNDS[0] <= v <= LENGTH_BOUNDS[1],
         f"a factor on the optimal fibre length, between {LENGTH_BOUNDS[0]} and {LENGTH_BOUNDS[1]}", each=True),
    Rule("calibrated.tendon_slack_length", lambda v: LENGTH_BOUNDS[0] <= v <= LENGTH_BOUNDS[1],
         f"a factor on the tendon slack length, between {LENGTH_BOUNDS[0]} and {LENGTH_BOUNDS[1]}", each=True),
)


def _lookup(cfg: RunConfig, key: str):
    value = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def check_ranges(cfg: RunConfig, rules: tuple[Rule, ...] = RULES) -> list[str]:
    out = []
    for rule in rules:
        value = _lookup(cfg, rule.key)
        if not rule.each:
            items = [(rule.key, value)]
        elif isinstance(value, dict):
            items = [(f"{rule.key}.{k}", v) for k, v in value.items()]
        else:
            items = [(f"{rule.key}[{i}]", v) for i, v in enumerate(value)]
        out += [f"{k} must be {rule.expected}, not {_show(v)}" for k, v in items if not rule.ok(v)]
    return out


# --- layer 3: names, paths, relations ------------------------------------------------------------

#: names that become file or folder names: no separators, no leading dot or dash, no '..'
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._+@-]*")


def safe_name_problem(value: str, key: str) -> str | None:
    """Why ``value`` cannot be a file or folder name (None if it can). '@' is allowed because
    stride windows are named ``<trial>@<start>``, '+' because effect trials are ``<trial>+<label>``."""
    if SAFE_NAME.fullmatch(value) and ".." not in value:
        return None
    return (f"{key} must be a name of letters, digits and . _ + @ - (not starting with '.' or '-', "
            f"no '..'; it becomes a file or folder name), not {value!r}")


def check_names(cfg: RunConfig) -> list[str]:
    names = {"name": cfg.name, "trial.name": cfg.trial.name, "trial.dataset": cfg.trial.dataset}
    if cfg.effects.label:
        names["effects.label"] = cfg.effects.label
    return [p for k, v in names.items() if (p := safe_name_problem(v, k))]


def data_paths(cfg: RunConfig) -> dict[str, str]:
    """Every configured path into the dataset folder, by key."""
    t = cfg.trial
    paths = {"trial.model": t.model, "trial.coordinates": t.coordinates, "trial.grf": t.grf,
             "trial.external_loads": t.external_loads, "trial.emg": t.emg, "emg.file": cfg.emg.file,
             "run.weight_file": cfg.run.weight_file, "reserves.actuators": cfg.reserves.actuators}
    if t.inverse_dynamics != "compute":
        paths["trial.inverse_dynamics"] = t.inverse_dynamics
    return {k: v for k, v in paths.items() if v}


def check_paths(cfg: RunConfig) -> list[str]:
    from .datasets import data_path

    out = []
    for key, rel in data_paths(cfg).items():
        try:
            data_path(Path("<dataset folder>"), rel, key)  # the check prepare applies to the real folder
        except ConfigError as exc:
            out.append(str(exc))
    return out


def check_relations(cfg: RunConfig) -> list[str]:
    t, run, e = cfg.trial, cfg.run, cfg.emg
    problems = []
    if not t.end > t.start:
        problems.append(f"trial window is empty: start={t.start} end={t.end} (expected start < end)")
    if bool(t.external_loads) == bool(t.external_forces):
        problems.append("give exactly one of trial.external_loads (XML) or [[trial.external_forces]]")
    if run.sampler == "replay" and not run.weight_file:
        problems.append("run.sampler = 'replay' needs run.weight_file")
    problems += _tempering_relations(run)
    if len(set(run.levels)) != len(run.levels):
        problems.append(f"run.levels must be distinct weights, not {list(run.levels)!r}")
    if run.condition == "emg_constrained":
        if not e.channels:
            problems.append("condition emg_constrained needs [emg.channels] (channel = [muscles])")
        if not (e.file or t.emg):
            problems.append("condition emg_constrained needs an EMG file (trial.emg or emg.file)")
    driven = [m for ms in e.channels.values() for m in ms]
    twice = sorted({m for m in driven if driven.count(m) > 1})
    if twice:
        problems.append(f"emg.channels drive muscle(s) from two channels: {', '.join(twice)}")
    factors = e.scale if isinstance(e.scale, dict) else {}
    bounded = len(e.scale_bounds) == 2 and all(isinstance(b, (int, float)) for b in e.scale_bounds)
    lo, hi = e.scale_bounds if bounded else (None, None)
    for k, v in factors.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            problems.append(f"emg.scale.{k} must be a finite number, not {_show(v)}")
        elif v <= 0:
            problems.append(f"emg.scale.{k} must be a positive amplitude factor, not {_show(v)}")
        elif bounded and not lo <= v <= hi:  # the same range a fitted scale keeps to
            problems.append(f"emg.scale.{k} = {_show(v)} is outside emg.scale_bounds [{_show(lo)}, {_show(hi)}]")
    unmapped = sorted(set(factors) - set(e.channels))
    if unmapped:
        problems.append(f"emg.scale names channel(s) not in emg.channels: {', '.join(unmapped)}")
    problems += _pair_relations(e)
    problems += _reaction_relations(cfg.reactions, t.leg)
    if cfg.effects.active and not cfg.effects.label:
        problems.append("[effects] needs a label (it names the changed trial in the results)")
    if (cfg.calibrated.fibre_length or cfg.calibrated.tendon_slack_length) and cfg.model.muscle_model != "equilibrium":
        problems.append("[calibrated] fibre_length / tendon_slack_length need model.muscle_model = \"equilibrium\" "
                        "(they re-tabulate its muscle tables)")
    return problems


def _reaction_relations(r: ReactionSpec, leg: str) -> list[str]:
    """Each joint listed once (twice, its result columns would clash after prepare). That the
    joints exist and include the analysed knee needs the model: ``input_checks``, before prepare."""
    twice = sorted({j for j in r.joints if r.joints.count(j) > 1})
    out = [f"reactions.joints lists {', '.join(twice)} more than once"] if twice else []
    lo, hi = INTERCONDYLAR_RANGE_M
    if not lo <= r.knee_intercondylar_m <= hi:
        out.append(f"reactions.knee_intercondylar_m = {r.knee_intercondylar_m:g} m, expected {lo:g}-{hi:g} m "
                   "(the distance between the knee's medial and lateral contact points, in metres)")
    if (r.on, r.expressed_in) != ("child", "child") and r.knee_intercondylar_m != DEFAULT_INTERCONDYLAR_M:
        out.append("reactions.knee_intercondylar_m needs reactions on child in child frame (the medial/lateral "
                   "split balances the reaction on the tibia in its own frame)")
    return out


def _pair_relations(e: EMGSpec) -> list[str]:
    """Pair constraints: two distinct muscles, each in one pair only; an "emg" ratio needs both mapped."""
    problems, seen = [], []
    mapped = {m for ms in e.channels.values() for m in ms}
    for key, pairs in (("emg.ratio_pairs", e.ratio_pairs), ("emg.equal_pairs", e.equal_pairs)):
        for k, pair in enumerate(pairs):
            if len(pair) != (3 if key == "emg.ratio_pairs" else 2):
                continue  # the range rule names it
            m1, m2 = pair[0], pair[1]
            if m1 == m2:
                problems.append(f"{key}[{k}] pairs {m1} with itself")
            if key == "emg.ratio_pairs" and pair[2] == "emg" and not {m1, m2} <= mapped:
                problems.append(f"{key}[{k}]: ratio \"emg\" needs both {m1} and {m2} in emg.channels")
            seen += [m1, m2]
    twice = sorted({m for m in seen if seen.count(m) > 1})
    if twice:
        problems.append(f"emg pair constraints name muscle(s) in more than one pair: {', '.join(twice)}")
    return problems


def _tempering_relations(run: RunSpec) -> list[str]:
    if run.sampler != "tempering":
        return []
    batch = run.tempering_batch
    problems = []
    if run.target == "uniform":
        problems.append("run.sampler = 'tempering' needs a run.target other than 'uniform' (use iid for uniform draws)")
    if run.samples % batch or run.samples < 2 * batch:
        problems.append(f"run.samples = {run.samples} must be a multiple of run.chains x (run.edge_rungs + run.rungs) = {batch} "
                        "(the solves of one step), at least two steps")
    if batch % run.pieces:
        problems.append(f"run.pieces = {run.pieces} must divide the {batch} solves of a step (equal pieces)")
    return problems


def validate(cfg: RunConfig) -> None:
    """Checks that need no data files (data-dependent checks happen in ``prepare`` and in
    ``workflows.inputs.check_inputs``). Ranges and relations are only checked on well-typed values."""
    problems = check_types(cfg)
    if not problems:
        problems = check_ranges(cfg) + check_names(cfg) + check_paths(cfg) + check_relations(cfg)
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
