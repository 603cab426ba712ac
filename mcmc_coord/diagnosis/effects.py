"""The effect library: unmodelled effects as parameterised changes, each applied where it belongs.

Every effect has a stable name, a parameter with its range, and ``simulate(ctx, values)`` that
returns the analysed leg's hip, knee and ankle resultant contact forces (newtons) and the
activations for a grid of parameter values, as one batched solve where the solver allows it.

| name                    | kind      | parameter | range       | applied in                                      |
|-------------------------|-----------|-----------|-------------|-------------------------------------------------|
| strength:<group>        | physical  | scale     | 0.3 - 2     | solver: max isometric force of the group's muscles (exact for Millard muscles) |
| passive_force           | physical  | scale     | 0 - 3       | solver: passive fibre force scaled (tables as prepared) |
| tendon_compliance       | physical  | rigid     | {0, 1}      | prepare: every tendon rigid (a second prepared trial) |
| electromechanical_delay | physical  | delay_s   | 0 - 0.12 s  | EMG targets: activations compared with the EMG d seconds earlier |
| cost_exponent           | objective | p         | 1.2 - 4.5   | solver: sum w a^p (iteratively reweighted QPs)  |
| jcf_penalty             | objective | alpha     | 0 - 50, widened x4 up to 3200 while the fit sits at the top | solver: + alpha |F_knee|^2 / BW^2 (a QP, qpsolvers path) |
| coordination            | objective | sample    | Monte Carlo set | solver: the weight vector of the band that fits best |
| emg_tracking            | objective | tolerance | 0.02 - 0.5  | solver: EMG-mapped activations within the tolerance of their EMG (trials with EMG) |

"physical" effects change the musculoskeletal model or the measurement; "objective" effects change
what the optimisation minimises or how muscles are coordinated. They are ranked apart.

Muscle groups (``strength:...``) are the moment-arm groups and the anatomical (name) groups of
``mcmc_coord.effects`` that have members in every diagnosed trial, for the analysed leg. The EMG
effects join the library when the trials have EMG.
"""
from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np

from ..curves import joint_for
from ..effects import ANATOMICAL, GROUPS, all_groups
from ..solve import ContactTerm, SOProblem
from ..solve import simulate as simulate_problem
from ..trial import PreparedTrial

KINDS = ("hip", "knee", "ankle")


@dataclass
class TrialContext:
    """One trial as the diagnosis sees it: the base prepared trial, solver bounds, lazily the
    variants that need their own prepare, and the Monte Carlo weight set."""

    trial: PreparedTrial
    bounds: tuple | None = None
    variants: dict[str, Callable[[], PreparedTrial]] = field(default_factory=dict)
    mc_weights: np.ndarray | None = None
    emg: np.ndarray | None = None  # (F, M) EMG-derived activations (NaN unmapped), where the trial has EMG
    _cache: dict = field(default_factory=dict)
    _sims: dict = field(default_factory=dict)

    @property
    def joints(self) -> dict[str, str]:
        return {k: joint_for(self.trial.joints, k, self.trial.leg) for k in KINDS}

    def variant(self, name: str) -> PreparedTrial:
        if name not in self._cache:
            self._cache[name] = self.variants[name]()
        return self._cache[name]

    def simulation(self, key: tuple, solve: Callable[[], Simulation]) -> Simulation:
        """``solve()`` once per ``key`` (an effect's name and the exact batch of values it solves):
        the same batch on the same trial gives the same numbers, so a repeat is looked up. Repeats:
        the coordination set (the Monte Carlo band, then the effect), a fold's refit solved again
        for its held-out metrics, the values a widened range shares with the range before. Only
        the same batch: the solver's round-off depends on which rows share a batch."""
        if key not in self._sims:
            self._sims[key] = solve()
        return self._sims[key]


@dataclass
class Simulation:
    """Results for G parameter values: loads[kind] (G, F) newtons, activations (G, F, M)."""

    loads: dict[str, np.ndarray]
    activations: np.ndarray


def simulate_weights(trial: PreparedTrial, weights: np.ndarray, bounds, **kw) -> Simulation:
    """The weighted SO of (S, M) ``weights`` under ``bounds``; ``kw``: further ``SOProblem``
    fields (strength, exponent, contact, ...). Loads per joint kind (S, F) N, activations (S, F, M)."""
    sim = simulate_problem(trial, SOProblem(weights, bounds=bounds, **kw))
    return Simulation(loads_by_kind(trial, sim.loads), sim.solution.activations)


def loads_by_kind(trial: PreparedTrial, loads, kinds: tuple[str, ...] = KINDS) -> dict[str, np.ndarray]:
    """(S, F) N per joint kind of the analysed leg (``contact.JointLoads`` resultants), and the
    analysed knee's compartments (``knee_medial``, ``knee_lateral``: the two-point split) where
    the run has them: what a measured kind is scored against, in the diagnosis and the alpha-sweep.
    ``kinds``: the joint kinds to give (a trial may lack some)."""
    joints = {k: joint_for(trial.joints, k, trial.leg) for k in kinds}
    out = {k: loads.resultant[:, :, trial.joints.index(j)] for k, j in joints.items()}
    split = loads.compartments().get(joints["knee"]) if "knee" in joints else None
    if split is not None:
        out["knee_medial"], out["knee_lateral"] = split
    return out


@dataclass(frozen=True)
class Effect:
    """One parameterised change. ``kind``: "physical" (model or measurement) or "objective" (what
    the optimisation minimises, coordination); ``max_high``: the range's top may be widened (x4 at
    a time) up to this while the fit sits at the top edge (None: fixed range)."""

    name: str
    parameter: str
    low: float
    high: float
    neutral: float
    discrete: bool = False
    batched: bool = True
    kind: str = "physical"
    max_high: float | None = None
    #: simulate needs a second prepared trial (``TrialContext.variant``): solved in this process only
    needs_variant = False

    def grid(self, n: int = 25) -> np.ndarray:
        return np.linspace(self.low, self.high, n)

    def simulate(self, ctx: TrialContext, values: np.ndarray) -> Simulation:
        raise NotImplementedError


@dataclass(frozen=True)
class Strength(Effect):
    group: str = ""

    def factors(self, trial: PreparedTrial, values: np.ndarray) -> np.ndarray:
        return np.where(group_mask(trial, self.group)[None, :], np.asarray(values, float)[:, None], 1.0)

    def simulate(self, ctx, values):
        t = ctx.trial
        return ctx.simulation(_key(self, values), lambda: simulate_weights(
            t, np.ones((len(values), t.n_muscles)), ctx.bounds, strength=self.factors(t, values)))


_GROUPS: dict[int, tuple[dict, dict]] = {}  # id(trial) -> (its groups, masks asked so far), while it lives


def group_mask(trial: PreparedTrial, group: str) -> np.ndarray:
    """(M,) read-only bool: the muscles of ``group`` (``effects.all_groups``) in ``trial``; the
    groups found once per trial object (a search asks a thousand times; a prepared trial is not
    changed in place: a changed one is a new object, ``dataclasses.replace``)."""
    if id(trial) not in _GROUPS:
        _GROUPS[id(trial)] = all_groups(trial), {}
        weakref.finalize(trial, _GROUPS.pop, id(trial), None)  # gone before the id can be reused
    groups, masks = _GROUPS[id(trial)]
    if group not in masks:
        members = set(groups.get(group, ()))
        masks[group] = np.array([m in members for m in trial.muscles])
        masks[group].flags.writeable = False
    return masks[group]


@dataclass(frozen=True)
class CostExponent(Effect):
    def simulate(self, ctx, values):
        t = ctx.trial
        return ctx.simulation(_key(self, values), lambda: simulate_weights(
            t, np.ones((len(values), t.n_muscles)), ctx.bounds, exponent=np.asarray(values, float)))


@dataclass(frozen=True)
class PassiveForce(Effect):
    def simulate(self, ctx, values):
        return _stack([ctx.simulation(_key(self, [v]), lambda v=v: simulate_weights(
            dataclasses.replace(ctx.trial, passive_force=ctx.trial.passive_force * v),
            np.ones((1, ctx.trial.n_muscles)), ctx.bounds)) for v in values])


@dataclass(frozen=True)
class TendonCompliance(Effect):
    needs_variant = True

    def grid(self, n: int = 25) -> np.ndarray:
        return np.array([0.0, 1.0])

    def simulate(self, ctx, values):
        def solve(v):
            trial = ctx.variant("rigid") if v >= 0.5 else ctx.trial
            return simulate_weights(trial, np.ones((1, trial.n_muscles)), ctx.bounds)

        return _stack([ctx.simulation(_key(self, [v]), lambda v=v: solve(v)) for v in values])


@dataclass(frozen=True)
class JcfPenalty(Effect):
    """``alpha |F_knee|^2 / BW^2`` added to the objective (Amiri and Bull 2022 used ``alpha |F| / BW``;
    the square keeps the problem smooth and convex): ``solve.ContactTerm(form="squared")``."""

    def simulate(self, ctx, values):
        t = ctx.trial
        ones = np.ones((1, t.n_muscles))
        return _stack([ctx.simulation(_key(self, [v]), lambda v=v: simulate_weights(
            t, ones, ctx.bounds, contact=ContactTerm(ctx.joints["knee"], "squared", float(v)))) for v in values])


@dataclass(frozen=True)
class Coordination(Effect):
    def grid(self, n: int = 25) -> np.ndarray:
        return np.arange(self.high + 1, dtype=float)

    def simulate(self, ctx, values):
        t = ctx.trial
        idx = np.asarray(values, dtype=int)
        return ctx.simulation(_key(self, idx), lambda: simulate_weights(t, ctx.mc_weights[idx], ctx.bounds))


@dataclass(frozen=True)
class ElectromechanicalDelay(Effect):
    """Activations lag the EMG: compare a(t + d) with EMG(t) (the measurement side of the
    activation dynamics; only for EMG targets)."""

    def simulate(self, ctx, values):
        base = ctx.simulation(("plain", b""), lambda: simulate_weights(ctx.trial, np.ones((1, ctx.trial.n_muscles)),
                                                                        ctx.bounds))
        t = ctx.trial.time
        acts = np.stack([np.stack([np.interp(t + d, t, base.activations[0][:, m]) for m in range(ctx.trial.n_muscles)], axis=1)
                         for d in values])
        return Simulation({k: np.repeat(v, len(values), axis=0) for k, v in base.loads.items()}, acts)


@dataclass(frozen=True)
class EmgTracking(Effect):
    """EMG-constrained SO: the EMG-mapped muscles' activations within ``tolerance`` of their EMG
    (only for trials with EMG)."""

    def simulate(self, ctx, values):
        return _stack([ctx.simulation(_key(self, [tol]), lambda tol=tol: self._solve(ctx, tol)) for tol in values])

    def _solve(self, ctx, tol: float) -> Simulation:
        lb = np.where(np.isnan(ctx.emg), 0.0, np.clip(ctx.emg - tol, 0, 1))
        ub = np.where(np.isnan(ctx.emg), 1.0, np.clip(ctx.emg + tol, 0, 1))
        if ctx.bounds is not None:  # within the run's own bounds (floor, or its EMG band)
            lb = np.maximum(lb, ctx.bounds[0])
            ub = np.maximum(np.minimum(ub, ctx.bounds[1]), lb)
        return simulate_weights(ctx.trial, np.ones((1, ctx.trial.n_muscles)), (lb, ub))


def _key(effect: Effect, values) -> tuple:
    """The memo key of one solve: the effect's name and its batch of values, as exact bytes."""
    return effect.name, np.asarray(values, dtype=float).tobytes()


def _stack(parts: list[Simulation]) -> Simulation:
    return Simulation({k: np.concatenate([p.loads[k] for p in parts]) for k in parts[0].loads},
                      np.concatenate([p.activations for p in parts]))


#: strength range: wide enough that plausible weakness (to 30 %) and hypertrophy (to 2x) sit inside
STRENGTH_RANGE = (0.3, 2.0)


def common_groups(trials: list[PreparedTrial]) -> list[str]:
    """Muscle groups with members in every trial (analysed leg), moment-arm groups first."""
    names = [g for g in (*GROUPS, *ANATOMICAL)]
    present = [set(g for g, m in all_groups(t).items() if m) for t in trials]
    return [g for g in names if all(g in p for p in present)]


def library(mc_samples: int = 0, with_penalty: bool = True, with_tendon: bool = True, emg: str = "",
            groups: list[str] | None = None) -> list[Effect]:
    """Every effect of the registry, in a stable order (``with_tendon=False`` when the trials'
    tendons are rigid already: the effect would change nothing). ``emg``: "target" when EMG is the
    measurement (adds the electromechanical delay), "available" when the trials have EMG besides
    the measured loads (adds EMG tracking). ``groups``: the strength groups (default: the moment-arm
    groups; ``common_groups`` adds the anatomical ones present in the trials)."""
    lo, hi = STRENGTH_RANGE
    effects: list[Effect] = [Strength(f"strength:{g}", "scale", lo, hi, 1.0, group=g) for g in (groups or GROUPS)]
    effects.append(CostExponent("cost_exponent", "p", 1.5, 4.0, 2.0, kind="objective"))  # at 1.2-4.5 IRLS failed on an Uhlrich frame
    if with_penalty:
        effects.append(JcfPenalty("jcf_penalty", "alpha", 0.0, 50.0, 0.0, batched=False, kind="objective",
                                  max_high=3200.0))
    effects.append(PassiveForce("passive_force", "scale", 0.0, 3.0, 1.0, batched=False))
    if with_tendon:
        effects.append(TendonCompliance("tendon_compliance", "rigid", 0.0, 1.0, 0.0, discrete=True, batched=False))
    if mc_samples:
        effects.append(Coordination("coordination", "sample", 0.0, float(mc_samples - 1), 0.0, discrete=True,
                                    kind="objective"))
    if emg == "target":
        effects.append(ElectromechanicalDelay("electromechanical_delay", "delay_s", 0.0, 0.12, 0.0, batched=False))
    if emg == "available":
        effects.append(EmgTracking("emg_tracking", "tolerance", 0.02, 0.5, 1.0, batched=False, kind="objective"))
    return effects
