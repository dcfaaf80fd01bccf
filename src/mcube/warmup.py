"""Load compiled kernels ahead of their first use, beside the smoothing or the decimation.

numba loads a cached kernel on its first call in each process: 4-13 ms per
kernel, about 0.13 s for the twenty that the print-readiness check and the
deviation's query side need. The guarded stages only reach them after
decimation, whose kernels release the GIL and leave CPU to spare (one core
for a small mesh; a large one is decimated on two threads that wait for
each other at every sweep). So :func:`start` loads them in a thread while
decimation runs, by checking and measuring a tiny solid through the same
code paths (the same argument types, so the same compiled versions);
:func:`load_early` does it earlier still, beside the smoothing.
Measured on the pancreas command, with the deviation's reference half
prepared the same way: 3.20 s, against 3.33 s with both done afterwards.

The caller must :meth:`Future.result` the returned future before it calls
a parallel kernel itself: some threading layers (numba's ``workqueue``) do
not allow two threads to launch parallel kernels at the same time. Nothing
here can fail the pipeline; an error only means the loads happen later.
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from .model import Mesh

log = logging.getLogger("mcube")

#: What this process has loaded already (a batch worker meshes many structures).
_LOADED: set[str] = set()
_DECIMATION_LOCK = threading.Lock()


def _octahedron(r: float, outward: bool = True) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]], dtype=np.float64)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
                 dtype=np.int64)
    return v, (f if outward else f[:, ::-1].copy())


def tiny_solid() -> Mesh:
    """An octahedron with an octahedral cavity: two shells, one inward-facing (the cavity path of the check)."""
    v0, f0 = _octahedron(2.0)
    v1, f1 = _octahedron(1.0, outward=False)
    return Mesh(np.concatenate([v0, v1]), np.concatenate([f0, f1 + len(v0)]))


def load_extraction_kernels() -> None:
    """Import numba and load the extraction's kernels for CT-like int16 data (a tiny block; never raises)."""
    try:
        from .model import Volume
        from .stages.extract import extract_surface

        block = np.zeros((6, 6, 6), dtype=np.int16)
        block[2:4, 2:4, 2:4] = 1000
        extract_surface(Volume(block, np.eye(4), kind="intensity"), 300.0, inside="above")
    except Exception as exc:  # only a missed head start
        log.debug("extraction warm-up failed: %s", exc)


def load_decimation_kernels() -> None:
    """Decimate :func:`tiny_solid` (in the caller's thread): its kernels are then
    loaded before :func:`start` competes for numba's compiler lock."""
    if "decimation" in _LOADED:
        return
    from .stages import decimate_split
    from .stages.decimate import decimate

    with _DECIMATION_LOCK:  # threads of one process (dask) may get here together
        if "decimation" not in _LOADED:
            decimate(tiny_solid(), reduction=0.5)  # (small: the serial kernel, no recursion)
            decimate_split.load_kernels()
            _LOADED.add("decimation")


def load_mesh_kernels(deviation: bool = True) -> None:
    """Run the check (full and incremental) and the deviation once on :func:`tiny_solid`."""
    from .check import check_mesh

    solid = tiny_solid()
    first = check_mesh(solid, locate=True)
    changed = np.zeros(solid.n_faces, dtype=bool)
    changed[0] = True
    check_mesh(solid, locate=True, changed=changed, known_pairs=first.intersecting_pairs)
    if deviation:
        from .stages.deviation import surface_deviation

        surface_deviation(solid, solid.copy_with(vertices=solid.vertices * 1.01))


def _quietly(deviation: bool) -> None:
    try:
        load_mesh_kernels(deviation)
    except Exception as exc:  # only a missed head start; the real calls report real errors
        log.debug("kernel warm-up failed: %s", exc)
        return
    _LOADED.update(("mesh", "deviation") if deviation else ("mesh",))


def parallel_launches_are_threadsafe() -> bool:
    """Whether two threads may launch numba's parallel kernels at once.

    numba's ``omp`` and ``tbb`` threading layers allow it, ``workqueue``
    does not. Before the first parallel kernel has chosen the layer, the
    answer is what numba's default choice will be (tbb, then omp, then
    workqueue: whichever of their modules imports).
    """
    import importlib

    from ._numba import numba

    try:
        return numba.threading_layer() in ("omp", "tbb")
    except ValueError:  # not chosen yet
        pass
    layer = str(numba.config.THREADING_LAYER)
    if layer in ("omp", "tbb"):
        return True
    if layer not in ("default", "threadsafe"):
        return False
    for pool in ("tbbpool", "omppool"):
        try:
            importlib.import_module("numba.np.ufunc." + pool)
            return True
        except ImportError:
            continue
    return False


class Early:
    """:func:`load_early` running in a thread: ``decimation`` is set once the
    decimation's kernels are in, ``done`` is the Future of the whole."""

    def __init__(self, deviation: bool):
        self.decimation = threading.Event()
        self.warms = parallel_launches_are_threadsafe()
        self.done = in_thread(lambda: self._run(deviation))

    def _run(self, deviation: bool) -> None:
        try:
            load_decimation_kernels()
        finally:
            self.decimation.set()
        if self.warms:  # (its parallel kernels run next to the smoothing's)
            _quietly(deviation)


def load_early(deviation: bool) -> Early:
    """Start loading the decimation's kernels, then the check's and deviation's, in a thread.

    For the time the smoothing kernels run without the GIL and leave a core
    partly idle (half of one for Taubin's passes on two cores): these
    GIL-bound loads fill it instead of competing with the decimation's two
    threads later. The warm-up part only when the threading layer lets two
    threads launch parallel kernels at once (``Early.warms``).
    """
    return Early(deviation)


def in_thread(fn):
    """``fn()`` in a one-off thread; returns its Future."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcube-load")
    fut = pool.submit(fn)
    pool.shutdown(wait=False)
    return fut


def start(deviation: bool = True):
    """:func:`load_mesh_kernels` in a thread; returns a Future (never raises).

    Once they are loaded in this process, the future returned is already done.
    """
    from concurrent.futures import Future

    if "mesh" in _LOADED and ("deviation" in _LOADED or not deviation):
        done: Future = Future()
        done.set_result(None)
        return done
    return in_thread(lambda: _quietly(deviation))
