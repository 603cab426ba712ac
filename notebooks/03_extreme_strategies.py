# %% [markdown]
# # The strategies behind the lowest and highest knee loads
#
# The solutions with the smallest and largest knee impulse: their weight vectors (Fig. 9), how
# they differ from the reference at the GRF peaks (Fig. 6), what they do to the hip and ankle
# (Fig. 5) and to the ten main knee muscles (Figs. 7-8).

# %%
import os
from pathlib import Path

import mcmc_coord as mc
from mcmc_coord import figures
from mcmc_coord.analysis.bands import extremes, summarise

RUN = Path(os.environ.get("MCMC_COORD_RUN", "../runs/uhlrich2022_sub1"))
run = mc.open_run(RUN)
bands = run.bands(condition="unconstrained")
summary = summarise(bands)
low, high = extremes(bands.curves["knee"])
print("lowest knee impulse: sample", bands.samples[low], "; highest: sample", bands.samples[high])
print("Fig. 6 (BW):", summary["fig6_peak_differences_bw"])
print("Fig. 5 (%):", summary["fig5_cross_joint_pct"])

# %%
ax = figures.plt.figure(figsize=(5.5, 3.5)).gca()
figures.band_axes(ax, bands.pct, bands.curves["knee"], bands.peaks, reference=bands.reference)
ax.plot(bands.pct, bands.curves["knee"][low], color="#27ae60", label="lowest knee impulse")
ax.plot(bands.pct, bands.curves["knee"][high], color="#c0392b", label="highest knee impulse")
ax.legend(fontsize=7)

# %%
muscles = summary["fig78_knee_muscle_impulse_pct"]
fig = figures.bar_figure({k: v for k, v in muscles.items()}, "impulse change vs reference (%)", "knee muscles")

# %%
w = summary["fig9_weights"]
fig = figures.heatmap_figure({"lowest knee": w["min_knee"], "highest knee": w["max_knee"]}, w["names"], "weights")
