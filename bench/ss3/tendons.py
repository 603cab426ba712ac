"""ss3 (argv[1], default GC5_ss3) with every tendon rigid (the library's tendon_compliance effect;
GC5's model has 34 of 80 tendons rigid by its own flags) alone and with knee flexors at 0.3 and
the contact penalty: total, medial, lateral knee RMSE (BW) and first-peak error (%)."""
import json
import sys

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR  # noqa: E402
from mcmc_coord.diagnosis.effects import simulate_weights  # noqa: E402
from mcmc_coord.diagnosis.gap import gap_metrics  # noqa: E402
from mcmc_coord.effects import all_groups  # noqa: E402
from mcmc_coord.solve import ContactTerm  # noqa: E402
from mcmc_coord.workflows.diagnose import diagnosis_targets, find_configs  # noqa: E402

name = sys.argv[1] if len(sys.argv) > 1 else "GC5_ss3"
cfgs = [c for c in find_configs("bicer2022_gc5", "all", CONFIG_DIR) if c.trial.name == name]
t = diagnosis_targets(cfgs, "eTibia_data.mat", mc_samples=2, log=lambda m: None)[0][0]
out = {}
for label, trial in (("as modelled", t.ctx.trial), ("all tendons rigid", t.ctx.variant("rigid"))):
    s = np.ones(trial.n_muscles)
    for m in all_groups(trial)["knee_flexors"]:
        s[trial.muscles.index(m)] = 0.3
    knee = t.ctx.joints["knee"]
    for case, kw in (("plain", {}), ("flexors 0.3", {"strength": s[None]}),
                     ("jcf_penalty 50", {"contact": ContactTerm(knee, "squared", 50.0)})):
        sim = simulate_weights(trial, np.ones((1, trial.n_muscles)), t.ctx.bounds, **kw)
        row = {}
        for kind, meas in t.loads.items():
            ok = t.scored & ~np.isnan(meas)
            m = gap_metrics(sim.loads[kind][0, ok], meas[ok], t.bw, t.pct_cycle[ok], t.grf[ok])
            row[kind] = {"rmse_bw": round(m["rmse_bw"], 3), "peak1_error_pct": round(m["peaks"][0]["magnitude_error_pct"], 1)}
        out[f"{label}, {case}"] = row
        print(label, case, json.dumps(row), flush=True)
path = sys.argv[2] if len(sys.argv) > 2 else f"tendons_{name}.json"
open(path, "w").write(json.dumps(out, indent=1) + "\n")
