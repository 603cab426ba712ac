# mcmc_coord: make targets (see README). Every target sets up the environment first.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
CONFIG ?= configs/uhlrich2022_sub1.toml
ARGS   ?=

.PHONY: setup data run test test-fast bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "needs $(PYTHON) (the opensim wheel on PyPI is for CPython 3.11); set PYTHON=..."; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -c "import opensim, numpy, scipy, osqp, qpsolvers, dask.distributed, pyarrow; print('environment ready: opensim', opensim.GetVersion())"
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

bench: setup
	$(BIN)/python bench/run.py $(ARGS)

clean:
	rm -rf $(VENV) cache .pytest_cache
