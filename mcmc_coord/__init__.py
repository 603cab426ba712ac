"""mcmc_coord: how people could coordinate their muscles to produce the same walking motion.

Layers (data flows one way): configuration -> prepare (OpenSim, once per trial, cached) ->
sampler (weight vectors) -> workers (batched static optimisation + contact forces) -> Parquet
-> analysis / diagnosis -> report. The numerical core (``mcmc_coord.solve``,
``mcmc_coord.contact``) takes arrays and returns arrays: no OpenSim, no I/O.

The public API (``help(mcmc_coord.run)`` and so on)::

    import mcmc_coord as mc
    cfg = mc.load_config("configs/uhlrich2022_sub1.toml", overrides={"run.samples": 500})
    run = mc.run(cfg, "runs/small")                 # a Run: the folder it wrote
    run.bands().curves["knee"]                      # (samples, 101) knee contact force, BW
    run = mc.open_run("runs/uhlrich2022_sub1")      # a folder made earlier, on any machine
    gap = mc.diagnose("bicer2022_gc5", "all", "eTibia_data.mat")

Importing the package imports neither OpenSim nor dask; the workflows load them when they need
them (prepare: OpenSim; run with a cluster: dask).
"""
from ._version import __version__  # noqa: F401  (re-exported, listed in __all__)

# ``solve`` names both the subpackage and its function. The import system binds a subpackage to
# its parent's attribute on the subpackage's first import only, so importing it here, once, and
# binding the function after keeps ``mcmc_coord.solve`` the function however ``mcmc_coord.solve.*``
# is imported later. The subpackage loads numpy only (its QP backend loads when a QP is solved).
from .solve import SOProblem, SOSolution, simulate, solve  # noqa: F401  (re-exported)

#: the public names and the module each comes from; loaded on first use (PEP 562), so that
#: ``import mcmc_coord`` stays cheap: no scipy, pyarrow, osqp, dask or OpenSim until a function
#: that needs them runs.
_PUBLIC = {
    "Diagnosis": "api", "calibrate": "api", "cohort": "api", "diagnose": "api", "load_config": "api",
    "modes": "api", "prepare": "api", "run": "api", "run_many": "api",
    "Run": "run_folder", "open_run": "run_folder",
}

__all__ = sorted([*_PUBLIC, "SOProblem", "SOSolution", "__version__", "simulate", "solve"])


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'mcmc_coord' has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(f".{_PUBLIC[name]}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return __all__
