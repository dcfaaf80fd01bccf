"""Fast, watertight marching cubes (Lewiner MC33 topology, Flying-Edges passes).

:func:`marching_cubes_fast` extracts the isosurface of a 3-D array in index
space. It applies the same triangulation rules as scikit-image's Lewiner
marching cubes (Chernyaev's MC33 cases with Lewiner's face and interior
tests; tables in :mod:`mcube.stages.mc_tables`), so volumes and topology
agree with it, but:

* every vertex is shared: exactly one vertex per grid edge the surface
  crosses (plus vertices inside the cube for the MC33 tilings that need
  them), so a closed surface is an edge-manifold, consistently oriented
  mesh without a merging step;
* tilings whose inner edges lie in a cube face (Lewiner's tunnels) are
  split so the cube on the other side can never share such an edge; that
  is where scikit-image's output is non-manifold (two sheets on one edge),
  mostly on 0/1 masks;
* it reads the array in place, in its own dtype (uint8, int16, float32 or
  float64; others are cast exactly, see :func:`kernel_dtype`) and memory
  order (C or Fortran), optionally only a window of it and with a virtual
  layer of padding around it (``window=``, ``pad=``: no padded copy);
* it can write world coordinates and world-outward winding directly
  (``affine=``, ``offset=``, ``flip=``: no second pass over the mesh);
* it runs in three parallel passes over slabs of the slowest axis, in the
  spirit of VTK's Flying Edges: (1) every grid row's inside/outside states,
  bit-packed (one bit per voxel: 1/16 of an int16 volume), and its
  crossings; (2) per row, the number of vertices and triangles, visiting
  only cubes whose corners differ (found with word-wide bit operations);
  (3) after prefix sums, every slab writes its vertices and triangles
  straight into the exactly sized output.

Winding: triangles are counter-clockwise seen from outside, i.e. the signed
volume in index space is positive, for both ``inside="above"`` and
``inside="below"`` (the latter behaves exactly like negating the data).

numba compiles the kernels once for the four dtypes on first use (about
25 s; one INFO line says so) and caches them on disk (``cache=True``: next
to this file when writable, otherwise in numba's per-user cache directory,
or ``NUMBA_CACHE_DIR``); later processes load them in ~0.05 s, after
numba's own one-time start-up (~0.2 s, shared by every numba kernel).
"""
from __future__ import annotations

import math
import os
import sys
import threading
from functools import lru_cache

# numba's OpenMP layer (GNU libgomp) spins between parallel regions by
# default; on this 2-core shared machine that was measured to cost 8 ms per
# region, against 0.01 ms with passive waiting. This engine no longer uses
# numba's parallel regions (see ``_in_threads``), but mcube's other numba
# kernels do. Only a default: a user's setting wins, and it has no effect
# once libgomp is loaded.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from .._numba import njit, types  # noqa: E402  (first: it imports numba)
from llvmlite import ir  # noqa: E402
from numba.extending import intrinsic  # noqa: E402

from ..errors import InputFormatError, UsageError  # noqa: E402
from .mc_tables import CORNER_OFFSETS, EDGE_CORNERS, FACE_CORNERS, resolved_tables  # noqa: E402

__all__ = ["marching_cubes_fast", "kernel_dtype", "warm_up"]


def _empty():
    return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)


def marching_cubes_fast(
    data: np.ndarray,
    iso: float,
    *,
    inside: str = "above",
    flip: bool = False,
    affine: np.ndarray | None = None,
    offset=(0.0, 0.0, 0.0),
    window: tuple[slice, slice, slice] | None = None,
    pad: float | None = None,
):
    """Isosurface of a 3-D array, in index coordinates.

    Parameters
    ----------
    data : ndarray, shape (I, J, K)
        Any integer, float or bool dtype, C- or Fortran-ordered (other
        layouts are copied once in their own dtype). Values equal to
        ``iso`` count as outside; callers should move ``iso`` off the data
        values (ties make zero-length edges in every marching cubes).
    iso : float
        The isovalue.
    inside : {"above", "below"}
        Which side is the object: values ``> iso`` or values ``< iso``.
    flip : bool
        Wind every triangle the other way (clockwise seen from outside):
        for callers that map the vertices through a mirroring affine, so
        the world-space mesh comes out outward without another pass.
    affine : ndarray (4, 4), optional
        Map vertices ``x`` (index coordinates plus ``offset``) to
        ``affine[:3, :3] @ x + affine[:3, 3]`` as they are written, instead
        of returning index coordinates (saves a pass and an array).
    offset : sequence of 3 floats
        Added to the index coordinates first (e.g. a crop's origin).
    window : tuple of 3 slices (step 1), optional
        Extract from ``data[window]`` only, read in place (no copy).
    pad : scalar, optional
        Surround the (windowed) data by one layer of this value, as if it
        were ``np.pad(data[window], 1, constant_values=pad)``, without
        building that array; coordinates are then those of the padded grid.
        An outside value closes surfaces that reach the border. It must be
        representable in the data's dtype.

    Returns
    -------
    verts : ndarray, shape (N, 3), float64
        Vertex positions in fractional ``(i, j, k)`` index coordinates (plus
        ``offset``), or mapped through ``affine``.
    faces : ndarray, shape (M, 3), int64
        Triangles, counter-clockwise seen from outside (positive signed
        volume). Surfaces that reach the array border stay open there.

    Raises
    ------
    UsageError
        ``inside`` is not "above"/"below", or ``iso`` is not finite.
    InputFormatError
        ``data`` is not a 3-D numeric array, or has NaN/infinite values
        next to the surface.
    """
    if inside not in ("above", "below"):
        raise UsageError(f"inside must be 'above' or 'below', got {inside!r}")
    iso = float(iso)
    if not math.isfinite(iso):
        raise UsageError(f"the isovalue must be a finite number, got {iso}")
    data = np.asarray(data)
    if data.ndim != 3:
        raise InputFormatError(f"marching cubes needs a 3-D array, got shape {data.shape}")
    if data.dtype.kind not in "uifb":
        raise InputFormatError(f"cannot extract a surface from {data.dtype} data; convert it to numbers first")
    if data.dtype == np.bool_:
        data = data.view(np.uint8)
    starts, sizes = _window(window, data.shape)
    if pad is not None:
        pad = _pad_scalar(pad, data.dtype)
    if min(sizes) < (1 if pad is not None else 2):
        return _empty()
    perm = tuple(int(a) for a in np.argsort([-s for s in data.strides], kind="stable"))
    if data.dtype not in _DTYPE_CODES or not data.transpose(perm).flags.c_contiguous:
        # One copy of the window only, in the array's own memory order, into
        # the kernel type that holds every value exactly (see kernel_dtype).
        data = data[tuple(slice(a, a + n) for a, n in zip(starts, sizes))]
        if data.dtype not in _DTYPE_CODES:
            lo, hi = (data.min(), data.max()) if data.dtype.kind in "iu" else (None, None)
            if pad is not None and lo is not None:
                lo, hi = min(lo, pad), max(hi, pad)
            data = data.astype(kernel_dtype(data.dtype, lo, hi), order="K")
        starts = (0, 0, 0)
    below = inside == "below"
    thr = _native_threshold(data.dtype, iso, below)
    if thr is None:  # every value is on the same side of iso
        return _empty()
    pad_inside = pad is not None and (pad < iso if below else pad > iso)

    view, cols = _row_major_view(data)
    geo = _geometry(view, [starts[c] for c in cols], [sizes[c] for c in cols], pad)
    verts, faces, status = _run(view, thr, iso, below, cols, flip, _transform(affine, offset), geo, pad_inside)
    if status & 1:
        raise InputFormatError(
            "the volume has NaN or infinite values next to the surface; "
            "replace them (e.g. with the background value) before extracting"
        )
    if status & 2:  # pragma: no cover - would be a bug in the kernels
        raise RuntimeError("marching cubes: counting and filling passes disagree (internal error)")
    return verts, faces


def warm_up() -> float:
    """Compile (first use ever) or load from numba's cache the kernels now.

    Returns the seconds it took. One compilation serves every dtype.
    """
    import time

    t0 = time.perf_counter()
    a = np.zeros((3, 3, 3), dtype=np.uint8)
    a[1, 1, 1] = 1
    marching_cubes_fast(a, 0.5)
    return time.perf_counter() - t0


def _window(window, shape):
    """Starts and sizes of ``window`` (slices with step 1) in ``shape``."""
    if window is None:
        return (0, 0, 0), tuple(int(n) for n in shape)
    if len(window) != 3:
        raise UsageError("window must be three slices")
    starts, sizes = [], []
    for sl, n in zip(window, shape):
        a, b, step = sl.indices(int(n))
        if step != 1:
            raise UsageError("window slices must have step 1")
        starts.append(a)
        sizes.append(max(b - a, 0))
    return tuple(starts), tuple(sizes)


def _pad_scalar(pad, dtype: np.dtype) -> float:
    """``pad`` as a float that the data's dtype holds exactly."""
    value = float(pad)
    if not math.isfinite(value):
        raise UsageError(f"the pad value must be finite, got {pad}")
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        if not value.is_integer() or not info.min <= value <= info.max:
            raise UsageError(f"the pad value {pad} is not a {dtype} value")
    elif dtype.kind == "f":
        value = float(dtype.type(value))
    return value


def kernel_dtype(dtype, vmin=None, vmax=None) -> np.dtype:
    """The dtype the kernels read ``dtype`` data as, holding every value exactly.

    Parameters
    ----------
    dtype : dtype
        The data's dtype (any integer, float or bool type).
    vmin, vmax : scalar, optional
        The data's value range, for integer types wider than int16: values
        that fit are read as int16 (2 bytes a voxel), else as float32 while
        |value| <= 2**24 (exact), else float64.

    Returns
    -------
    numpy.dtype
        One of uint8, int16, float32, float64, native byte order. Casting
        to it changes no value and no comparison with an isovalue, so the
        surface is the same as from the original array.
    """
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    native = dtype.newbyteorder("=")
    if native in _DTYPE_CODES:
        return native
    if dtype.kind == "f":
        return np.dtype(np.float32 if dtype.itemsize < 4 else np.float64)
    if dtype.kind not in "iu":
        raise InputFormatError(f"cannot extract a surface from {dtype} data; convert it to numbers first")
    if dtype.itemsize == 1:  # int8
        return np.dtype(np.int16)
    if vmin is None or vmax is None:
        info = np.iinfo(dtype)
        vmin, vmax = info.min, info.max
    vmin, vmax = int(vmin), int(vmax)
    if -32768 <= vmin and vmax <= 32767:
        return np.dtype(np.int16)
    if -(1 << 24) <= vmin and vmax <= (1 << 24):
        return np.dtype(np.float32)
    return np.dtype(np.float64)


def _native_threshold(dtype: np.dtype, iso: float, below: bool):
    """A threshold with ``x > thr`` == ``x > iso`` (``<`` for below), as a float.

    It is exactly representable in the data's type and converted to it in
    the kernels, so the hot loop compares voxels in their own type:
    integers against ``floor(iso)`` (``ceil`` for below), float32 against
    the neighbouring float32. None when every value is on one side.
    """
    if dtype == np.float32:
        # The float32 just below iso (above, for "below") compares the same
        # on float32 values and keeps the comparisons in single precision.
        t = np.float32(iso)
        if below and float(t) < iso:
            t = np.nextafter(t, np.float32(np.inf))
        elif not below and float(t) > iso:
            t = np.nextafter(t, np.float32(-np.inf))
        return float(t)
    if dtype.kind == "f":
        return float(iso)
    info = np.iinfo(dtype)
    if below:
        t = math.ceil(iso)
        if t <= info.min or t > info.max:
            return None
    else:
        t = math.floor(iso)
        if t < info.min or t >= info.max:
            return None
    return float(t)


def _row_major_view(data: np.ndarray):
    """A C-contiguous view of ``data`` with its axes reordered.

    Returns ``(view, cols)``: view axis ``a`` is data axis ``cols[a]``.
    """
    perm = tuple(int(a) for a in np.argsort([-s for s in data.strides], kind="stable"))
    view = data.transpose(perm)
    if not view.flags.c_contiguous:
        perm = (0, 1, 2)
        view = np.ascontiguousarray(data)
    return view, perm


def _transform(affine, offset) -> np.ndarray:
    """The (4, 4) ``xf`` the fill kernel maps vertices with (see ``_fill``)."""
    xf = np.zeros((4, 4), np.float64)
    if affine is None:
        xf[:3, :3] = np.eye(3)
    else:
        a = np.asarray(affine, dtype=np.float64)
        if a.shape != (4, 4) or not np.isfinite(a).all():
            raise UsageError("affine must be a finite 4x4 matrix")
        xf[:3] = a[:3]
    off = np.asarray(offset, dtype=np.float64).reshape(3)
    xf[3, :3] = off
    return xf


_CACHE_CHECKED = False


def _interactive() -> bool:
    import sys

    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _log_if_cold() -> None:
    """One INFO line when the kernels are about to be compiled, not loaded.

    Reads the cache index of the last kernel (a few hundred bytes); an
    absent or stale index means numba compiles everything now (~15 s).
    Checked once per process.
    """
    global _CACHE_CHECKED
    if _CACHE_CHECKED:
        return
    _CACHE_CHECKED = True
    try:
        cold = not _fill._cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - numba internals moved: say nothing
        return
    if cold:
        import logging

        # On a terminal only: scripts and tests expect one line on stderr per error.
        level = logging.INFO if _interactive() else logging.DEBUG
        logging.getLogger("mcube").log(
            level, "compiling mcube's kernels once (a minute or more on a first run; cached afterwards)")


def _run(a, thr, iso, below, cols, flip, xf, geo, pad_inside):
    _log_if_cold()
    # Handing a pass to the other thread can wait for a time slice on a busy
    # machine: small crops (label loops) run on the calling thread alone.
    nthreads = 1 if geo[3] * geo[4] * geo[5] < _PARALLEL_MIN_VOXELS else _n_threads()
    return _passes(a, thr, iso, below, cols, nthreads, flip, xf, geo, pad_inside)


_POOL = None
_POOL_LOCK = threading.Lock()


def _n_threads() -> int:
    import numba

    return max(1, int(numba.config.NUMBA_NUM_THREADS))


_READY: set = set()
_FIRST_CALL_LOCK = threading.Lock()


def _in_threads(kernel, chunks, *args, at: int):
    """Run ``kernel`` once per chunk of slabs (inserted at argument ``at``).

    The kernels are ``nogil`` functions, so plain Python threads run them in
    parallel. numba's ``parallel=True`` did the same, but compiling its loop
    wrappers took a third of the first-use compilation, and its fallback
    threading layer aborts the process when two threads (dask) enter
    parallel code at once; a shared thread pool has neither problem.
    """
    # The first call of a kernel (per process and argument types) loads or
    # compiles it; numba's dispatcher is not safe against two threads doing
    # that at once (seen: a RuntimeError in a batch worker on a fresh
    # install), so that call runs alone, under a lock - on one slab only, so
    # the rest still runs in parallel (the three passes of a fresh process
    # ran on one core before: extraction 0.33 s of the pancreas command).
    key = (kernel, tuple(getattr(x, "dtype", type(x)) for x in args))
    if key not in _READY:
        with _FIRST_CALL_LOCK:
            if key not in _READY:
                kernel(*args[:at], chunks[0][:1], *args[at:])
                _READY.add(key)
                chunks = ([chunks[0][1:]] if chunks[0].size > 1 else []) + list(chunks[1:])
    if not chunks:
        return
    if len(chunks) == 1:
        kernel(*args[:at], chunks[0], *args[at:])
        return
    global _POOL
    with _POOL_LOCK:
        # A forked child inherits the pool object but not its threads: make
        # a new one there (tasks would otherwise wait forever).
        if _POOL is None or _POOL[0] != os.getpid():
            from concurrent.futures import ThreadPoolExecutor

            _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=_n_threads(), thread_name_prefix="mcube-mc"))
        pool = _POOL[1]
    futures = [pool.submit(kernel, *args[:at], c, *args[at:]) for c in chunks[1:]]
    kernel(*args[:at], chunks[0], *args[at:])  # the calling thread takes a share too
    for f in futures:
        f.result()


def stop_threads() -> None:
    """Stop the extraction's thread pool (its threads idle between calls; the next call starts a new one).

    For a process about to end: the pool's idle threads would otherwise keep
    it alive until the interpreter's own shutdown.
    """
    global _POOL
    with _POOL_LOCK:
        pool, _POOL = _POOL, None
    if pool is not None and pool[0] == os.getpid():
        pool[1].shutdown(wait=True)


def _geometry(a, lo, size, pad):
    """The ``geo`` tuple of the kernels (see ``_at``): window ``lo``/``size`` of
    the view ``a`` (view axes), and one pad layer unless ``pad`` is None."""
    b = 0 if pad is None else 1
    return (int(lo[0]), int(lo[1]), int(lo[2]), int(size[0]), int(size[1]), int(size[2]), b,
            int(a.shape[1]), int(a.shape[2]), 0.0 if pad is None else float(pad))  # fmt: skip


def _passes(a, thr, iso, below, cols, nthreads, flip, xf, geo, pad_inside):
    b = geo[6]
    n0, n1, n2 = geo[3] + 2 * b, geo[4] + 2 * b, geo[5] + 2 * b
    # Deal the slabs round-robin so a surface crowded into one part of the
    # volume still keeps every thread busy.
    chunks = [np.arange(t, n0, nthreads, dtype=np.int64) for t in range(min(nthreads, n0))]
    rows = (n0, n1)
    n_words = (n2 + 63) // 64
    bits = np.empty((n0, n1, n_words), np.uint64)
    n_r = np.empty(rows, np.int32)
    a8 = a.view(np.uint8)
    code = _DTYPE_CODES[a.dtype]
    pad_word = _ALL if pad_inside else _U0
    _in_threads(_scan, chunks, a8, code, geo, thr, below, pad_word, bits, n_r, at=6)
    first = bits[..., 0] & np.uint64(1)
    if not n_r.any() and (first == first[0, 0]).all():
        return (*_empty(), 0)

    t = _frame_tables(cols)
    n_q = np.empty(rows, np.int32)
    n_p = np.empty(rows, np.int32)
    n_t = np.empty(rows, np.int32)
    n_c = np.empty(rows, np.int32)
    sgn = -1.0 if below else 1.0
    _in_threads(_count, chunks, a8, code, geo, iso, sgn, bits, n_r, n_q, n_p, n_t, n_c, t, at=5)

    n_edge_v = n_r.astype(np.int64) + n_q + n_p
    voff = np.cumsum(n_edge_v, dtype=np.int64).reshape(rows) - n_edge_v
    n_edge_total = int(voff.flat[-1] + n_edge_v.flat[-1])
    coff = np.cumsum(n_c, dtype=np.int64).reshape(rows) - n_c + n_edge_total
    toff = np.cumsum(n_t, dtype=np.int64).reshape(rows) - n_t
    n_verts = n_edge_total + int(n_c.sum(dtype=np.int64))
    n_faces = int(toff.flat[-1] + n_t.flat[-1])
    verts = np.empty((n_verts, 3), np.float64)
    faces = np.empty((n_faces, 3), np.int64)
    status = np.zeros(n0, np.uint8)
    inv = np.argsort(np.array(cols, np.int64)).astype(np.int64)
    _in_threads(_fill, chunks, a8, code, geo, iso, sgn, bits, n_r, n_q, n_t, voff, coff, toff, inv, xf, verts,
                faces, status, t, bool(flip), at=5)  # fmt: skip
    return verts, faces, int(np.bitwise_or.reduce(status))


# --------------------------------------------------------------------------
# Kernels. The view ``a`` is C-contiguous, shape (n0, n1, n2); a "row" is
# a[p, q, :]. The kernels see it as raw bytes (``a8``) plus a dtype code and
# reinterpret rows, so they compile once for every dtype.
#
# The kernels number a cube's corners in the view's frame, the way Lewiner
# would with x = r, y = q, z = p: the cube at (p, q, r) has corners
# 0:(p,q,r) 1:(p,q,r+1) 2:(p,q+1,r+1) 3:(p,q+1,r) 4:(p+1,q,r) 5:(p+1,q,r+1)
# 6:(p+1,q+1,r+1) 7:(p+1,q+1,r), and edges as in mc_tables.EDGE_CORNERS.
# _frame_tables maps this onto Lewiner's frame on the data axes.
#
# ``bits[p, q, w]`` bit b is the inside-state of point r = 64 w + b of row
# (p, q). Vertices are numbered row by row (rows in C order); within the
# row (p, q) come its crossing edges along r, then those toward (p, q+1),
# then those toward (p+1, q), each by increasing r. Vertices inside cubes
# follow all edge vertices, again row by row.
#
# The per-row and per-voxel helpers are ``inline="always"``: numba compiles
# each jitted function into its own library and calls across them are real
# calls (array arguments passed as structs), which LLVM cannot inline. On the
# 512x512x300 CT-like volume, one thread: count 0.051 -> 0.028 s, fill 0.088
# -> 0.057 s, scan 0.042 -> 0.036 s, for 8 s more of first-ever compilation
# (15 -> 23 s). The slab functions and the Lewiner tests stay separate:
# inlining them too gained nothing more and took 63 s to compile.
# --------------------------------------------------------------------------

#: Below this many voxels (~100^3) the passes run single-threaded (see ``_run``).
_PARALLEL_MIN_VOXELS = 1 << 20
#: Input dtypes read natively, by their code in the kernels. Four on
#: purpose: every branch is compiled into every kernel, and the ten dtypes of
#: the first version took 33 s to compile and longer to load from the cache.
#: Other dtypes are cast (exactly) to one of these, see :func:`kernel_dtype`.
_DTYPE_CODES = {np.dtype(t): i for i, t in enumerate((np.uint8, np.int16, np.float32, np.float64))}
#: Lewiner's tolerance for tied tests (numpy.spacing(1.0), as scikit-image).
_EPS = float(np.spacing(1.0))
#: Edge vertices are kept this fraction of an edge away from grid points
#: (and inner vertices inside the cube), so no two vertices coincide and
#: no triangle has zero area even when a value is within rounding of iso.
_T_MIN = 1e-6
#: How far a chord-split vertex (see mc_tables.split_face_chords) moves from
#: the chord's midpoint toward a point inside the cube (halfway between the
#: cube centre and the mean of the two opposite triangle corners): enough
#: that the sheets of the two cubes on either side of the face stay apart
#: (by >= 0.025 voxel each), little enough not to move volumes. Measured
#: against scikit-image on 0/1 random-noise masks, where tied tunnel cubes
#: are common: +0.2 % volume at 0.1, +0.5 % at 0.25, +1 % at 0.5; smooth
#: shapes and masks of them have no such cubes (no change).
_SPLIT_PULL = 0.1
#: What Lewiner's test_internal returns for its unresolved sub-cases 5 and
#: 10: his C++ returns ``s < 0``; scikit-image's Cython port falls off the
#: end of the function, which returns 0 (False). We follow scikit-image so
#: the two agree cube for cube.
_FALLTHROUGH_TRUE = False
_FC = FACE_CORNERS.astype(np.int64)
_EC = EDGE_CORNERS.astype(np.int64)
#: Interior test along a reference edge: corners (a, b) of the edge whose
#: iso point fixes the plane, and the (B, C, D) corner pairs interpolated
#: in that plane (Lewiner's test_internal, edges 0-11).
_IE = np.array(
    [
        [0, 1, 3, 2, 7, 6, 4, 5], [1, 2, 0, 3, 4, 7, 5, 6], [2, 3, 1, 0, 5, 4, 6, 7], [3, 0, 2, 1, 6, 5, 7, 4],
        [4, 5, 7, 6, 3, 2, 0, 1], [5, 6, 4, 7, 0, 3, 1, 2], [6, 7, 5, 4, 1, 0, 2, 3], [7, 4, 6, 5, 2, 1, 3, 0],
        [0, 4, 3, 7, 2, 6, 1, 5], [1, 5, 0, 4, 3, 7, 2, 6], [2, 6, 1, 5, 0, 4, 3, 7], [3, 7, 2, 6, 1, 5, 0, 4],
    ],
    dtype=np.int64,
)  # fmt: skip
#: Offsets (p, q, r) in the view of the kernels' corners 0-7 (see above).
_CORNER_PQR = np.array(
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]], dtype=np.float64
)
_CORNER_ROW = _CORNER_PQR.astype(np.int64)


def _tables():
    """The resolved MC33 tables, plus per cube index whether it needs the
    corner values to pick its tiling, and per tiling its number of
    vertices inside the cube."""
    t = resolved_tables()
    needs = ((t.n_faces > 0) | (t.kind[t.entry_base] != 0)).astype(np.uint8)
    extra = (t.tile_center + t.tile_n_split).astype(np.int32)
    return (needs, t.n_faces, t.faces.astype(np.int64), t.entry_base, t.kind, t.edge, t.s, t.tile_a, t.tile_b,
            t.tile_off, t.tile_n, extra, t.tile_center, t.tile_split_off, t.tile_n_split, t.tris, t.splits)  # fmt: skip


_TABLES = _tables()
#: Most vertex labels a tiling uses (12 edges, the centre, chord splits).
_MAX_LABELS = 13 + int(_TABLES[14].max())


@lru_cache(maxsize=6)
def _frame_tables(cols: tuple[int, int, int]):
    """The tables for a view whose axis ``a`` is data axis ``cols[a]``.

    Lewiner's tests are not symmetric under axis permutations (his interior
    test of case 4, for one, looks along z only), so, like scikit-image, we
    always put his cube frame on the *data* axes: x = axis 2, y = axis 1,
    z = axis 0, whatever the memory order. The kernels number corners and
    edges in the view's own frame (``_CORNER_PQR``); this maps between the
    two: ``idxmap`` turns a view-frame case index into Lewiner's, ``cmap[n]``
    is the view-frame corner of Lewiner corner n, and the tilings' edge
    labels are renumbered into the view frame.
    """
    t = list(_TABLES)
    lew = CORNER_OFFSETS  # (x, y, z) of Lewiner's corners
    view_corner = {tuple(int(v) for v in c): m for m, c in enumerate(_CORNER_ROW)}
    cmap = np.empty(8, np.int64)
    for n in range(8):
        data_off = (lew[n, 2], lew[n, 1], lew[n, 0])  # data axes (0, 1, 2) = (z, y, x)
        cmap[n] = view_corner[tuple(int(data_off[c]) for c in cols)]
    emap = np.arange(_MAX_LABELS, dtype=np.int64)  # labels 12 and up stay
    for e, (a, b) in enumerate(EDGE_CORNERS):
        pair = {int(cmap[a]), int(cmap[b])}
        emap[e] = next(k for k, (x, y) in enumerate(EDGE_CORNERS) if {int(x), int(y)} == pair)
    idxmap = np.zeros(256, np.int64)
    for native in range(256):
        idxmap[native] = sum(1 << n for n in range(8) if native >> int(cmap[n]) & 1)
    t[15] = emap[t[15]].astype(np.int8)  # tris
    t[16] = emap[t[16]].astype(np.int8)  # splits
    return (*t, idxmap, cmap)


_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U63 = np.uint64(63)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
#: Multiplying 8 little-endian 0/1 bytes by this puts them, as bits, in the top byte.
_GATHER = np.uint64(0x0102040810204080)
_LITTLE = sys.byteorder == "little"


@intrinsic
def _popcount(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.ctpop(args[0])

    return types.uint64(types.uint64), codegen


@intrinsic
def _ctz(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))

    return types.uint64(types.uint64), codegen


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _valid(w, n_bits):
    """Mask of the bits of word ``w`` that stand for positions < ``n_bits``."""
    lo = w * 64
    if n_bits >= lo + 64:
        return _ALL
    if n_bits <= lo:
        return _U0
    return (_U1 << np.uint64(n_bits - lo)) - _U1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _next(words, w):
    """Word ``w`` of the row shifted by one point: bit b is the state at 64 w + b + 1."""
    x = words[w] >> _U1
    if w + 1 < words.shape[0]:
        x |= words[w + 1] << _U63
    return x


@njit(cache=True, nogil=True, error_model="numpy")
def _bit(words, r):
    return np.int64((words[r >> 6] >> np.uint64(r & 63)) & _U1)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _pack_row(row, thr, below, out, tmp):
    """Inside-states of one row, 64 to a word (``tmp``: 64-byte scratch).

    The comparisons go to bytes first, a loop LLVM vectorises; each 8 bytes
    of 0/1 then become 8 bits with one multiplication (little-endian).
    """
    n2 = row.shape[0]
    tmp64 = tmp.view(np.uint64)
    for w in range(out.shape[0]):
        base = w * 64
        m = min(64, n2 - base)
        word = _U0
        if m == 64 and _LITTLE:
            if below:
                for k in range(64):
                    tmp[k] = row[base + k] < thr
            else:
                for k in range(64):
                    tmp[k] = row[base + k] > thr
            for j in range(8):
                word |= ((tmp64[j] * _GATHER) >> np.uint64(56)) << np.uint64(8 * j)
        elif below:
            for k in range(m):
                word |= np.uint64(row[base + k] < thr) << np.uint64(k)
        else:
            for k in range(m):
                word |= np.uint64(row[base + k] > thr) << np.uint64(k)
        out[w] = word


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _pack_slab(slab, o1, w1, o2, w2, thr, below, out, tmp):
    # Row by row as 1-D slices of the C-contiguous slab: numba types those
    # contiguous (a 2-D window would be 'A' layout, and the comparison loop
    # in _pack_row would not vectorise: measured 3x slower).
    for q in range(w1):
        _pack_row(slab[o1 + q][o2:o2 + w2], thr, below, out[q], tmp)


@njit(cache=True, nogil=True, error_model="numpy")
def _shift_in_pad(row, n_bits, pad_word):
    """Shift a packed row up by one point and put the pad state at both ends."""
    for w in range(row.shape[0] - 1, -1, -1):
        x = row[w] << _U1
        if w > 0:
            x |= row[w - 1] >> _U63
        row[w] = x
    row[0] |= pad_word & _U1
    last = n_bits - 1
    row[last >> 6] |= (pad_word & _U1) << np.uint64(last & 63)


@njit(cache=True, nogil=True, error_model="numpy")
def _scan_slab(a8, code, geo, thr, below, pad_word, p, bits, n_r):
    """One slab ``p`` of :func:`_scan`."""
    n0, n1, n_words = bits.shape
    o0, o1, o2, w0, w1, w2, b = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5], geo[6]
    n2 = w2 + 2 * b
    tmp = np.empty(64, np.uint8)
    if p < b or p >= b + w0:  # a pad slab
        for q in range(n1):
            for w in range(n_words):
                bits[p, q, w] = pad_word & _valid(w, n2)
            n_r[p, q] = 0
        return
    slab = a8[o0 + p - b]
    out = bits[p, b:b + w1]
    # One typed view per slab and dtype branch: views cost ~100 ns each.
    if code == 0:
        _pack_slab(slab, o1, w1, o2, w2, np.uint8(thr), below, out, tmp)
    elif code == 1:
        _pack_slab(slab.view(np.int16), o1, w1, o2, w2, np.int16(thr), below, out, tmp)
    elif code == 2:
        _pack_slab(slab.view(np.float32), o1, w1, o2, w2, np.float32(thr), below, out, tmp)
    else:
        _pack_slab(slab.view(np.float64), o1, w1, o2, w2, thr, below, out, tmp)
    if b:
        for w in range(n_words):
            bits[p, 0, w] = pad_word & _valid(w, n2)
            bits[p, n1 - 1, w] = pad_word & _valid(w, n2)
        for q in range(1, n1 - 1):
            _shift_in_pad(bits[p, q], n2, pad_word)
    for q in range(n1):
        out = bits[p, q]
        cnt = _U0
        for w in range(n_words):
            cnt += _popcount((out[w] ^ _next(out, w)) & _valid(w, n2 - 1))
        n_r[p, q] = cnt


@njit(cache=True, nogil=True, error_model="numpy")
def _scan(a8, code, geo, thr, below, pad_word, order, bits, n_r):
    """Pass 1: bit-packed states of every row and its number of crossings along r.

    ``thr`` is the native threshold (see ``_native_threshold``) as a float;
    ``geo`` the window and pad (see ``_at``); ``pad_word`` all ones when the
    pad value is inside, else zero.
    """
    for ii in range(order.shape[0]):
        _scan_slab(a8, code, geo, thr, below, pad_word, order[ii], bits, n_r)


@intrinsic
def _load_as(typingctx, arr, offset, ty):
    """``arr``'s bytes at ``offset`` read as one ``ty`` (a raw, unchecked load).

    numba's ``ndarray.view`` costs ~100 ns a call, far too much per vertex.
    """
    target = ty.instance_type
    sig = target(arr, offset, ty)

    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        ptr = builder.bitcast(ptr, context.get_value_type(target).as_pointer())
        return builder.load(ptr)

    return sig, codegen


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _read(a8, code, e):
    """Element ``e`` (flat C index) of the volume behind ``a8``, as float64."""
    if code == 0:
        return np.float64(_load_as(a8, e, np.uint8))
    if code == 1:
        return np.float64(_load_as(a8, 2 * e, np.int16))
    if code == 2:
        return np.float64(_load_as(a8, 4 * e, np.float32))
    return _load_as(a8, 8 * e, np.float64)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _at(a8, code, geo, p, q, r):
    """The value at point (p, q, r) of the (virtually padded) grid, as float64.

    ``geo = (o0, o1, o2, w0, w1, w2, b, N1, N2, pad)``: the grid is the
    window ``[o0:o0+w0, o1:o1+w1, o2:o2+w2]`` of the (N0, N1, N2) array
    behind ``a8``, surrounded by ``b`` (0 or 1) layers of the value ``pad``.
    """
    b = geo[6]
    i = p - b
    j = q - b
    k = r - b
    if i < 0 or j < 0 or k < 0 or i >= geo[3] or j >= geo[4] or k >= geo[5]:
        return geo[9]
    return _read(a8, code, ((geo[0] + i) * geo[7] + geo[1] + j) * geo[8] + geo[2] + k)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _val1(a8, code, geo, p, q, r, iso, sgn):
    """``sgn * (value - iso)`` at point r of row (p, q) (positive = inside)."""
    return sgn * (_at(a8, code, geo, p, q, r) - iso)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _val2(a8, code, geo, p, q, r, iso, sgn):
    """``sgn * (value - iso)`` at points r and r + 1 of row (p, q)."""
    return sgn * (_at(a8, code, geo, p, q, r) - iso), sgn * (_at(a8, code, geo, p, q, r + 1) - iso)


@njit(cache=True, nogil=True, error_model="numpy")
def _cube_values(a8, code, geo, p, q, r, iso, sgn, vv):
    """Corner values of the cube (p, q, r) in Lewiner's order."""
    vv[0], vv[1] = _val2(a8, code, geo, p, q, r, iso, sgn)
    vv[3], vv[2] = _val2(a8, code, geo, p, q + 1, r, iso, sgn)
    vv[4], vv[5] = _val2(a8, code, geo, p + 1, q, r, iso, sgn)
    vv[7], vv[6] = _val2(a8, code, geo, p + 1, q + 1, r, iso, sgn)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _row_idle(p, q, n0, n1, bits, n_r):
    """True when row (p, q) has no work: it and the rows after it are constant and equal."""
    if n_r[p, q] != 0:
        return False
    a = bits[p, q, 0] & _U1
    if q + 1 < n1 and (n_r[p, q + 1] != 0 or (bits[p, q + 1, 0] & _U1) != a):
        return False
    if p + 1 < n0:
        if n_r[p + 1, q] != 0 or (bits[p + 1, q, 0] & _U1) != a:
            return False
        if q + 1 < n1 and (n_r[p + 1, q + 1] != 0 or (bits[p + 1, q + 1, 0] & _U1) != a):
            return False
    return True


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cut_cubes(s0, s1, s2, s3, w, n2):
    """Bits of the cubes in word w whose 8 corners are not all on one side.

    ``s0..s3`` are the rows (p,q), (p,q+1), (p+1,q), (p+1,q+1). A cube is
    uncut when the four rows agree at both its points and row 0 does not
    change between them.
    """
    a = s0[w]
    an = _next(s0, w)
    x = (a ^ s1[w]) | (a ^ s2[w]) | (a ^ s3[w])
    xn = (an ^ _next(s1, w)) | (an ^ _next(s2, w)) | (an ^ _next(s3, w))
    return (x | xn | (a ^ an)) & _valid(w, n2 - 1)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cube_index(s0, s1, s2, s3, r):
    """Lewiner's case index of the cube at r (bit n = corner n inside)."""
    return (
        _bit(s0, r) | (_bit(s0, r + 1) << 1) | (_bit(s1, r + 1) << 2) | (_bit(s1, r) << 3)
        | (_bit(s2, r) << 4) | (_bit(s2, r + 1) << 5) | (_bit(s3, r + 1) << 6) | (_bit(s3, r) << 7)
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def _test_face(vv, face):
    """Lewiner's face test: sign of the bilinear saddle, relative to ``face``'s sign.

    Both cubes sharing a face evaluate the same products of the same four
    values, so they always agree (a tied saddle counts as joining the
    inside corners, from either side).
    """
    f = abs(face) - 1
    A = vv[_FC[f, 0]]
    B = vv[_FC[f, 1]]
    C = vv[_FC[f, 2]]
    D = vv[_FC[f, 3]]
    acbd = A * C - B * D
    if acbd > -_EPS and acbd < _EPS:
        return face >= 0
    # Lewiner multiplies by A itself; a value tied with iso (A == 0) would
    # then pass every face test, whichever side asks, and crack the mesh.
    # Its sign (A is "outside" when not > 0) gives the same answer for all
    # other values and stays consistent for ties.
    return face * (1.0 if A > 0 else -1.0) * acbd >= 0


@njit(cache=True, nogil=True, error_model="numpy")
def _test_interior(vv, kind, edge, s):
    """Lewiner's interior test (does the cube interior join two surface pieces)."""
    if kind == 1:
        v0, v1, v2, v3, v4, v5, v6, v7 = vv[0], vv[1], vv[2], vv[3], vv[4], vv[5], vv[6], vv[7]
        aa = (v4 - v0) * (v6 - v2) - (v7 - v3) * (v5 - v1)
        bb = v2 * (v4 - v0) + v0 * (v6 - v2) - v1 * (v7 - v3) - v3 * (v5 - v1)
        t = -bb / (2 * aa + _EPS)
        if t < 0 or t > 1:
            return s > 0
        at = v0 + (v4 - v0) * t
        bt = v3 + (v7 - v3) * t
        ct = v2 + (v6 - v2) * t
        dt = v1 + (v5 - v1) * t
    else:
        i0 = _IE[edge, 0]
        t = vv[i0] / (vv[i0] - vv[_IE[edge, 1]] + _EPS)
        at = 0.0
        bt = vv[_IE[edge, 2]] + (vv[_IE[edge, 3]] - vv[_IE[edge, 2]]) * t
        ct = vv[_IE[edge, 4]] + (vv[_IE[edge, 5]] - vv[_IE[edge, 4]]) * t
        dt = vv[_IE[edge, 6]] + (vv[_IE[edge, 7]] - vv[_IE[edge, 6]]) * t
    test = (at >= 0) + 2 * (bt >= 0) + 4 * (ct >= 0) + 8 * (dt >= 0)
    if test == 5:
        if at * ct - bt * dt < _EPS:
            return s > 0
        return _FALLTHROUGH_TRUE and s < 0
    if test == 10:
        if at * ct - bt * dt >= _EPS:
            return s > 0
        return _FALLTHROUGH_TRUE and s < 0
    if test == 7 or test == 11 or test == 13 or test == 14 or test == 15:
        return s < 0
    return s > 0


@njit(cache=True, nogil=True, error_model="numpy")
def _resolve(idx, vv, n_faces, faces, entry_base, kind, edge, s, tile_a, tile_b):
    """The tiling of cube index ``idx`` with corner values ``vv``."""
    key = 0
    for i in range(n_faces[idx]):
        if _test_face(vv, faces[idx, i]):
            key |= 1 << i
    e = entry_base[idx] + key
    if kind[e] == 0 or _test_interior(vv, kind[e], edge[e], s[e]):
        return tile_a[e]
    return tile_b[e]


@njit(cache=True, nogil=True, error_model="numpy")
def _inner_vertices(idx, vv, center, split_off, n_split, splits, pos):
    """Cube-local positions of a tiling's inner vertices (labels 12 and up) into ``pos``.

    Returns True when a value is not finite. Edge vertices (labels 0-11)
    are placed in ``pos`` too when chord splits need them.
    """
    if center:
        # Lewiner's centre vertex: corners weighted by closeness to iso.
        w_sum = 0.0
        fp = 0.0
        fq = 0.0
        fr = 0.0
        for j in range(8):
            w = 1.0 / (_EPS + abs(vv[j]))
            w_sum += w
            fp += w * _CORNER_PQR[j, 0]
            fq += w * _CORNER_PQR[j, 1]
            fr += w * _CORNER_PQR[j, 2]
        pos[12, 0] = min(max(fp / w_sum, _T_MIN), 1.0 - _T_MIN)
        pos[12, 1] = min(max(fq / w_sum, _T_MIN), 1.0 - _T_MIN)
        pos[12, 2] = min(max(fr / w_sum, _T_MIN), 1.0 - _T_MIN)
    if n_split:
        for e in range(12):
            i = _EC[e, 0]
            j = _EC[e, 1]
            if ((idx >> i) & 1) != ((idx >> j) & 1):
                t = _edge_t(vv[i], vv[j])
                for d in range(3):
                    pos[e, d] = _CORNER_PQR[i, d] + t * (_CORNER_PQR[j, d] - _CORNER_PQR[i, d])
        for k in range(n_split):
            m = 13 + k
            a = splits[split_off + k, 0]
            b = splits[split_off + k, 1]
            x = splits[split_off + k, 2]
            y = splits[split_off + k, 3]
            for d in range(3):
                mid = 0.5 * (pos[a, d] + pos[b, d])
                target = 0.25 * (pos[x, d] + pos[y, d]) + 0.25
                pos[m, d] = mid + _SPLIT_PULL * (target - mid)
    bad = False
    for m in range(12 if center else 13, 13 + n_split):
        for d in range(3):
            bad |= not np.isfinite(pos[m, d])
    return bad


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _edge_t(v0, v1):
    """Where iso cuts an edge with (iso-shifted) end values v0, v1; NaN if not finite."""
    t = v0 / (v0 - v1)
    if not (t >= 0.0 and t <= 1.0):
        return np.nan
    return min(max(t, _T_MIN), 1.0 - _T_MIN)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _count_crossings(s0, s1, n2):
    cnt = _U0
    for w in range(s0.shape[0]):
        cnt += _popcount((s0[w] ^ s1[w]) & _valid(w, n2))
    return np.int64(cnt)


@njit(cache=True, nogil=True, error_model="numpy")
def _count_slab(a8, code, geo, iso, sgn, p, bits, n_r, n_q, n_p, n_t, n_c, tables):
    """One slab ``p`` of :func:`_count`."""
    n0, n1, n_words = bits.shape
    n2 = geo[5] + 2 * geo[6]  # points per row of the padded grid
    (needs, n_faces, faces, entry_base, kind, edge, s, tile_a, tile_b, tile_off, tile_n, tile_extra,
     tile_center, tile_split_off, tile_n_split, tris, splits, idxmap, cmap) = tables  # fmt: skip
    vv = np.empty(8)
    vl = np.empty(8)
    for q in range(n1):
        n_q[p, q] = 0
        n_p[p, q] = 0
        n_t[p, q] = 0
        n_c[p, q] = 0
        if _row_idle(p, q, n0, n1, bits, n_r):
            continue
        s0 = bits[p, q]
        if q + 1 < n1:
            n_q[p, q] = _count_crossings(s0, bits[p, q + 1], n2)
        if p + 1 < n0:
            n_p[p, q] = _count_crossings(s0, bits[p + 1, q], n2)
        if p + 1 == n0 or q + 1 == n1:
            continue
        s1 = bits[p, q + 1]
        s2 = bits[p + 1, q]
        s3 = bits[p + 1, q + 1]
        nt = 0
        nc = 0
        for w in range(n_words):
            cut = _cut_cubes(s0, s1, s2, s3, w, n2)
            while cut:
                r = w * 64 + np.int64(_ctz(cut))
                cut &= cut - _U1
                lidx = idxmap[_cube_index(s0, s1, s2, s3, r)]
                if needs[lidx]:
                    _cube_values(a8, code, geo, p, q, r, iso, sgn, vv)
                    for n in range(8):
                        vl[n] = vv[cmap[n]]
                    tile = _resolve(lidx, vl, n_faces, faces, entry_base, kind, edge, s, tile_a, tile_b)
                else:
                    tile = tile_a[entry_base[lidx]]
                nt += tile_n[tile]
                nc += tile_extra[tile]
        n_t[p, q] = nt
        n_c[p, q] = nc


@njit(cache=True, nogil=True, error_model="numpy")
def _count(a8, code, geo, iso, sgn, order, bits, n_r, n_q, n_p, n_t, n_c, tables):
    """Pass 2: per row, crossings toward (p, q+1) and (p+1, q), and the
    triangles and inner vertices of the cube row (p, q)."""
    for ii in range(order.shape[0]):
        _count_slab(a8, code, geo, iso, sgn, order[ii], bits, n_r, n_q, n_p, n_t, n_c, tables)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _put(verts, k, inv, xf, u):
    """Vertex ``k`` at view coordinates ``u``, mapped through ``xf`` (see ``_fill``).

    Data index ``x[d] = u[inv[d]] + xf[3, d]``, then ``xf[:3, :3] @ x +
    xf[:3, 3]``, summed in data-axis order like ``x @ A.T + t`` in NumPy.
    """
    x0 = u[inv[0]] + xf[3, 0]
    x1 = u[inv[1]] + xf[3, 1]
    x2 = u[inv[2]] + xf[3, 2]
    for c in range(3):
        verts[k, c] = xf[c, 0] * x0 + xf[c, 1] * x1 + xf[c, 2] * x2 + xf[c, 3]


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _edge_vertices(a8, code, geo, p, q, dp, dq, s0, s1, n_bits, iso, sgn, inv, xf, u, verts, k):
    """Write the vertices on the crossing edges from row (p, q) to row (p+dp, q+dq)
    (along r when dp = dq = 0, then ``s1`` is ``s0``), from vertex ``k`` on.

    Returns the next free vertex number and whether a value was not finite.
    """
    along = dp == 0 and dq == 0
    bad = False
    for w in range(s0.shape[0]):
        d = (s0[w] ^ (_next(s0, w) if along else s1[w])) & _valid(w, n_bits)
        while d:
            r = w * 64 + np.int64(_ctz(d))
            d &= d - _U1
            if along:
                v0, v1 = _val2(a8, code, geo, p, q, r, iso, sgn)
            else:
                v0 = _val1(a8, code, geo, p, q, r, iso, sgn)
                v1 = _val1(a8, code, geo, p + dp, q + dq, r, iso, sgn)
            t = _edge_t(v0, v1)
            bad |= np.isnan(t)
            u[0] = p + dp * t
            u[1] = q + dq * t
            u[2] = r + (t if along else 0.0)
            _put(verts, k, inv, xf, u)
            k += 1
    return k, bad


@njit(cache=True, nogil=True, error_model="numpy")
def _fill_slab(a8, code, geo, iso, sgn, p, bits, n_r, n_q, n_t, voff, coff, toff, inv, xf, verts, faces_out,
          status, tables, flip):  # fmt: skip
    """One slab ``p`` of :func:`_fill`."""
    n0, n1, n_words = bits.shape
    n2 = geo[5] + 2 * geo[6]  # points per row of the padded grid
    (needs, n_faces, faces, entry_base, kind, edge, s, tile_a, tile_b, tile_off, tile_n, tile_extra,
     tile_center, tile_split_off, tile_n_split, tris, splits, idxmap, cmap) = tables  # fmt: skip
    # The tables are wound outward in Lewiner's (x, y, z) frame, which is
    # the data's (axis 2, axis 1, axis 0): a mirror, so write them reversed
    # (unless the caller's affine mirrors once more: ``flip``, written as
    # the reversed triangle (t1, t2, t0) = reverse of (t0, t2, t1)).
    j0 = 2 if flip else 0
    j1 = 0 if flip else 2
    j2 = 1
    vv = np.empty(8)
    vl = np.empty(8)
    ids = np.empty(_MAX_LABELS, np.int64)
    pos = np.empty((_MAX_LABELS, 3))
    u = np.empty(3)
    st = 0
    for q in range(n1):
        if _row_idle(p, q, n0, n1, bits, n_r):
            continue
        s0 = bits[p, q]
        k = voff[p, q]
        k, bad = _edge_vertices(a8, code, geo, p, q, 0, 0, s0, s0, n2 - 1, iso, sgn, inv, xf, u, verts, k)
        st |= bad
        if q + 1 < n1:
            k, bad = _edge_vertices(a8, code, geo, p, q, 0, 1, s0, bits[p, q + 1], n2, iso, sgn, inv, xf, u,
                                    verts, k)
            st |= bad
        if p + 1 < n0:
            k, bad = _edge_vertices(a8, code, geo, p, q, 1, 0, s0, bits[p + 1, q], n2, iso, sgn, inv, xf, u,
                                    verts, k)
            st |= bad
        if p + 1 == n0 or q + 1 == n1 or n_t[p, q] == 0:
            continue
        s1 = bits[p, q + 1]
        s2 = bits[p + 1, q]
        s3 = bits[p + 1, q + 1]
        # Vertex numbers of the current cube's edges: each edge row's
        # first vertex plus the crossings met so far on that row. Cubes
        # with 8 equal corners are skipped: none of their edges is cut.
        base_r0 = voff[p, q]
        base_r1 = voff[p, q + 1]
        base_r2 = voff[p + 1, q]
        base_r3 = voff[p + 1, q + 1]
        base_q0 = base_r0 + n_r[p, q]
        base_q1 = base_r2 + n_r[p + 1, q]
        base_p0 = base_q0 + n_q[p, q]
        base_p1 = base_r1 + n_r[p, q + 1] + n_q[p, q + 1]
        cr0 = cr1 = cr2 = cr3 = cq0 = cq1 = cp0 = cp1 = 0
        cc = coff[p, q]
        tk = toff[p, q]
        for w in range(n_words):
            cut = _cut_cubes(s0, s1, s2, s3, w, n2)
            while cut:
                r = w * 64 + np.int64(_ctz(cut))
                cut &= cut - _U1
                idx = _cube_index(s0, s1, s2, s3, r)
                b0 = idx & 1
                b1 = (idx >> 1) & 1
                b2 = (idx >> 2) & 1
                b3 = (idx >> 3) & 1
                b4 = (idx >> 4) & 1
                b5 = (idx >> 5) & 1
                b6 = (idx >> 6) & 1
                b7 = (idx >> 7) & 1
                lidx = idxmap[idx]
                loaded = False
                if needs[lidx]:
                    _cube_values(a8, code, geo, p, q, r, iso, sgn, vv)
                    loaded = True
                    for n in range(8):
                        vl[n] = vv[cmap[n]]
                    tile = _resolve(lidx, vl, n_faces, faces, entry_base, kind, edge, s, tile_a, tile_b)
                else:
                    tile = tile_a[entry_base[lidx]]
                ids[0] = base_r0 + cr0
                ids[1] = base_q0 + cq0 + (b0 ^ b3)
                ids[2] = base_r1 + cr1
                ids[3] = base_q0 + cq0
                ids[4] = base_r2 + cr2
                ids[5] = base_q1 + cq1 + (b4 ^ b7)
                ids[6] = base_r3 + cr3
                ids[7] = base_q1 + cq1
                ids[8] = base_p0 + cp0
                ids[9] = base_p0 + cp0 + (b0 ^ b4)
                ids[10] = base_p1 + cp1 + (b3 ^ b7)
                ids[11] = base_p1 + cp1
                if tile_extra[tile] > 0:
                    if not loaded:
                        _cube_values(a8, code, geo, p, q, r, iso, sgn, vv)
                    n_split = tile_n_split[tile]
                    if _inner_vertices(idx, vv, tile_center[tile], tile_split_off[tile], n_split, splits, pos):
                        st |= 1
                    for j in range(12, 13 + n_split):
                        if j == 12 and tile_center[tile] == 0:
                            continue
                        ids[j] = cc
                        u[0] = p + pos[j, 0]
                        u[1] = q + pos[j, 1]
                        u[2] = r + pos[j, 2]
                        _put(verts, cc, inv, xf, u)
                        cc += 1
                off = tile_off[tile]
                for j in range(tile_n[tile]):
                    faces_out[tk, j0] = ids[tris[off + j, 0]]
                    faces_out[tk, j1] = ids[tris[off + j, 1]]
                    faces_out[tk, j2] = ids[tris[off + j, 2]]
                    tk += 1
                cr0 += b0 ^ b1
                cr1 += b3 ^ b2
                cr2 += b4 ^ b5
                cr3 += b7 ^ b6
                cq0 += b0 ^ b3
                cq1 += b4 ^ b7
                cp0 += b0 ^ b4
                cp1 += b3 ^ b7
        if tk - toff[p, q] != n_t[p, q]:
            st |= 2
    status[p] = st


@njit(cache=True, nogil=True, error_model="numpy")
def _fill(a8, code, geo, iso, sgn, order, bits, n_r, n_q, n_t, voff, coff, toff, inv, xf, verts, faces_out,
          status, tables, flip):  # fmt: skip
    """Pass 3: vertices and triangles at the offsets from the prefix sums.

    ``status[p]`` bit 0: a non-finite value next to the surface; bit 1: a
    row wrote a different number of triangles than pass 2 counted (a bug).
    ``inv[d]`` is the view axis of data axis d; ``xf`` (4, 4) holds the
    affine's rows 0-2 and, in row 3, an offset added to the data indices
    first (identity and zeros: plain index coordinates, exactly).
    """
    for ii in range(order.shape[0]):
        _fill_slab(a8, code, geo, iso, sgn, order[ii], bits, n_r, n_q, n_t, voff, coff, toff, inv, xf, verts,
                   faces_out, status, tables, flip)
