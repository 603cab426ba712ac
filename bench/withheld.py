"""Withheld-effect benchmark across models: "measured" joint loads made by OpenSim's own tools
(StaticOptimization + JointReaction, IPOPT 1e-7, never this project's solver) on models carrying
one effect, then the blind diagnosis (``opensim-so`` preset, full effect library) of each case.

    python bench/withheld.py [--models GC5_ss1,PA02,...] [--cases control,knee_crossing_0.65,...]
                             [--out bench/results/withheld.json] [--mc-samples 50]

Cases (``opensim_io.withheld.CASES``): control; knee-crossing, hip-abductor, hip-extensor and
plantarflexor weakness at 0.8, 0.65, 0.5 of the max isometric force; activation exponent 3.
Two-effect cases (``PAIR_CASES``): two of those families at once at 0.6-0.8, and hip-abductor
weakness with exponent 3.
Scoring per case: ``family_right`` = the verdict is the planted effect, ``in_verdict_set`` = the
planted effect is among the effects the verdict names (indistinguishable ones included),
magnitude error = |fitted - planted| of the planted effect's fit. Two-effect cases (``pair`` rows):
``pair_right`` = the verdict is the planted pair, ``both_named`` = both planted effects are among
the effects the verdict names, magnitude errors of the planted pair's joint fit (when the search
fitted it). OpenSim outputs are cached in ``cache/withheld/<model>/<case>`` (git-ignored); the JSON
is rewritten after every case, so an interrupted run keeps what it finished. Rows are merged by
(model, case) into an existing JSON: rows of cases not run are kept, re-run rows replace theirs
and carry ``run`` (the ``--run`` label, by default the date and commit).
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
TARGETS = {"family_right_pct": 90.0, "strength_magnitude_error": 0.1, "exponent_error": 0.5, "control_none_pct": 95.0,
           "pair_both_named_pct": 80.0}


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
    if case.also:
        return _pair_row(case, res, t_gen)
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
            "best_pair": _best_pair(res), "pairs_searched": res.get("pair_search", {}).get("searched"),
            "seconds": {"opensim": round(t_gen, 1), "diagnosis": res["seconds"]}}


def _best_pair(res: dict) -> list | None:
    """The pair search's best pair and its held-out gain over the best single (% of the gap before):
    the margin rule's distance from a wrong pair verdict on a single-effect case."""
    found = res.get("pair_search", {})
    if not found.get("pairs"):
        return None
    top = found["pairs"][0]
    return [top["effect"], round((found["best_single_gap"] - top["gap_after"]) / found["gap_before"] * 100, 1)
            if found["gap_before"] > 0 else None]


def _pair_row(case, res: dict, t_gen: float) -> dict:
    """Scores of a two-effect case: the verdict's pair, the named effects, the planted pair's fit."""
    planted = case.planted
    found = res.get("pair_search", {})
    row = next((r for r in found.get("pairs", []) if set(r["effects"]) == set(planted)), None)
    errors = None
    if row is not None:
        errors = {name: round(abs(row["params"][f"{name}.{p}"] - planted[name]), 4)
                  for name in planted for p in ("scale", "p") if f"{name}.{p}" in row["params"]}
    return {"case": case.name, "pair": True, "truth": " + ".join(planted), "truth_values": planted,
            "verdict": res["verdict"], "verdict_effects": res["verdict_effects"],
            "verdict_pairs": res.get("verdict_pairs", []), "identifiable": res["identifiable"],
            "verdict_params": res["verdict_params"], "single_verdict": res.get("single_verdict", {}).get("verdict"),
            "pair_right": set(res["verdict"].split(" + ")) == set(planted),
            "both_named": set(planted) <= set(res["verdict_effects"]),
            "planted_pair_searched": row is not None, "planted_pair_rank": None if row is None else
            [r["effect"] for r in found["pairs"]].index(row["effect"]) + 1,
            "magnitude_errors": errors, "magnitude_error": max(errors.values()) if errors else None,
            "best_single": found.get("best_single"),
            "best_pair": _best_pair(res),
            "top3": [[r["effect"], round(r["shrink_pct"], 1)] for r in found.get("pairs", [])[:3]],
            "pairs_searched": found.get("searched"), "seeds": found.get("seeds"),
            "swap_passes": found.get("swap_passes"),
            "gap_before_bw": round(res["gap_before_per_trial"][0], 4),
            "seconds": {"opensim": round(t_gen, 1), "diagnosis": res["seconds"]}}


def summarise(rows: list[dict]) -> dict:
    import numpy as np

    pair_rows = [r for r in rows if r.get("pair")]
    rows = [r for r in rows if not r.get("pair")]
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
            "seconds_per_case_mean": round(float(np.mean([r["seconds"]["opensim"] + r["seconds"]["diagnosis"] for r in rows])), 1) if rows else None,
            "pair_cases": len(pair_rows), "pair_right_pct": pct([r["pair_right"] for r in pair_rows]),
            "pair_both_named_pct": pct([r["both_named"] for r in pair_rows]),
            "pair_magnitude_error_max": max((r["magnitude_error"] for r in pair_rows if r["magnitude_error"] is not None), default=None)}


def main(argv=None) -> int:
    from mcmc_coord.config import apply_preset, load_config
    from mcmc_coord.workflows.prepare import prepare
    from mcmc_coord.opensim_io.withheld import CASES, PAIR_CASES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--cases", default=",".join(c.name for c in (*CASES, *PAIR_CASES)))
    ap.add_argument("--generate-only", action="store_true", help="make the OpenSim outputs only (no diagnosis)")
    ap.add_argument("--run", default=None, help="label of this run in the rows it writes (default: date and commit)")
    ap.add_argument("--merge", default="", help="comma-separated result files (of parallel runs) whose rows are merged "
                    "into --out, then exit")
    ap.add_argument("--mc-samples", type=int, default=50)
    ap.add_argument("--no-penalty", action="store_true",
                    help="leave the contact-force penalty (a QP per frame and value, the slowest effect) out")
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "withheld.json")
    args = ap.parse_args(argv)
    if args.merge:
        return merge([Path(p) for p in args.merge.split(",")], args.out)
    wanted = args.cases.split(",")
    run = args.run or _run_label()
    result = {"benchmark": "withheld", "targets": TARGETS, "penalty_in_library": not args.no_penalty, "generator": "OpenSim 4.6 AnalyzeTool StaticOptimization "
              "(IPOPT 1e-7, 1000 iterations, exponent 2 unless planted) + JointReaction, cleaned coordinates",
              "diagnosis": "opensim-so preset baseline, full library (moment-arm and anatomical strength groups, "
              "passive force, cost exponent, contact-force penalty, coordination), one trial per case (in-sample); "
              "pair search (diagnosis.pairs: forward selection, held out by blocks of frames, margin rule)",
              "passive_force_cases": "not generated: OpenSim's SO tool ignores passive fibre force", "models": {}}
    if args.out.is_file():  # merge: rows of other models and of cases not run now are kept
        old = json.loads(args.out.read_text())
        if old.get("benchmark") == "withheld" and "models" in old:
            result["models"] = old["models"]
            result["runs"] = old.get("runs", [])
    result.setdefault("runs", []).append({"run": run, "models": args.models, "cases": args.cases,
                                          "generate_only": args.generate_only})
    for label in args.models.split(","):
        cfg = apply_preset(load_config(CONFIGS / MODELS[label]), "opensim-so")
        trial, _ = prepare(cfg, cache=args.cache)
        rows = {r["case"]: r for r in result["models"].get(label, {}).get("rows", [])}
        for case in (c for c in (*CASES, *PAIR_CASES) if c.name in wanted):
            out_dir = args.cache / "withheld" / label / case.name
            if args.generate_only:
                from mcmc_coord.opensim_io.withheld import generate
                from mcmc_coord.workflows.prepare import prepare_spec, trial_files

                print(label, case.name, generate(case, prepare_spec(cfg), trial_files(cfg), trial, out_dir), flush=True)
                continue
            r = run_case(case, cfg, trial, out_dir, args.mc_samples, args.cache, penalty=not args.no_penalty)
            r["run"] = run
            rows[case.name] = r
            print(f"{label:8s} {r['case']:28s} -> {r['verdict']:32s} set={r['verdict_effects']} "
                  f"err={r['magnitude_error']} ({r['seconds']})", flush=True)
            result["models"][label] = {"config": MODELS[label], "rows": list(rows.values()),
                                       "summary": summarise(list(rows.values()))}
            all_rows = [x for m in result["models"].values() for x in m["rows"]]
            result["overall"] = summarise(all_rows)
            args.out.write_text(json.dumps(result, indent=1) + "\n")
    if "overall" not in result:
        return 0
    print(json.dumps(result["overall"], indent=1))
    return 0


def merge(files: list[Path], out: Path) -> int:
    """Rows of ``files`` merged by (model, case) into ``out`` (later files win), summaries recomputed."""
    result = json.loads(out.read_text())
    for f in files:
        part = json.loads(f.read_text())
        for label, model in part["models"].items():
            rows = {r["case"]: r for r in result["models"].get(label, {}).get("rows", [])}
            rows.update({r["case"]: r for r in model["rows"] if "run" in r})  # only rows run by that invocation
            result["models"][label] = {"config": model["config"], "rows": list(rows.values()),
                                       "summary": summarise(list(rows.values()))}
        result.setdefault("runs", []).extend(r for r in part.get("runs", []) if r not in result["runs"])
    result["rows_without_run"] = ("made by an earlier invocation before runs were labelled (before the pair "
                                  "search); not re-run")
    result["overall"] = summarise([x for m in result["models"].values() for x in m["rows"]])
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["overall"], indent=1))
    return 0


def _run_label() -> str:
    import subprocess

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return f"{time.strftime('%Y-%m-%d', time.gmtime())} {commit or 'unknown'}"


if __name__ == "__main__":
    raise SystemExit(main())
