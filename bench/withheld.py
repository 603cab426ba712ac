"""Withheld-effect benchmark across models: "measured" joint loads made by OpenSim's own tools
(StaticOptimization + JointReaction, IPOPT 1e-7, never this project's solver) on models carrying
one effect, then the blind diagnosis (``opensim-so`` preset, full effect library) of each case.

    python bench/withheld.py [--models GC5_ss1,PA02,...] [--cases control,knee_crossing_0.65,...]
                             [--out bench/results/withheld.json] [--mc-samples 50]

Cases (``opensim_io.withheld.CASES``): control; knee-crossing, hip-abductor, hip-extensor and
plantarflexor weakness at 0.8, 0.65, 0.5 of the max isometric force; activation exponent 3.
Scoring per case: ``family_right`` = the verdict is the planted effect, ``in_verdict_set`` = the
planted effect is among the effects the verdict names (indistinguishable ones included),
magnitude error = |fitted - planted| of the planted effect's fit. OpenSim outputs are cached in
``cache/withheld/<model>/<case>`` (git-ignored); the JSON is rewritten after every case, so an
interrupted run keeps what it finished.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"

#: model label -> configuration (one window: the configuration's analysed stance)
MODELS = {"GC5_ss1": "bicer2022_gc5_ss1.toml", "GC5_ss3": "bicer2022_gc5_ss3.toml",
          "PA02": "kainz2024_PA02.toml", "TD05": "kainz2024_TD05.toml",
          "moco": "rajagopal2016_moco.toml", "uhlrich": "uhlrich2022_sub1.toml"}
TARGETS = {"family_right_pct": 90.0, "strength_magnitude_error": 0.1, "exponent_error": 0.5, "control_none_pct": 95.0}


def run_case(case, cfg, trial, out_dir: Path, mc_samples: int, cache: Path, penalty: bool = True) -> dict:
    from mcmc_coord.diagnosis.effects import common_groups, library
    from mcmc_coord.workflows.diagnose import run_diagnosis
    from mcmc_coord.opensim_io.withheld import generate
    from mcmc_coord.workflows.prepare import prepare_spec, trial_files

    t0 = time.perf_counter()
    reaction = generate(case, prepare_spec(cfg), trial_files(cfg), trial, out_dir)
    t_gen = time.perf_counter() - t0
    # the preset's muscles are rigid-tendon already: no tendon effect
    effects = library(mc_samples, with_penalty=penalty, with_tendon=False, groups=common_groups([trial]))
    res = run_diagnosis([cfg], str(reaction), preset=None, mc_samples=mc_samples, cache=cache, log=lambda m: None,
                        sparse=False, effects=effects)
    truth_row = next((r for r in res["ranking"] if r["effect"] == case.family and not r.get("pair")), None)
    fitted = next(iter(truth_row["params"].values())) if truth_row and case.value is not None else None
    return {"case": case.name, "truth": case.family, "truth_value": case.value, "verdict": res["verdict"],
            "verdict_effects": res["verdict_effects"], "identifiable": res["identifiable"],
            "verdict_params": res["verdict_params"], "fitted_value_of_truth": fitted,
            "magnitude_error": None if fitted is None else round(abs(fitted - case.value), 4),
            "family_right": res["verdict"] == case.family,
            "in_verdict_set": case.family in res["verdict_effects"] or (case.family == "none" and res["verdict"] == "none"),
            "truth_at_edge": truth_row["at_edge"] if truth_row else None,
            "top3": [[r["effect"], round(r["shrink_pct"], 1), round(r.get("support", 0) or 0, 2)] for r in res["ranking"][:3]],
            "gap_before_bw": round(res["gap_before_per_trial"][0], 4),
            "seconds": {"opensim": round(t_gen, 1), "diagnosis": res["seconds"]}}


def summarise(rows: list[dict]) -> dict:
    import numpy as np

    strength = [r for r in rows if r["truth"].startswith("strength:")]
    expo = [r for r in rows if r["truth"] == "cost_exponent"]
    ctrl = [r for r in rows if r["truth"] == "none"]
    effect_rows = [r for r in rows if r["truth"] != "none"]
    labels = sorted({r["truth"] for r in rows} | {r["verdict"] for r in rows})
    matrix = {t: {v: sum(1 for r in rows if r["truth"] == t and r["verdict"] == v) for v in labels}
              for t in sorted({r["truth"] for r in rows})}

    def pct(xs):
        return round(100.0 * sum(xs) / len(xs), 1) if xs else None

    mags = [r["magnitude_error"] for r in strength if r["magnitude_error"] is not None]
    return {"cases": len(rows), "family_right_pct": pct([r["family_right"] for r in effect_rows]),
            "in_verdict_set_pct": pct([r["in_verdict_set"] for r in effect_rows]),
            "control_none_pct": pct([r["verdict"] == "none" for r in ctrl]),
            "strength_magnitude_error_max": max(mags) if mags else None,
            "strength_magnitude_error_mean": round(float(np.mean(mags)), 4) if mags else None,
            "exponent_error_max": max((r["magnitude_error"] for r in expo if r["magnitude_error"] is not None), default=None),
            "confusion_matrix": matrix,
            "seconds_per_case_mean": round(float(np.mean([r["seconds"]["opensim"] + r["seconds"]["diagnosis"] for r in rows])), 1) if rows else None}


def main(argv=None) -> int:
    from mcmc_coord.config import apply_preset, load_config
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.opensim_io.withheld import CASES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--cases", default=",".join(c.name for c in CASES))
    ap.add_argument("--mc-samples", type=int, default=50)
    ap.add_argument("--no-penalty", action="store_true",
                    help="leave the contact-force penalty (a QP per frame and value, the slowest effect) out")
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "withheld.json")
    args = ap.parse_args(argv)
    wanted = args.cases.split(",")
    result = {"benchmark": "withheld", "targets": TARGETS, "penalty_in_library": not args.no_penalty, "generator": "OpenSim 4.6 AnalyzeTool StaticOptimization "
              "(IPOPT 1e-7, 1000 iterations, exponent 2 unless planted) + JointReaction, cleaned coordinates",
              "diagnosis": "opensim-so preset baseline, full library (moment-arm and anatomical strength groups, "
              "passive force, cost exponent, contact-force penalty, coordination), one trial per case (in-sample)",
              "passive_force_cases": "not generated: OpenSim's SO tool ignores passive fibre force", "models": {}}
    if args.out.is_file():  # keep models finished by another invocation (e.g. a second process)
        old = json.loads(args.out.read_text())
        if old.get("benchmark") == "withheld" and "models" in old:
            result["models"] = {k: v for k, v in old["models"].items() if k not in args.models.split(",")}
    for label in args.models.split(","):
        cfg = apply_preset(load_config(CONFIGS / MODELS[label]), "opensim-so")
        trial, _ = prepare(cfg, cache=args.cache)
        rows = []
        for case in (c for c in CASES if c.name in wanted):
            rows.append(run_case(case, cfg, trial, args.cache / "withheld" / label / case.name, args.mc_samples,
                                 args.cache, penalty=not args.no_penalty))
            r = rows[-1]
            print(f"{label:8s} {r['case']:28s} -> {r['verdict']:32s} set={r['verdict_effects']} "
                  f"err={r['magnitude_error']} ({r['seconds']})", flush=True)
            result["models"][label] = {"config": MODELS[label], "rows": rows, "summary": summarise(rows)}
            all_rows = [x for m in result["models"].values() for x in m["rows"]]
            result["overall"] = summarise(all_rows)
            args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["overall"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
