# %% [markdown]
# # Cohorts
#
# Tables 2 and 3 of the Monte Carlo paper for groups of runs, with between-group tests, from a
# cohort file (`configs/cohorts/*.toml`). Set `MCMC_COORD_COHORT`; the member runs must exist
# (`mcmc-coord cohort FILE --run-missing` makes them).

# %%
import os
from pathlib import Path

import mcmc_coord as mc
from mcmc_coord.shipped import config_dir  # the shipped configs, from any folder
from mcmc_coord.analysis.cohorts import cohort_tables, load_cohort, markdown_tables
from mcmc_coord.workflows.run import trial_label

COHORT = Path(os.environ.get("MCMC_COORD_COHORT", config_dir() / "cohorts" / "kainz_td_vs_pa.toml"))
CONFIGS = Path(os.environ.get("MCMC_COORD_CONFIGS", config_dir()))
RUNS = Path(os.environ.get("MCMC_COORD_RUNS", "../runs"))
cohort = load_cohort(COHORT)
summaries = {}
for names in cohort.groups.values():
    for name in names:
        cfg = mc.load_config(CONFIGS / f"{name}.toml")
        run = mc.open_run(cohort.run_folder(name, RUNS))
        summaries[name] = run.summary_tables(trial_label(cfg), cfg.run.condition)
tables = cohort_tables(cohort, summaries)
print(markdown_tables(tables))

# %%
for key, tests in tables["tests"].items():
    print(key, {m: round(t["p"], 3) for m, t in tests.items() if "stance_bw" in m and "10_90" not in m})
