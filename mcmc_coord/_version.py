"""The package version, in the one place it is written (``mcmc_coord.__version__`` re-exports it).

A module of its own, below everything, so the prepared-trial cache and the run manifests can name
the version without importing the package's face (``mcmc_coord/__init__.py`` imports the API).
"""
__version__ = "0.1.0"
