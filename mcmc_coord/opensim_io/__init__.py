"""The only package that imports OpenSim.

``prepare.extract`` turns a trial's settings and files (``mcmc_coord.specs.PrepareSpec``,
``TrialFiles``; never the configuration, which ``mcmc_coord.workflows.prepare`` reads) into a
:class:`mcmc_coord.trial.PreparedTrial`;
``reference_tools`` runs OpenSim's own analyses (JointReaction, StaticOptimization, inverse
dynamics) as yardsticks for tests and for generating withheld-effect data. Import the submodules
explicitly; importing this package does not import OpenSim.
"""
import sys

_quiet_requested = False


def quiet_opensim() -> None:
    """What the entry points call: OpenSim's log at "error" unless its user chose another level
    (``model.quiet_opensim``), without importing OpenSim (a run whose trial is in the prepare
    cache never needs it): done now when ``model`` is loaded, else when it is (every module here
    that uses OpenSim imports ``model``)."""
    global _quiet_requested
    _quiet_requested = True
    model = sys.modules.get(f"{__name__}.model")
    if model is not None:
        model.quiet_opensim()


def quiet_requested() -> bool:
    """Whether an entry point asked for OpenSim's quiet log (``quiet_opensim``)."""
    return _quiet_requested
