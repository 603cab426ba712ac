# %% [markdown]
# # Quick start: a small Monte Carlo run from Python
#
# Everything the `mcmc-coord` command does is a call into the library. This notebook runs a
# 200-sample job on the default subject in this process (no cluster), opens the folder it wrote,
# and draws the knee band. Set `MCMC_COORD_CACHE` to reuse a prepared trial; the first prepare of
# the subject runs OpenSim (about 12 s).

# %%
import os
import tempfile
from pathlib import Path

import mcmc_coord as mc
from mcmc_coord.shipped import config_dir  # the shipped configs, from any folder
from mcmc_coord import figures

CONFIG = Path(os.environ.get("MCMC_COORD_CONFIGS", config_dir())) / "uhlrich2022_sub1.toml"
OUT = Path(tempfile.mkdtemp(prefix="mcmc-coord-quickstart-")) / "run"
cfg = mc.load_config(CONFIG, overrides={"run.samples": 200, "run.chunk_size": 100})
run = mc.run(cfg, OUT, executor="inline", log=print)
print(run.summary.to_dict()["seconds"], "s;", run.plans)

# %% [markdown]
# The run folder is a `Run`: its results are Parquet (`run.results(...).to_pandas()` for a
# DataFrame), its bands the Monte Carlo paper's analysis.

# %%
knee = run.results(columns=["sample", "frame", "time", "jcf_walker_knee_l_res"])
print(knee.num_rows, "rows; peak knee resultant", round(max(knee["jcf_walker_knee_l_res"].to_pylist()), 1), "N")
bands = run.bands()
fig = figures.band_figure(bands)

# %%
print(run.summary_tables()["table3_stance"])
