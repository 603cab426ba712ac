# %% [markdown]
# # How high can this knee's load go? Replica exchange from Python
#
# An iid run answers "what is the band?"; a replica-exchange run (`run.sampler = "tempering"`)
# answers "how far can the knee impulse go, and which strategies get there?". This notebook runs a
# small one in this process, reads its chain diagnostics and its edge strategies, and compares them
# with the iid run at `MCMC_COORD_RUN`. The settings are the benchmarked ones
# (`bench/results/mcmc.json`: 4 chains x (1 edge rung + 4 rungs), beta 7, 20 muscles per
# proposal); only the number of solves is small here, so the chain is NOT converged (its
# diagnostics say so). Use 10,000 solves for R-hat <= 1.01 (about 3 minutes on 2 cores).

# %%
import os
import tempfile
from pathlib import Path

import numpy as np

import mcmc_coord as mc
from mcmc_coord.shipped import config_dir  # the shipped configs, from any folder
from mcmc_coord import figures
from mcmc_coord.analysis.edges import condition_draws, edge_map
from mcmc_coord.report.run import cold_chain_trace

CONFIG = Path(os.environ.get("MCMC_COORD_CONFIGS", config_dir())) / "uhlrich2022_sub1.toml"
IID = Path(os.environ.get("MCMC_COORD_RUN", "../runs/uhlrich2022_sub1"))
OUT = Path(tempfile.mkdtemp(prefix="mcmc-coord-edges-")) / "run"
TARGET = "knee_impulse_high"
settings = {"run.sampler": "tempering", "run.target": TARGET, "run.samples": 600, "run.chains": 4,
            "run.beta": 7.0, "run.proposal_size": 20}
edges_run = mc.run(mc.load_config(CONFIG, overrides=settings), OUT, executor="inline", log=print)

# %% [markdown]
# The cold chain is the rung at inverse temperature 1: it samples the tilted target
# exp(beta x knee impulse / all-ones knee impulse) exactly. The edge rung (inverse temperature 3)
# samples a sharper version of it and usually finds the extremes. The warnings say whether the
# cold chain's statistics can be trusted yet.

# %%
diag = edges_run.diagnostics()
rex = diag["tempering"]
print("ladder (inverse temperatures):", np.round(rex["ladder_beta"], 3), "; cold chain = rung", rex["target_rung"])
print("swap rates:", np.round(rex["swap_rate"], 2), "; move acceptance:", np.round(rex["acceptance_per_rung"], 2))
print("cold chain:", {k: round(v, 3) for k, v in rex["cold_chain"]["target"].items()})
print("warnings:", diag["warnings"] or "none")
trace = cold_chain_trace(OUT, diag["trial"], rex["target_rung"])
fig = figures.trace_figure(trace, rex["adapt_steps"], np.array([rex["ladder_beta_initial"], rex["ladder_beta"]]),
                           "knee impulse (BW s)")

# %% [markdown]
# The edges of each run: the most extreme solution and which muscles are fixed at one level
# among the top 1 % of distinct weight vectors. The tempered solutions are biased toward the edge
# by design: compare their extremes, never their bands, with the iid run's. With a few hundred
# solves the top 1 % is a handful of vectors, so many muscles look fixed; 10,000 solves settle it.

# %%
trial = diag["trial"]
rows = {}
for label, folder in (("replica exchange", OUT), ("iid", IID)):
    values, weights, names = condition_draws(folder, trial, "unconstrained", TARGET)
    high = edge_map(values, weights, names)["high"]
    print(f"{label}: {values.size} solves, highest knee impulse {high['value']:.3f} BW s;",
          "fixed in the top 1 %:", high["required"] or "none")
    rows[f"highest, {label}"] = list(high["weights"].values())
fig = figures.heatmap_figure(rows, list(names), "weight vectors of the highest knee impulse")
