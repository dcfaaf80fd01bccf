"""numba, imported the way mcube's kernels need it.

Every compiled kernel imports ``njit``/``prange`` from here, and numba is
first imported here (:func:`_import_numba`: without PyYAML and SciPy). Three
more start-up costs of numba are trimmed, each paid once per process on the
critical path of every ``mcube extract`` (measured on the 2-core reference
machine):

* **The registry refresh before a cache load.** ``Cache.load_overload``
  refreshes the whole typing and lowering registry (imports ``numba.np``,
  ``numba.cpython`` and cffi support, installs ~2000 templates) before it
  reads a kernel from the on-disk cache: 0.11 s of the first extraction, for
  nothing the loaded machine code uses. :func:`_load_without_refresh` loads
  with only the runtime (NRT) initialised, which the code does call. Any
  compilation (a cache miss) still refreshes first, in numba's compiler, so
  compiled and loaded kernels are the same; the suite runs both ways (a
  fresh clone compiles, a second run loads).
* **Lock events on every LLVM call.** numba registers callbacks on
  llvmlite's API lock that broadcast a ``numba:llvm_lock`` event around each
  of the ~300 LLVM calls a cache load makes (for compile-time statistics in
  numba's event API, which mcube does not listen to): a fifth of the load
  time (0.29 -> 0.23 s for the 31 kernels of decimation, the check and the
  deviation). :func:`_quiet_llvm_lock` unregisters them.
* **The BLAS probe.** numba's array-math module probes for BLAS by
  importing ``scipy.linalg`` (0.12-0.2 s) when it is first imported, by the
  refresh or by a cache load (a loaded kernel's environment names the
  modules of the ``np.*`` implementations inlined into it). No mcube kernel
  calls BLAS inside compiled code, so the module is imported here with the
  probe answered "absent". The only effect inside numba: jitted
  ``np.cov``/``np.corrcoef`` would use a plain loop.
"""
from __future__ import annotations

import os
import sys


def _import_numba() -> None:
    """``import numba`` without its two optional imports that do nothing here.

    numba imports PyYAML to read a ``.numba_config.yaml`` in the working
    directory, and SciPy to check that it is not older than 1.0: 15 + 13 ms
    of every command's start, on its critical path. When there is no such
    file (and mcube requires SciPy >= 1.11), both are hidden from that one
    import, which numba handles as "not installed"; both stay importable.
    """
    if "numba" in sys.modules:
        return
    hidden = [m for m in ("yaml", "scipy") if m not in sys.modules]
    if os.path.exists(".numba_config.yaml") and "yaml" in hidden:
        hidden.remove("yaml")  # numba reads it: keep that behaviour
    for m in hidden:
        sys.modules[m] = None  # makes "import m" raise ImportError at once
    try:
        import numba  # noqa: F401
    finally:
        for m in hidden:
            if sys.modules.get(m, 0) is None:
                del sys.modules[m]


_import_numba()

import numba  # noqa: E402
from numba import njit, prange, types  # noqa: E402,F401  (re-exported)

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


def _load_without_refresh() -> bool:
    """Make numba's cache loads skip the registry refresh; False if this numba's cache API is not the known one."""
    try:
        from numba.core.caching import Cache
        from numba.core.runtime import rtsys
    except ImportError:
        return False
    load = Cache.load_overload
    if getattr(load, "_mcube", False):
        return True
    if not (hasattr(Cache, "_load_overload") and hasattr(Cache, "_guard_against_spurious_io_errors")
            and hasattr(rtsys, "initialize")):
        return False

    def load_overload(self, sig, target_context):
        # numba's own version, less ``target_context.refresh()``: the loaded
        # library is machine code linked against the runtime, nothing more.
        rtsys.initialize(target_context)
        with self._guard_against_spurious_io_errors():
            return self._load_overload(sig, target_context)

    load_overload._mcube = True
    load_overload.__doc__ = load.__doc__
    Cache.load_overload = load_overload
    return True


def _quiet_llvm_lock() -> None:
    """Unregister numba's ``numba:llvm_lock`` event callbacks from llvmlite's API lock (statistics only)."""
    try:
        from llvmlite.binding import ffi
        registered = list(getattr(ffi.lib._lock, "_cblist", ()))
        for acquire, release in registered:
            if getattr(acquire, "__module__", "") == "numba.core.base":
                ffi.unregister_lock_callback(acquire, release)
    except Exception:  # an llvmlite without these internals: keep the events
        pass


_load_without_refresh()
_quiet_llvm_lock()
# Cache loads still import the numba modules that a kernel's environment
# names (its inlined np.* implementations live in numba.np.arraymath), so
# the probe is pre-empted either way.
_registry_without_blas_probe()

__all__ = ["numba", "njit", "prange", "types"]
