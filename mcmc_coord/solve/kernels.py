"""Which implementation runs the solver's hot loops: "numba" (``compiled``: the Newton kernel and
the capacity tables' interpolation, compiled) or "numpy" (the reference implementation, and the
fallback where numba is not installed or cannot be imported).
"""
from __future__ import annotations

import functools
import os

from ..errors import SolveError


@functools.cache
def _load():
    """The compiled module, or None where numba is missing or cannot be imported. Imported on the
    first solve, not with the package: ``import mcmc_coord`` stays numpy-only and quick (numba
    itself takes about a second to import)."""
    try:
        from . import compiled
    except ImportError:  # numba not installed for this Python
        return None
    return compiled


def compiled():
    """The numba kernels (``mcmc_coord.solve.compiled``)."""
    module = _load()
    if module is None:
        raise SolveError("the numba kernel was asked for, but numba is not installed for this Python (pip install numba)")
    return module


#: the implementations of the shared-matrix Newton loop: "numpy" (``dual_newton``, the reference)
#: and "numba" (``compiled``: the same method, compiled; agrees to round-off, ``tests/test_kernel.py``)
KERNELS = ("numba", "numpy")


def default_kernel() -> str:
    """The kernel ``solve_block`` uses: ``MCMC_COORD_KERNEL`` (numba or numpy) when set, else numba
    when it is installed, else numpy. Read when a solve asks (so a bad value is a one-line error
    of the run, not a failed import). Asking for numba without it is an error, not a silent
    fallback (the run would be several times slower than its user expects)."""
    choice = os.environ.get("MCMC_COORD_KERNEL", "").strip().lower() or ("numba" if _load() else "numpy")
    if choice not in KERNELS:
        raise SolveError(f"MCMC_COORD_KERNEL={choice!r}: expected one of {', '.join(KERNELS)}")
    if choice == "numba" and _load() is None:
        raise SolveError("MCMC_COORD_KERNEL=numba, but numba is not installed for this Python (pip install numba)")
    return choice


def warm_up() -> str:
    """Compile the numba kernels now, or load them from numba's cache (``__pycache__`` beside
    ``compiled.py``; once per machine and Python, some seconds to a minute on a loaded machine).
    A run calls it in the parent before starting worker processes, so the workers load the
    cached code instead of each compiling it at once. Returns the kernel in use."""
    import numpy as np

    kernel = default_kernel()
    if kernel == "numba":
        MA = np.array([[0.05, 0.0], [0.02, 0.03]])
        ones = np.ones((1, 2))
        compiled().dual_newton_shared(MA, 1000.0 * ones, ones, 2.0 * ones, 2.0 * ones, ones, 0.0 * ones, ones,
                                    0.0 * ones, np.zeros((1, 2)), 1e-9, 200)
        grid = np.array([0.0, 1.0])
        compiled().interpolate_tables(grid, np.ones((2, 2)), np.ones((2, 2)), 0.5 * ones, np.empty((1, 2)),
                                    np.empty((1, 2)))
        compiled().warm_window()
    return kernel
