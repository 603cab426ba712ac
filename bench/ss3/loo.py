"""Leave-one-trial-out on the five GC5 trials for the two leading effects (strength:knee_flexors,
jcf_penalty), as the diagnosis fits them (grid over the effect's range, the parameter that
minimises the other four trials' mean loss), scored on the held-out trial: total, medial and
lateral knee RMSE (BW). ``loss``: "all" (mean RMSE over total, medial, lateral: what diagnose now
fits with GC5's data) or "total" (the total force only, as before). A light stand-in for the
full ``bench/run.py invivo`` (no Monte Carlo bands, bootstrap, pairs or sparse fit)."""
import json
import sys

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR  # noqa: E402
from mcmc_coord.diagnosis.effects import Strength, JcfPenalty  # noqa: E402
from mcmc_coord.diagnosis.gap import rmse  # noqa: E402
from mcmc_coord.workflows.diagnose import diagnosis_targets, find_configs  # noqa: E402

cfgs = find_configs("bicer2022_gc5", "all", CONFIG_DIR)
targets, _ = diagnosis_targets(cfgs, "eTibia_data.mat", mc_samples=2, log=lambda m: None)
KINDS = ("knee", "knee_medial", "knee_lateral")
effects = {"strength:knee_flexors": (Strength("strength:knee_flexors", "scale", 0.3, 2.0, 1.0, group="knee_flexors"),
                                     np.linspace(0.3, 2.0, 18)),
           "jcf_penalty": (JcfPenalty("jcf_penalty", "alpha", 0.0, 50.0, 0.0, batched=False, kind="objective"),
                           np.array([0, 5, 10, 15, 20, 30, 40, 50, 65, 80, 100.0]))}
out = {}
for name, (eff, grid) in effects.items():
    # err[trial][kind] (G,) RMSE in BW over the scored frames
    err = []
    for t in targets:
        sim = eff.simulate(t.ctx, grid)
        err.append({k: np.array([rmse(sim.loads[k][g, t.scored], t.loads[k][t.scored]) / t.bw for g in range(len(grid))])
                    for k in KINDS})
    for loss in ("all", "total"):
        rows = {}
        for h, t in enumerate(targets):
            others = [e for i, e in enumerate(err) if i != h]
            fit = np.mean([np.mean([e[k] for k in KINDS], axis=0) if loss == "all" else e["knee"] for e in others], axis=0)
            g = int(np.argmin(fit))
            rows[t.ctx.trial.name] = {"param": float(grid[g]), **{k: round(float(err[h][k][g]), 3) for k in KINDS},
                                      "in_sample_floor_total": round(float(err[h]["knee"].min()), 3)}
        out[f"{name} (loss {loss})"] = rows
        print(name, loss, json.dumps(rows), flush=True)
path = sys.argv[1] if len(sys.argv) > 1 else "loo.json"
open(path, "w").write(json.dumps(out, indent=1) + "\n")
