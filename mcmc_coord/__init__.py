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
from ._version import __version__  # noqa: F401 - the one version, re-exported

# The subpackage ``diagnose`` and the module ``modes`` share their names with API functions.
# Import them first: the import system binds a submodule to its parent's attribute only on its
# first import, so the functions bound below stay what ``mcmc_coord.diagnose`` / ``.modes`` mean
# however the submodules are imported later (planted bug: ``mc.diagnose`` turning into a module).
from . import diagnose as _diagnose_package, modes as _modes_module  # noqa: E402, F401
from .api import Diagnosis, calibrate, cohort, diagnose, load_config, modes, prepare, run  # noqa: E402
from .run_folder import Run, open_run  # noqa: E402
from .solve import SOProblem, SOSolution, simulate, solve  # noqa: E402

__all__ = ["Diagnosis", "Run", "SOProblem", "SOSolution", "__version__", "calibrate", "cohort", "diagnose",
           "load_config", "modes", "open_run", "prepare", "run", "simulate", "solve"]
