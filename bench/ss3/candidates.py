"""ss3 investigation: plain model, effects in-sample and at held-out params, combos, reserves."""
import json
import sys
import numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from mcmc_coord.datasets import CONFIG_DIR
from mcmc_coord.workflows.diagnose import find_configs, diagnosis_targets
from mcmc_coord.diagnosis.effects import simulate_weights
from mcmc_coord.diagnosis.gap import gap_metrics, phase_gaps
from mcmc_coord.effects import all_groups
from mcmc_coord.solve import ContactTerm

trials = sys.argv[1].split(",")
cfgs = [c for c in find_configs("bicer2022_gc5", "all", CONFIG_DIR) if c.trial.name in trials]
import os
import dataclasses
LP = os.environ.get("LOWPASS")
if LP is not None:
    cfgs = [dataclasses.replace(c, trial=dataclasses.replace(c.trial, ik_lowpass_hz=float(LP))) for c in cfgs]
D = os.environ.get("DIST")
if D is not None:
    cfgs = [dataclasses.replace(c, reactions=dataclasses.replace(c.reactions, knee_intercondylar_m=float(D))) for c in cfgs]
ONLY = os.environ.get("ONLY", "")
targets, _ = diagnosis_targets(cfgs, "eTibia_data.mat", mc_samples=2, log=lambda m: None)
out = {}

def score(t, sim, g=0):
    r = {}
    for kind, meas in t.loads.items():
        ok = t.scored & ~np.isnan(meas)
        m = gap_metrics(sim.loads[kind][g, ok], meas[ok], t.bw, t.pct_cycle[ok], t.grf[ok])
        r[kind] = {"rmse": round(m["rmse_bw"], 3), "p1": round(m["peaks"][0]["magnitude_error_pct"], 1),
                   "p2": round(m["peaks"][1]["magnitude_error_pct"], 1)}
        if kind == "knee":
            r["phases"] = {k: round(v["mean_gap_bw"], 3) for k, v in phase_gaps(sim.loads[kind][g, ok], meas[ok], t.bw, t.pct_stance[ok]).items()}
    return r

for t in targets:
    tr = t.ctx.trial
    M = tr.n_muscles
    ones = np.ones((1, M))
    groups = all_groups(tr)
    def strength(spec):
        s = np.ones(M)
        for g, v in spec.items():
            for m in groups[g]:
                s[tr.muscles.index(m)] *= v
        return s[None]
    knee = t.ctx.joints["knee"]
    res = {"plain": score(t, simulate_weights(tr, ones, t.ctx.bounds))}
    for v in (0.3, 0.5):
        res[f"knee_flexors_{v}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, strength=strength({"knee_flexors": v})))
    for a in (13.5, 50, 200, 800):
        res[f"jcf_sq_{a}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, contact=ContactTerm(knee, "squared", a)))
    for a in (1, 3, 10):
        res[f"jcf_lin_{a}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, contact=ContactTerm(knee, "linear", a)))
    for a in (13.5, 50):
        res[f"flex0.3+jcf_sq_{a}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, strength=strength({"knee_flexors": 0.3}), contact=ContactTerm(knee, "squared", a)))
    for w in (0.1, 0.01):
        res[f"reserve_w_{w}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, reserve_weight=w))
        res[f"flex0.3+reserve_w_{w}"] = score(t, simulate_weights(tr, ones, t.ctx.bounds, reserve_weight=w, strength=strength({"knee_flexors": 0.3})))
    out[tr.name] = res
    print(tr.name, json.dumps(res), flush=True)
json.dump(out, open(f"/tmp/ss3{os.environ.get('TAG', '')}_{'_'.join(trials)}_lp{LP}_d{D}.json", "w"), indent=1)
