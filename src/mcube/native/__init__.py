"""mcube's compiled kernels: plain C, built once by ``pip install``, called through ctypes.

Why C rather than numba (measured on the 2-core reference machine, numba
0.68): numba compiled mcube's ~100 kernels for 124 CPU-seconds on the first
run after every install (134 s wall for the README's quick start), and each
further code path compiled on its first use (4-19 s); every new venv,
container, CI job and cluster worker paid it again, and two processes
compiling at once each paid it in full. Warm, a process still spent ~0.5 s
importing numba and loading its cached kernels. The same kernels in C
compile in seconds inside ``pip install`` and load with the library in about
a millisecond.

Why ctypes rather than the NumPy C-API: the kernels take raw pointers and
sizes, so the library has no ABI tie to one NumPy release, and ctypes
releases the GIL for every foreign call, so :func:`parallel` runs a kernel
on all cores from an ordinary thread pool (no OpenMP, which not every
platform compiler has). ``numpy.ctypeslib.ndpointer`` checks dtype and
contiguity of every array argument before the call.
"""
from __future__ import annotations

import ctypes
import importlib.util
import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.ctypeslib import ndpointer

from ..errors import McubeError

__all__ = ["F64", "I64", "I32", "U8", "f64", "i64", "kernel", "parallel", "each", "threads", "set_threads", "library"]


class KernelsMissing(McubeError):
    exit_code = 1


_LIB: ctypes.CDLL | None = None
_LIB_LOCK = threading.Lock()


def library() -> ctypes.CDLL:
    """The loaded kernel library (``mcube.native._kernels``, built by pip)."""
    global _LIB
    if _LIB is None:
        with _LIB_LOCK:
            if _LIB is None:
                spec = importlib.util.find_spec("mcube.native._kernels")
                if spec is None or not spec.origin:
                    raise KernelsMissing(
                        "mcube's compiled kernels are not built; reinstall with `pip install .` "
                        "(it needs the platform's C compiler, e.g. gcc)")
                _LIB = ctypes.CDLL(spec.origin)
    return _LIB


def _array(dtype) -> type:
    return ndpointer(dtype=dtype, flags="C_CONTIGUOUS")


#: Argument types: C-contiguous arrays of one dtype, and scalars.
F64 = _array(np.float64)
I64 = _array(np.int64)
I32 = _array(np.int32)
U8 = _array(np.uint8)
f64 = ctypes.c_double
i64 = ctypes.c_int64


class kernel:
    """A C function of the library, bound with its signature on first call.

    ``kernel("six_volume", [F64, I64, i64, F64], f64)`` declares
    ``double six_volume(const double*, const int64_t*, int64_t, const double*)``.
    """

    __slots__ = ("name", "argtypes", "restype", "_fn")

    def __init__(self, name: str, argtypes: list, restype=None):
        self.name, self.argtypes, self.restype, self._fn = name, argtypes, restype, None

    def __call__(self, *args):
        fn = self._fn
        if fn is None:
            fn = getattr(library(), self.name)
            fn.argtypes, fn.restype = self.argtypes, self.restype
            self._fn = fn
        return fn(*args)


# ---------------------------------------------------------------------------
# Threads
# ---------------------------------------------------------------------------

_THREADS: int | None = None
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()
#: set in the pool's threads: a parallel call from inside one runs serially (no waiting on itself)
_IN_POOL = threading.local()


def _available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def threads() -> int:
    """Threads a parallel kernel uses: :func:`set_threads`, else ``MCUBE_THREADS``, else the usable cores."""
    if _THREADS is not None:
        return _THREADS
    env = os.environ.get("MCUBE_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return _available_cores()


def set_threads(n: int | None) -> None:
    """Use ``n`` threads for parallel kernels from now on (``None``: back to the default)."""
    global _THREADS
    _THREADS = None if n is None else max(1, int(n))


def _forget_pool() -> None:
    """In a forked child: the parent's pool threads do not exist here; start afresh."""
    global _POOL, _POOL_SIZE, _POOL_LOCK
    _POOL, _POOL_SIZE, _POOL_LOCK = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _mark_pool_thread() -> None:
    _IN_POOL.active = True


def _pool(n: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < n:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="mcube", initializer=_mark_pool_thread)
            _POOL_SIZE = n
        return _POOL


def parallel(fn, n_items: int, *, min_items: int = 1, chunks: int | None = None) -> list:
    """Run ``fn(start, stop)`` over ``range(n_items)`` split into contiguous chunks, on :func:`threads` threads.

    ``fn`` should call a kernel (the GIL is released for it). Chunks are
    at least ``min_items`` long; ``chunks`` asks for a number of them (default:
    one per thread; more than threads, for a result that must not depend on
    the thread count, or for uneven work). Each thread, the calling one
    included, takes the next chunk as it finishes one. Returns the results
    in chunk order.
    """
    n = threads()
    parts = max(1, min(chunks or n, n_items // max(min_items, 1) or 1))
    bounds = np.linspace(0, n_items, parts + 1).astype(np.int64)
    ranges = [(int(bounds[i]), int(bounds[i + 1])) for i in range(parts)]
    if parts == 1 or n == 1 or getattr(_IN_POOL, "active", False):
        return [fn(a, b) for a, b in ranges]
    results: list = [None] * parts
    order = itertools.count()  # (its next() is atomic)

    def drain() -> None:
        for i in iter(order.__next__, parts):
            if i >= parts:
                return
            results[i] = fn(*ranges[i])

    helpers = min(n, parts) - 1
    pool = _pool(helpers)
    futures = [pool.submit(drain) for _ in range(helpers)]
    drain()
    for f in futures:
        f.result()
    return results


def each(fn, items: list, *, cost=None) -> list:
    """``[fn(item) for item in items]`` on :func:`threads` threads, results in order.

    For many independent pieces of work of uneven size (the structures of a
    label map): each thread takes the next item as it finishes one, the
    costliest first when ``cost(item)`` is given, and kernels called inside
    run serially in their thread (the items are the parallelism). The first
    exception raised is raised here, after the running items finish.
    """
    n = min(threads(), len(items))
    if n <= 1 or getattr(_IN_POOL, "active", False):
        return [fn(x) for x in items]
    order = sorted(range(len(items)), key=lambda i: -cost(items[i])) if cost is not None else list(range(len(items)))
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="mcube-each", initializer=_mark_pool_thread) as pool:
        futures = {i: pool.submit(fn, items[i]) for i in order}
        return [futures[i].result() for i in range(len(items))]

