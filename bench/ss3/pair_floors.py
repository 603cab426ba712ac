"""In-sample floor of pairs on one GC5 trial: the pairs of the effects closest to the trial's
measured knee force, each fitted on that trial alone on a 9 x 9 grid over the library's ranges
(the engine's pair search, held out, cannot beat the floor a pair reaches in-sample).

    PYTHONPATH=. MCMC_COORD_CACHE=... python bench/ss3/pair_floors.py GC5_ss11 > bench/results/ss3/pair_floors_ss11.json
"""
import itertools
import json
import sys

import numpy as np
from common import trial_target
from common import metrics as gap

from mcmc_coord.diagnosis.effects import common_groups, library
from mcmc_coord.diagnosis.pairs import pairable, simulate_joint

NAMES = ["strength:knee_flexors", "jcf_penalty", "strength:knee_crossing", "strength:gastrocnemii",
         "strength:knee_extensors", "strength:quadriceps", "strength:hamstrings", "strength:ankle_plantarflexors"]
t = trial_target(sys.argv[1], mc_samples=2)
effects = {e.name: e for e in library(0, with_tendon=False, groups=common_groups([t.ctx.trial])) if e.name in NAMES}


def metrics(sim, g):
    out = {}
    for kind in ("knee", "knee_medial", "knee_lateral"):
        m = gap(t, sim, g, kind)
        out[kind] = {"rmse_bw": round(m["rmse_bw"], 3), "peak1_error_pct": round(m["peaks"][0]["magnitude_error_pct"], 1)}
    return out


rows = []
for a, b in itertools.combinations(NAMES, 2):
    ea, eb = effects[a], effects[b]
    if not pairable(ea, eb, t.ctx.trial):
        continue
    grid = np.array([(x, y) for x in np.linspace(ea.low, ea.high, 9) for y in np.linspace(eb.low, eb.high, 9)])
    sim = simulate_joint((ea, eb), t.ctx, grid)
    r = [gap(t, sim, g)["rmse_bw"] for g in range(len(grid))]
    g = int(np.argmin(r))
    rows.append({"pair": f"{a} + {b}", "params": [float(grid[g, 0]), float(grid[g, 1])], **metrics(sim, g)})
    print(rows[-1], file=sys.stderr, flush=True)
rows.sort(key=lambda r: r["knee"]["rmse_bw"])
print(json.dumps({"trial": sys.argv[1], "grid": "9 x 9 over each effect's library range, fitted in-sample on total knee RMSE",
                  "pairs": rows}, indent=1))
