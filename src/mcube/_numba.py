"""numba, imported the way mcube's kernels need it.

Every compiled kernel imports ``njit``/``prange`` from here. numba's first
compilation or cache load in a process imports its array-math registry,
which probes for BLAS by importing ``scipy.linalg`` (0.2 s on the 2-core
reference machine, a tenth of the whole ``mcube extract`` of a CT). No mcube
kernel calls BLAS (``np.dot``, ``np.linalg``) inside compiled code, so the
registry is imported here with that probe answered "absent"; scipy itself
stays importable for the Python code that uses it. The only effect inside
numba is that jitted ``np.cov``/``np.corrcoef`` would use a plain loop for
their inner products.
"""
from __future__ import annotations

import sys

import numba
from numba import njit, prange, types  # noqa: F401  (re-exported)

_PROBE = "scipy.linalg.cython_blas"


def _registry_without_blas_probe() -> None:
    if "numba.np.arraymath" in sys.modules or "scipy.linalg" in sys.modules:
        return  # already imported, or scipy.linalg is loaded anyway: nothing to save
    sys.modules[_PROBE] = None  # makes the probe's import fail at once
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        if sys.modules.get(_PROBE, 0) is None:
            del sys.modules[_PROBE]


_registry_without_blas_probe()

__all__ = ["numba", "njit", "prange", "types"]
