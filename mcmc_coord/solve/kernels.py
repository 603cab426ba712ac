"""Which implementation runs the solver's hot loops: "numba" (``compiled``: the Newton kernel and
the capacity tables' interpolation, compiled) or "numpy" (the reference implementation, and the
fallback where numba is not installed). Pure selection logic; no numerical code.
"""
from __future__ import annotations

import os

from ..errors import SolveError

try:  # the compiled kernel (numba); without it, or with MCMC_COORD_KERNEL=numpy, the numpy path
    from . import compiled
except ImportError:  # numba not installed for this Python
    compiled = None

#: the implementations of the shared-matrix Newton loop: "numpy" (``dual_newton``, the reference)
#: and "numba" (``compiled``: the same method, compiled; agrees to round-off, ``tests/test_kernel.py``)
KERNELS = ("numba", "numpy")


def default_kernel() -> str:
    """The kernel ``solve_block`` uses: ``MCMC_COORD_KERNEL`` (numba or numpy) when set, else numba
    when it is installed, else numpy. Read when a solve asks (so a bad value is a one-line error
    of the run, not a failed import). Asking for numba without it is an error, not a silent
    fallback (the run would be several times slower than its user expects)."""
    choice = os.environ.get("MCMC_COORD_KERNEL", "").strip().lower() or ("numba" if compiled else "numpy")
    if choice not in KERNELS:
        raise SolveError(f"MCMC_COORD_KERNEL={choice!r}: expected one of {', '.join(KERNELS)}")
    if choice == "numba" and compiled is None:
        raise SolveError("MCMC_COORD_KERNEL=numba, but numba is not installed for this Python (pip install numba)")
    return choice
