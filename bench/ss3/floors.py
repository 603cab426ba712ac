"""ss3 in-sample floor: each effect fitted on ss3 alone (grid), total knee RMSE
held-out cannot beat it."""
import json
import sys

import numpy as np
from common import metrics, trial_target

from mcmc_coord.diagnosis.effects import common_groups, library

t = trial_target(sys.argv[1], mc_samples=200)


def rmse(sim, g, kind="knee"):
    return metrics(t, sim, g, kind)


out = {}
for eff in library(200, with_tendon=False, groups=common_groups([t.ctx.trial])):
    if eff.name == "jcf_penalty":
        grid = np.array([0, 10, 20, 30, 40, 50, 65, 80, 100, 150, 200.0])
    elif eff.name == "coordination":
        grid = np.arange(200.0)
    else:
        grid = np.linspace(eff.low, eff.high, 15)
    sim = eff.simulate(t.ctx, grid.astype(int) if eff.name == "coordination" else grid)
    r = [rmse(sim, g)["rmse_bw"] for g in range(len(grid))]
    best = int(np.argmin(r))
    m = rmse(sim, best)
    out[eff.name] = {"best_param": float(grid[best]), "total_rmse_bw": round(r[best], 3),
                     "peak1_error_pct": round(m["peaks"][0]["magnitude_error_pct"], 1),
                     "medial_rmse_bw": round(rmse(sim, best, "knee_medial")["rmse_bw"], 3),
                     "lateral_rmse_bw": round(rmse(sim, best, "knee_lateral")["rmse_bw"], 3)}
    print(eff.name, out[eff.name], flush=True)
json.dump(out, open(f"/tmp/bound_{sys.argv[1]}.json", "w"), indent=1)
