# %% [markdown]
# # Unconstrained vs EMG-constrained solutions
#
# The same weight vectors solved without and with EMG tracking (`|a - emg| <= 0.02` for the
# EMG-mapped muscles): band width ratio, relative area difference (RAD) per weight vector between
# the two GRF peaks, Wilcoxon signed-rank test (the Monte Carlo knee paper, Table 1 and Fig. 1). The run folder needs
# both conditions: `mcmc-coord run CONFIG` and `mcmc-coord run CONFIG --condition emg_constrained`
# with the same `--out`.

# %%
import json
import os
from pathlib import Path

import numpy as np

import mcmc_coord as mc
from mcmc_coord import figures
from mcmc_coord.analysis.bands import relative_area_difference
from mcmc_coord.analysis.compare import compare_conditions
from mcmc_coord.stats import describe

RUN = Path(os.environ.get("MCMC_COORD_RUN", "../runs/uhlrich2022_sub1"))
run = mc.open_run(RUN)
unc = run.bands(condition="unconstrained")
emg = run.bands(condition="emg_constrained")
comparison = compare_conditions(unc, emg)
print(json.dumps({k: comparison[k] for k in ("bandwidth_ratio", "bandwidth_ratio_between_peaks", "rad_knee_pct")}, indent=1))
print("knee areas between the GRF peaks:", describe(comparison["wilcoxon_knee_area"]))  # p with its effect size

# %%
fig = figures.comparison_figure(unc, emg)

# %%
fig = figures.radar_figure(comparison["bandwidth_ratio"])

# %%
rad = relative_area_difference(unc.curves["knee"], emg.curves["knee"], unc.peaks)
ax = figures.plt.figure(figsize=(4.5, 3)).gca()
ax.hist(rad, bins=60, color="#1f5fbf")
ax.axvline(0, color="k")
ax.set_xlabel("knee RAD, EMG vs unconstrained (%)")
ax.set_ylabel("weight vectors")
print("share with a larger area under EMG constraints:", np.mean(rad > 0))
