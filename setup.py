"""Only what pyproject.toml cannot say: the wheel maps the checkout's top-level ``configs/`` (the
one copy, the source of truth) to the package data ``mcmc_coord/configs``, so an installed
package finds its shipped configurations through importlib.resources (``mcmc_coord.shipped``).
The top-level ``workers/`` (a site's worker launch script) is not installed: the dask side the
package needs is ``mcmc_coord.cluster``.
"""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["mcmc_coord*"]) + ["mcmc_coord.configs", "mcmc_coord.configs.cohorts"],
    package_dir={"mcmc_coord.configs": "configs"},
)
