"""The contact term's weight swept against a measurement: ``mcmc-coord alpha-sweep``.

Amiri and Bull 2022 (FreeBody, eq. 1) minimise ``sum (F/Fmax)^2 + alpha |HCF| / BW`` and chose
alpha = 1 "through a sensitivity analysis" (section 2.4): larger weights forced some muscle forces to
"very small non-physiological values". This workflow repeats that analysis on one configured trial:
for each alpha it solves the reference weighted SO (every weight 1, the configuration's condition,
``[calibrated]`` and ``[effects]`` applied, as a run solves it) with the ``[objective] contact``
term on the analysed leg's joint (``solve.ContactTerm``; alpha = 0 is plain SO), and scores every measured joint's
contact force with the paper's validation metrics (``metrics.validation_metrics``) over the
analysed foot's stance, as the diagnosis scores its gap. Beside them, per alpha: the penalised
joint's stance peak (BW), the analysed leg's largest reserve (N.m: a penalty can push load onto
the reserves) and the analysed-leg muscles whose stance peak activation falls below
``SILENT_ACTIVATION`` though they reach ``ACTIVE_ACTIVATION`` at the sweep's smallest alpha (the
paper's "forced to very small values"), and whether every frame's solve is certified optimal
(``SOSolution.is_optimal``; a row that is not is kept and flagged, with a warning).

``AlphaSweep.write(out)`` writes ``alpha_sweep.csv`` (one row per alpha and measured joint),
``alpha_sweep.json`` (the same with labels and units) and ``figures/alpha_sweep.svg|pdf``
(``report.alpha_sweep``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import RunConfig
from ..errors import ConfigError

#: a muscle counts as silenced at an alpha when its stance peak activation is below this ...
SILENT_ACTIVATION = 0.01
#: ... while it reached this at the sweep's smallest alpha
ACTIVE_ACTIVATION = 0.05

#: name -> (label, unit) of the columns beside the validation metrics
SWEEP_COLUMNS = {
    "alpha": ("weight of the contact term", "dimensionless"),
    "joint": ("measured joint", ""),
    "contact_peak_bw": ("penalised joint's contact force, stance peak", "BW"),
    "max_reserve_nm": ("analysed leg's largest reserve", "N.m"),
    "silenced_muscles": ("analysed-leg muscles silenced (stance peak activation < 0.01, >= 0.05 at the smallest alpha)",
                         "count"),
    "solver_optimal": ("every frame's solve certified optimal (moment and dual residuals <= 1e-6)", ""),
}


def parse_alphas(text: str) -> tuple[float, ...]:
    """``"0,0.5,1"`` -> (0.0, 0.5, 1.0): finite, >= 0, at least one, each once, sorted."""
    try:
        values = sorted({float(s) for s in str(text).split(",") if s.strip()})
    except ValueError:
        raise ConfigError(f"--alphas must be comma-separated numbers, e.g. 0,0.5,1 (got {text!r})") from None
    if not values or not all(np.isfinite(v) and v >= 0 for v in values):
        raise ConfigError(f"--alphas must be finite numbers >= 0 (got {text!r})")
    return tuple(values)


@dataclass
class AlphaSweep:
    """Rows (per alpha and measured joint) of the sweep; curves for the figure."""

    config: str
    trial: str
    contact_joint: str  # the analysed leg's joint of the term, e.g. knee_l
    form: str
    condition: str
    metrics: tuple[str, ...]
    rows: list[dict]
    pct_stance: np.ndarray  # (F_scored,)
    measured: dict[str, np.ndarray]  # kind -> (F_scored,) N
    predicted: dict[str, np.ndarray]  # kind -> (A, F_scored) N
    body_weight_n: float
    notes: list[str] = field(default_factory=list)

    @property
    def alphas(self) -> tuple[float, ...]:
        return tuple(dict.fromkeys(r["alpha"] for r in self.rows))

    def to_dict(self) -> dict:
        from ..metrics import VALIDATION_METRICS

        labels = {**SWEEP_COLUMNS, **{n: VALIDATION_METRICS[n] for n in self.metrics}}
        return {"config": self.config, "trial": self.trial, "contact_joint": self.contact_joint, "form": self.form,
                "objective": f"sum w a^2 + alpha |F_{self.contact_joint}|{'^2 / BW^2' if self.form == 'squared' else ' / BW'}",
                "condition": self.condition, "alphas": list(self.alphas), "body_weight_n": self.body_weight_n,
                "columns": {n: {"label": lab, "unit": unit} for n, (lab, unit) in labels.items()},
                "rows": self.rows, "notes": self.notes}

    def write(self, out) -> list[Path]:
        from ..report.alpha_sweep import write_alpha_sweep

        return write_alpha_sweep(self, Path(out))


def sweep_trial(cfg: RunConfig, cache=None, log=print):
    """(configuration with its EMG scales resolved, prepared trial with ``[effects]`` applied): the
    model every alpha is solved on, as a run solves it."""
    from ..effects import apply_effects
    from .prepare import prepare

    log(f"preparing {cfg.trial.name} (OpenSim, unless cached)")
    trial = apply_effects(prepare(cfg, cache=cache)[0], cfg.effects)
    if cfg.run.condition == "emg_constrained" and cfg.emg.scale == "fit":
        from .emg_scales import resolve_scales

        cfg = resolve_scales(cfg, trial, cache=cache, log=log)[0]
    return cfg, trial


def alpha_sweep(cfg: RunConfig, alphas, measured: str, joint: str | None = None, form: str | None = None,
                metrics=None, cache=None, log=print) -> AlphaSweep:
    """The sweep of one configuration (module docstring). ``joint`` ("hip" | "knee") and ``form``
    ("linear" | "squared") default to the configuration's ``[objective] contact``; ``metrics``: names
    of ``metrics.VALIDATION_METRICS`` (default all); ``measured``: a ``--measured`` file as
    ``diagnose`` takes it (``{trial}`` replaced, relative paths inside the dataset folder)."""
    from ..curves import joint_for
    from ..diagnosis.effects import KINDS
    from ..diagnosis.measured import check_measured, read_measured
    from .diagnose import measured_spec
    from .inputs import solver_conditions

    contact = cfg.objective.contact
    joint, form = joint or contact.joint, form or contact.form
    if joint not in ("hip", "knee") or form not in ("linear", "squared"):
        raise ConfigError(f"contact term: joint hip|knee and form linear|squared (got {joint!r}, {form!r})")
    spec = measured_spec(measured, cfg)
    check_measured(spec, cfg.trial.name)  # before OpenSim: a bad file fails at once
    cfg, trial = sweep_trial(cfg, cache, log)
    kinds = {k: joint_for(trial.joints, k, trial.leg) for k in KINDS}
    loads = read_measured(spec, trial.name, kinds).at_frames(trial.time, tuple(trial.coordinates_span))
    # the run's bounds, ties, reserve weight and [calibrated] strengths; the contact term is the sweep's
    conditions = solver_conditions(without_objective(cfg), trial, log=log)
    sweep = sweep_alphas(trial, conditions, loads, alphas, joint, form, metrics, log)
    sweep.config, sweep.condition = cfg.source or cfg.name, cfg.run.condition
    sweep.notes.insert(0, f"measured {', '.join(loads)} from {spec.path.name}")
    return sweep


def sweep_alphas(trial, conditions, loads: dict[str, np.ndarray], alphas, joint: str = "knee", form: str = "linear",
                 metrics=None, log=print) -> AlphaSweep:
    """The sweep on a prepared trial: ``conditions`` (``conditions.SolverConditions``) without a
    contact term, ``loads`` kind -> (F,) measured contact force (N, NaN where not measured) on the
    trial's frames, ``joint`` the kind of the penalised joint (analysed leg)."""
    from ..curves import joint_for
    from ..diagnosis.effects import loads_by_kind
    from ..feasibility import leg_coordinates
    from .diagnose import scored_frames
    from ..metrics import VALIDATION_METRICS, validation_metrics
    from ..solve import ContactTerm, simulate

    alphas = tuple(sorted(float(a) for a in alphas))
    metrics = tuple(metrics or VALIDATION_METRICS)
    grf, scored, pct_cycle, pct_stance = scored_frames(trial)
    ok = {kind: scored & ~np.isnan(meas) for kind, meas in loads.items()}
    if not any(m.any() for m in ok.values()):
        raise ConfigError(f"no measured value inside the stance of {trial.name}")
    term_joint = joint_for(trial.joints, joint, trial.leg)
    column = {joint: trial.joints.index(term_joint)}
    bw = trial.body_weight_n
    leg_cols = leg_coordinates(trial.coordinates, trial.leg)
    leg_muscles = [i for i, m in enumerate(trial.muscles) if m.endswith("_" + trial.leg)]
    rows, predicted, reference_peaks = [], {k: [] for k in loads}, None
    for alpha in alphas:
        term = ContactTerm(term_joint, form, alpha) if alpha > 0 else None
        sim = simulate(trial, dataclasses.replace(conditions, contact=term).problem(np.ones((1, trial.n_muscles))))
        force = sim.loads.resultant[0]  # (F, J) N
        act_peaks = sim.solution.activations[0][scored][:, leg_muscles].max(axis=0)
        if reference_peaks is None:
            reference_peaks = act_peaks
        reserve = np.abs(sim.solution.reserve_actuation[0][:, leg_cols]).max() if leg_cols else 0.0
        extra = {"contact_peak_bw": float(force[scored, column[joint]].max() / bw), "max_reserve_nm": float(reserve),
                 "silenced_muscles": int(((act_peaks < SILENT_ACTIVATION) & (reference_peaks >= ACTIVE_ACTIVATION)).sum()),
                 "solver_optimal": sim.solution.is_optimal()}
        if not extra["solver_optimal"]:  # e.g. the linear form's linearisation not settled: say so, keep the row
            log(f"warning: alpha {alpha:g}: the solve is not certified optimal (largest dual residual "
                f"{float(sim.solution.dual_residual.max()):.3g}); its row is flagged solver_optimal = false")
        by_kind = loads_by_kind(trial, sim.loads, tuple({k.split('_')[0] for k in loads}))
        for kind, meas in loads.items():
            sel = ok[kind]
            pred = np.asarray(by_kind[kind][0])
            predicted[kind].append(pred[scored])
            values = validation_metrics(meas[sel], pred[sel], bw, pct_cycle[sel], grf[sel], names=metrics)
            rows.append({"alpha": alpha, "joint": kind, **values, **extra})
        log(f"alpha {alpha:g}: " + ", ".join(f"{r['joint']} RMSE {r.get('rmse_pct_bw', float('nan')):.1f} % BW"
                                             for r in rows if r["alpha"] == alpha)
            + f"; {term_joint} peak {extra['contact_peak_bw']:.2f} BW, reserve {extra['max_reserve_nm']:.2f} N.m")
    notes = [f"scored over the analysed foot's stance, {int(scored.sum())} frames ({trial.name})"]
    return AlphaSweep(trial.name, trial.name, term_joint, form, "", metrics, rows, pct_stance[scored],
                      {k: np.where(ok[k], v, np.nan)[scored] for k, v in loads.items()},
                      {k: np.array(v) for k, v in predicted.items()}, bw, notes)


def without_objective(cfg: RunConfig) -> RunConfig:
    """The configuration with its ``[objective] contact`` weight at 0 (the sweep sets the weight)."""
    return dataclasses.replace(cfg, objective=dataclasses.replace(
        cfg.objective, contact=dataclasses.replace(cfg.objective.contact, alpha=0.0)))
