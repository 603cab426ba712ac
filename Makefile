# mcmc_coord: make targets (see README). Every target sets up the environment first.
# PYTHON: the newest supported CPython that runs here (OpenSim 4.6 has wheels for 3.11-3.13), or
# PYTHON=... (a pyenv shim of a version that is not active does not run, so each is tried).
PYTHON ?= $(shell for p in python3.13 python3.12 python3.11; do $$p -c 'import sys' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV   ?= .venv
BIN    := $(VENV)/bin
CONFIG ?= configs/uhlrich2022_sub1.toml
ARGS   ?=

.PHONY: setup data run test test-fast lint docs bench notebooks clean print-python

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON)" || { echo "needs CPython 3.11, 3.12 or 3.13 (python3.13/3.12/3.11 on PATH), or PYTHON=..."; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(not (3, 11) <= sys.version_info[:2] <= (3, 13))' 2>/dev/null || \
		{ echo "$(PYTHON) is not CPython 3.11-3.13 (the versions OpenSim 4.6 publishes wheels for); set PYTHON=..."; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -c "import sys, opensim, numpy, scipy, osqp, qpsolvers, dask.distributed, pyarrow; print('environment ready: python', sys.version.split()[0], '/ opensim', opensim.GetVersion())"
	@touch $@

data: setup
	$(BIN)/mcmc-coord data fetch

# The main job: prepare the trial (OpenSim, cached) and solve its configured sample count.
run: setup
	$(BIN)/mcmc-coord run $(CONFIG) $(ARGS)

test: setup
	$(BIN)/python -m pytest -q $(ARGS)

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow" $(ARGS)

lint: setup
	$(BIN)/ruff check mcmc_coord tests bench notebooks docs/_gen
	$(BIN)/lint-imports

# the docs site (mkdocs.yml) into site/, warnings as errors; its tools are the `docs` extra.
# The NO_/DISABLE_ variables silence banners that mkdocs-material and a plugin print about
# MkDocs 2 (pyproject pins mkdocs < 2).
docs: $(VENV)/.docs-installed
	NO_MKDOCS_2_WARNING=1 DISABLE_MKDOCS_2_WARNING=true $(BIN)/mkdocs build --strict --site-dir site

$(VENV)/.docs-installed: $(VENV)/.installed pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	@touch $@

# solver, validation, run, analysis, diagnose (bench/run.py), the separate-process cluster and
# the machine-relative ratios (bench/perf.py: dense GFLOP/s, solver, iid and tempering end to end,
# one diagnosis, the five-trial in-vivo diagnosis, the ten-child cohort replay),
# the cost of `import mcmc_coord` (bench/import_time.py), the EMG-assisted weights sweep;
# the long ones run on their own: bench/mcmc.py, bench/preset_fidelity.py, bench/withheld.py
bench: setup
	$(BIN)/python bench/run.py $(ARGS)
	$(BIN)/python bench/cluster.py
	$(BIN)/python bench/perf.py
	$(BIN)/python bench/import_time.py
	$(BIN)/python bench/assisted_weights.py all
	$(BIN)/python bench/assisted_weights.py all --unscaled

# every notebook executed headless, after making the small runs they read (notebooks/run_all.py)
notebooks: setup
	$(BIN)/python notebooks/run_all.py $(ARGS)

print-python:
	@echo $(PYTHON)

clean:
	rm -rf $(VENV) .venv-* cache .pytest_cache site
