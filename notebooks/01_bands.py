# %% [markdown]
# # One subject's solution bands
#
# Hip, knee and ankle contact-force bands of one run (all solutions, 10th-90th percentile band,
# median, the all-ones reference), and the numbers of Tables 2 and 3 of the Monte Carlo paper.
# Set `MCMC_COORD_RUN` to a run folder (default: the `make run` output).

# %%
import json
import os
from pathlib import Path

import mcmc_coord as mc
from mcmc_coord import figures
from mcmc_coord.analysis.bands import summarise

RUN = Path(os.environ.get("MCMC_COORD_RUN", "../runs/uhlrich2022_sub1"))
run = mc.open_run(RUN)
bands = run.bands(condition="unconstrained")
print(bands.trial, bands.samples.size, "solutions; stance", bands.stance_s, "s; GRF peaks at", bands.peaks, "% stance")

# %%
fig = figures.band_figure(bands)

# %%
summary = summarise(bands)
print(json.dumps(summary["table2_knee_peaks"], indent=1))
print(json.dumps(summary["table3_stance"], indent=1))

# %% [markdown]
# Band width against the number of samples used: a flat curve means more samples would not widen
# the band.

# %%
diag = run.diagnostics(condition="unconstrained")
curve = diag["bandwidth_vs_samples_bw"]
ax = figures.plt.figure(figsize=(4, 3)).gca()
ax.semilogx([int(k) for k in curve], list(curve.values()), "o-")
ax.set_xlabel("samples")
ax.set_ylabel("knee band width (BW)")
