"""The only package that imports OpenSim.

``prepare.extract`` turns a trial's settings and files (``mcmc_coord.specs.PrepareSpec``,
``TrialFiles``; never the configuration, which ``mcmc_coord.workflows.prepare`` reads) into a
:class:`mcmc_coord.trial.PreparedTrial`;
``reference_tools`` runs OpenSim's own analyses (JointReaction, StaticOptimization, inverse
dynamics) as yardsticks for tests and for generating withheld-effect data. Import the submodules
explicitly; importing this package does not import OpenSim.
"""
