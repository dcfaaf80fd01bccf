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

The passes are C kernels (``src/mcube/native/mc.c``, built by ``pip
install``); this module checks and prepares the arguments, runs the passes
on :func:`mcube.native.threads` threads (slabs dealt round-robin, so a
surface crowded into one part of the volume keeps every thread busy) and
does the prefix sums between them with NumPy. The result does not depend
on the number of threads.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.ctypeslib import ndpointer

from ..errors import InputFormatError, UsageError
from ..native import F64, I32, I64, U8, f64, i64, kernel, parallel, threads
from .mc_tables import CORNER_OFFSETS, EDGE_CORNERS, resolved_tables

__all__ = ["marching_cubes_fast", "kernel_dtype"]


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
    verts, faces, status = _passes(view, thr, iso, below, cols, flip, _transform(affine, offset), geo, pad_inside)
    if status & 1:
        raise InputFormatError(
            "the volume has NaN or infinite values next to the surface; "
            "replace them (e.g. with the background value) before extracting"
        )
    if status & 2:  # pragma: no cover - would be a bug in the kernels
        raise RuntimeError("marching cubes: counting and filling passes disagree (internal error)")
    return verts, faces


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
    """The (4, 4) ``xf`` the fill pass maps vertices with (see ``mc_fill`` in native/mc.c)."""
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


# --------------------------------------------------------------------------
# The passes (kernels in native/mc.c, whose header describes the grid, the
# corner numbering and the vertex order)
# --------------------------------------------------------------------------

#: Below this many voxels (~100^3) the passes run on the calling thread alone:
#: handing a pass to another thread can wait for a time slice on a busy
#: machine, and small crops (label loops) gain nothing from it.
_PARALLEL_MIN_VOXELS = 1 << 20
#: Input dtypes read natively, by their code in the kernels. Other dtypes are
#: cast (exactly) to one of these, see :func:`kernel_dtype`.
_DTYPE_CODES = {np.dtype(t): i for i, t in enumerate((np.uint8, np.int16, np.float32, np.float64))}
#: Most vertex labels a tiling may use in the kernels (MAX_LABELS in mc.c).
_MAX_LABELS_C = 32

_U64 = ndpointer(np.uint64, flags="C_CONTIGUOUS")
_VOLUME = ndpointer(flags="C_CONTIGUOUS")  # any of the _DTYPE_CODES
_scan = kernel("mc_scan", [_VOLUME, i64, I64, f64, f64, i64, i64, i64, i64, _U64, I32])
_count = kernel("mc_count", [_VOLUME, i64, I64, f64, f64, f64, I32, i64, i64, _U64, I32, I32, I32, I32, I32])
_fill = kernel("mc_fill", [_VOLUME, i64, I64, f64, f64, f64, I32, i64, i64, _U64, I32, I32, I32, I64, I64, I64,
                           I64, F64, i64, F64, I64, U8])  # fmt: skip


def _geometry(a, lo, size, pad):
    """The kernels' ``geo`` (see mc.c) and pad value: window ``lo``/``size`` of
    the view ``a`` (view axes), and one pad layer unless ``pad`` is None."""
    b = 0 if pad is None else 1
    geo = np.array([lo[0], lo[1], lo[2], size[0], size[1], size[2], b, a.shape[1], a.shape[2]], np.int64)
    return geo, 0.0 if pad is None else float(pad)


def _in_threads(run, n0: int, nthreads: int) -> None:
    """``run(first, step)`` for each of ``nthreads`` round-robin shares of the ``n0`` slabs, in parallel."""
    n = max(1, min(nthreads, n0))

    def share(start, stop):
        for t in range(start, stop):
            run(t, n)

    parallel(share, n)


def _passes(a, thr, iso, below, cols, flip, xf, geo, pad_inside):
    geo, pad = geo
    b = int(geo[6])
    n0, n1, n2 = (int(geo[3 + d]) + 2 * b for d in range(3))
    nthreads = 1 if int(geo[3]) * int(geo[4]) * int(geo[5]) < _PARALLEL_MIN_VOXELS else threads()
    rows = (n0, n1)
    bits = np.empty((n0, n1, (n2 + 63) // 64), np.uint64)
    n_r = np.empty(rows, np.int32)
    code = _DTYPE_CODES[a.dtype]
    _in_threads(lambda first, step: _scan(a, code, geo, pad, thr, below, pad_inside, first, step, bits, n_r),
                n0, nthreads)
    first = bits[..., 0] & np.uint64(1)
    if not n_r.any() and (first == first[0, 0]).all():
        return (*_empty(), 0)

    tables = _frame_tables(cols)
    n_q = np.empty(rows, np.int32)
    n_p = np.empty(rows, np.int32)
    n_t = np.empty(rows, np.int32)
    n_c = np.empty(rows, np.int32)
    sgn = -1.0 if below else 1.0
    _in_threads(lambda first, step: _count(a, code, geo, pad, iso, sgn, tables, first, step, bits, n_r, n_q, n_p,
                                           n_t, n_c), n0, nthreads)  # fmt: skip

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
    _in_threads(lambda first, step: _fill(a, code, geo, pad, iso, sgn, tables, first, step, bits, n_r, n_q, n_t,
                                          voff, coff, toff, inv, xf, int(bool(flip)), verts, faces, status),
                n0, nthreads)  # fmt: skip
    return verts, faces, int(np.bitwise_or.reduce(status))


# --------------------------------------------------------------------------
# Tables in the view's frame
# --------------------------------------------------------------------------

#: Offsets (p, q, r) in the view of the kernels' corners 0-7 (see mc.c).
_CORNER_ROW = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]],
                       dtype=np.int64)  # fmt: skip


@lru_cache(maxsize=1)
def _tables() -> dict:
    """The resolved MC33 tables, plus per cube index whether it needs the
    corner values to pick its tiling, and per tiling its number of
    vertices inside the cube."""
    t = resolved_tables()
    out = t._asdict()
    out["needs"] = (t.n_faces > 0) | (t.kind[t.entry_base] != 0)
    out["tile_extra"] = t.tile_center + t.tile_n_split
    return out


#: The arrays of the kernels' table blob, in the order of ``Tables`` in mc.c.
_BLOB_ORDER = ("needs", "n_faces", "faces", "entry_base", "kind", "edge", "s", "tile_a", "tile_b", "tile_off",
               "tile_n", "tile_extra", "tile_center", "tile_split_off", "tile_n_split", "tris", "splits",
               "idxmap", "cmap")  # fmt: skip


@lru_cache(maxsize=6)
def _frame_tables(cols: tuple[int, int, int]) -> np.ndarray:
    """The tables for a view whose axis ``a`` is data axis ``cols[a]``, as the kernels' int32 blob.

    Lewiner's tests are not symmetric under axis permutations (his interior
    test of case 4, for one, looks along z only), so, like scikit-image, we
    always put his cube frame on the *data* axes: x = axis 2, y = axis 1,
    z = axis 0, whatever the memory order. The kernels number corners and
    edges in the view's own frame (``_CORNER_ROW``); this maps between the
    two: ``idxmap`` turns a view-frame case index into Lewiner's, ``cmap[n]``
    is the view-frame corner of Lewiner corner n, and the tilings' edge
    labels are renumbered into the view frame.

    The blob starts with the offsets of its arrays (``_BLOB_ORDER``), then
    holds them one after the other, flattened.
    """
    t = dict(_tables())
    if 13 + int(t["tile_n_split"].max()) > _MAX_LABELS_C:  # pragma: no cover - the tables are fixed
        raise RuntimeError("marching cubes: a tiling has more vertices than the kernels allow")
    lew = CORNER_OFFSETS  # (x, y, z) of Lewiner's corners
    view_corner = {tuple(int(v) for v in c): m for m, c in enumerate(_CORNER_ROW)}
    cmap = np.empty(8, np.int64)
    for n in range(8):
        data_off = (lew[n, 2], lew[n, 1], lew[n, 0])  # data axes (0, 1, 2) = (z, y, x)
        cmap[n] = view_corner[tuple(int(data_off[c]) for c in cols)]
    emap = np.arange(_MAX_LABELS_C, dtype=np.int64)  # labels 12 and up stay
    for e, (a, b) in enumerate(EDGE_CORNERS):
        pair = {int(cmap[a]), int(cmap[b])}
        emap[e] = next(k for k, (x, y) in enumerate(EDGE_CORNERS) if {int(x), int(y)} == pair)
    idxmap = np.zeros(256, np.int64)
    for native in range(256):
        idxmap[native] = sum(1 << n for n in range(8) if native >> int(cmap[n]) & 1)
    t["tris"] = emap[t["tris"]]
    t["splits"] = emap[t["splits"]]
    t["idxmap"], t["cmap"] = idxmap, cmap
    parts = [np.asarray(t[name]).astype(np.int32).ravel() for name in _BLOB_ORDER]
    offsets = np.cumsum([len(_BLOB_ORDER)] + [len(x) for x in parts[:-1]])
    blob = np.concatenate([offsets.astype(np.int32)] + parts)
    blob.setflags(write=False)
    return blob
