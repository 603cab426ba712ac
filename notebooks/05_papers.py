# %% [markdown]
# # The papers' options: reserves in the bands, pair constraints, the FreeBody objective, metrics
#
# - **Reserves inside the bands** (the Monte Carlo knee paper): how much of the band and of the
#   EMG-constrained / unconstrained band-width ratio rests on solutions whose analysed-leg reserves
#   exceed the run's `[run] reserve_threshold` (by default "auto": max(2 N.m, 1.1 x the
#   unconstrained run's largest), as the report resolves it). The run folder (`MCMC_COORD_RUN`)
#   needs both conditions.
# - **EMG ratio and equal-activation pairs** (the published MATLAB implementation): `a_i = rho a_j`
#   merged into one column, solved by the fast path.
# - **The FreeBody objective** (Amiri and Bull 2022, eq. 1): `sum w a^2 + alpha |F_hip| / BW`.
# - **Metric definitions**: R^2 as 1 - SS_res/SS_tot and as squared correlation.
#
# Every contact force is a resultant in body weights (BW); stance = vertical GRF of the analysed
# foot above 20 N, normalised to 101 points.

# %%
import json
import os
from pathlib import Path

import numpy as np

import mcmc_coord as mc
from mcmc_coord.shipped import config_dir  # the shipped configs, from any folder
from mcmc_coord import figures
from mcmc_coord.analysis.bands import reserve_dependence
from mcmc_coord.analysis.compare import compare_conditions
from mcmc_coord.metrics import r2_correlation, r2_determination
from mcmc_coord.report.feasibility import report_threshold, threshold_nm
from mcmc_coord.solve import ContactTerm, SOProblem, Ties, simulate

RUN = Path(os.environ.get("MCMC_COORD_RUN", "../runs/uhlrich2022_sub1"))
CONFIGS = Path(os.environ.get("MCMC_COORD_CONFIGS", config_dir()))
run = mc.open_run(RUN)
unc = run.bands(condition="unconstrained")
emg = run.bands(condition="emg_constrained")

# %% [markdown]
# ## Reserves inside the bands

# %%
loaded = {"unconstrained": unc, "emg_constrained": emg}
threshold = report_threshold(run.manifest["config"]["run"].get("reserve_threshold", "auto"), loaded, RUN, unc.trial)
THRESHOLD_NM = threshold_nm(threshold, loaded, RUN, unc.trial)  # the run's threshold, in N.m (the band columns hold N.m)
print(f"reserve threshold: {threshold.how}")
comparison = compare_conditions(unc, emg, reserve_threshold=THRESHOLD_NM)
filt = comparison["reserve_filter"]
print(f"knee band width ratio, all {comparison['samples']} weight vectors: {comparison['bandwidth_ratio']['knee']:.3f}")
print(f"without the {filt['excluded_pairs']} whose reserves exceed {THRESHOLD_NM:.2f} N.m in either condition: "
      f"{filt.get('bandwidth_ratio', {}).get('knee', float('nan')):.3f}")
print(f"over the {filt['clean_points']} stance points where no solution needs more: "
      f"{filt['bandwidth_ratio_clean_points']['knee']:.3f}")
print(json.dumps({c: reserve_dependence(b, THRESHOLD_NM)["bandwidth_mean_bw"]["knee"] for c, b in
                  (("unconstrained", unc), ("emg_constrained", emg))}, indent=1))

# %%
ax = figures.plt.figure(figsize=(5, 3)).gca()
for b in (unc, emg):
    ax.plot(b.pct, (b.reserve > THRESHOLD_NM).mean(axis=0) * 100, label=b.condition,
            color=figures.COLOURS[b.condition])
ax.set_xlabel("stance (%)")
ax.set_ylabel(f"solutions with reserve > {THRESHOLD_NM:.2f} N.m (%)")
ax.legend(fontsize=8)

# %% [markdown]
# ## Pair constraints and the FreeBody objective on the prepared trial

# %%
cfg = mc.load_config(CONFIGS / "uhlrich2022_sub1.toml")
trial = mc.prepare(cfg, cache=os.environ.get("MCMC_COORD_CACHE"))
weights = np.ones((1, trial.n_muscles))
i, j = trial.muscles.index("vasmed_l"), trial.muscles.index("vaslat_l")
ties = Ties(np.array([i]), np.array([j]), np.ones((trial.n_frames, 1)))  # equal activations
paired = simulate(trial, SOProblem(weights, ties=ties))
print("max |a_vasmed - a_vaslat| =", float(np.abs(paired.solution.activations[0, :, i]
                                                  - paired.solution.activations[0, :, j]).max()))

hip = trial.joints.index("hip_l")
fig, ax = figures.plt.subplots(figsize=(5.5, 3.4))
for alpha in (0.0, 1.0, 5.0):
    sim = simulate(trial, SOProblem(weights, contact=ContactTerm("hip_l", "linear", alpha)))
    ax.plot(trial.time, sim.loads.in_body_weights()[0, :, hip], label=f"alpha = {alpha:g}")
ax.set_xlabel("time (s)")
ax.set_ylabel("hip contact force (BW)")
ax.set_title("SO + alpha |F_hip| / BW (Amiri and Bull 2022)", fontsize=9)
ax.legend(fontsize=8)

# %% [markdown]
# ## Two R^2: the reference solution vs the band's median knee curve

# %%
ref, median = unc.curves["knee"][unc.reference], np.median(unc.curves["knee"], axis=0)
print(f"1 - SS_res/SS_tot = {float(r2_determination(ref, median)):.3f}; "
      f"squared correlation = {float(r2_correlation(ref, median)):.3f}")

# %%
fig = figures.subject_radar_figure({unc.trial: comparison["bandwidth_ratio"]["knee"]}, "knee")
