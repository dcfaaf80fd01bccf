"""Every label's surface from one sweep over a label map (multi-label surface nets).

How it works
------------
* **One pass, shared boundaries.** Each voxel face between two different
  labels becomes one quad whose corners are the vertices of the four 2x2x2
  voxel blocks ("cells") around that voxel edge; every cell has one vertex
  (or a few, see below) shared by all the labels meeting there. The quad is
  split into two triangles once; label A uses them as they are, label B
  reversed, so two touching labels share vertices and triangles exactly: no
  gap, no overlap. Unselected labels count as background.
* **Manifold for every label.** Where a label touches itself only along an
  edge or at a corner, or three or more labels meet in patterns where no
  shared vertex can be a single fan for every label, the cell's vertex is
  split (copies) or replaced by a small polyhedron (a "fat" cell, see
  ``native/surface_nets.c``). Every label's mesh is closed, edge- and
  vertex-manifold and consistently wound on its own; distinct vertices never
  share a position. Proven by exhaustive tests over the 2x2x2
  configurations and random multi-label volumes (tests/test_surface_nets.py).
* **Smoothing** is Taubin's lambda|mu filter (as :mod:`mcube.stages.smooth`:
  lambda 0.5, pass band 0.1, ``smoothing_iterations`` pairs), constrained
  per label and to the voxels: a vertex on one interface averages all its
  neighbours, a vertex on a junction curve (three or more labels) only its
  two neighbours along that curve, a vertex where junction curves meet stays,
  and every vertex stays inside its cell's box. Plain Laplacian smoothing
  (vtkSurfaceNets3D's) shrinks structures of a few voxels' radius by 5-15 %
  and flattens one-voxel vessels to a line; lambda|mu does not.
* **Volume.** The unsmoothed surface (``raw=True``) encloses exactly the
  voxel volume. After smoothing, each label's remaining volume error is
  removed by an offset along the surface normal per label pair: a vertex on
  the interface of labels A and B moves by ``d_A - d_B`` (``d`` of the
  background and of unselected labels is 0), solved by a few Jacobi sweeps so
  that every selected label's mesh volume equals its voxel volume.
* **Memory:** the label map is read in place (any integer dtype, C or
  Fortran order) through a lookup table to dense label indices; the only
  full-volume array is one byte per cell. No per-label volume is made.

The result, :class:`LabelSurfaces`, holds the shared vertices (world LPS
mm), the shared triangles with their two labels, per-label triangle lists
and voxel counts; :meth:`LabelSurfaces.mesh` gives one label's compact
:class:`~mcube.model.Mesh`.
"""
from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.ctypeslib import ndpointer

from ..errors import UsageError
from ..model import Mesh, Volume
from ..native import F64, I32, I64, U8, f64, i64, kernel, parallel, threads
from .surface_nets_post import cell_groups, crossings, guard, incidence, match_volumes, volumes

U16 = ndpointer(dtype=np.uint16, flags="C_CONTIGUOUS")
F32 = ndpointer(dtype=np.float32, flags="C_CONTIGUOUS")
PTR = ctypes.c_void_p

#: Default lambda|mu pairs (the same filter and default as mcube.stages.smooth).
DEFAULT_ITERATIONS = 8
DEFAULT_RELAXATION = 0.63
DEFAULT_PASS_BAND = 0.1
#: Largest offset, in voxels.
MAX_OFFSET_VOXELS = 1.0
#: Fat cells: radius of the small octahedron about the centre, in voxels.
FAT_TAU = 0.2
#: Smoothing keeps every vertex this close to its cell's centre (voxels, per axis).
BOX = 0.5

_DTYPES = {np.dtype(np.uint8): 0, np.dtype(np.int8): 1, np.dtype(np.uint16): 2, np.dtype(np.int16): 3,
           np.dtype(np.uint32): 4, np.dtype(np.int32): 5, np.dtype(np.int64): 6}

_classify = kernel("sn_classify", [PTR, i64, i64, i64, i64, U16, i64, i64, U8, i64, i64, U8, I64, I64, I64], i64)
_build_table = kernel("sn_build_table", [U8])
_emit = kernel("sn_emit", [PTR, i64, i64, i64, i64, U16, i64, i64, U8, i64, i64, U8, I64, I64, I64, i64,
                           F32, I32, U8, I32, U16, U8, I64, I64, I32, I32, I32, F64, I64, I32, I64], i64)
_incidence = kernel("sn_incidence", [I32, i64, i64, I64, I32])
_stencil = kernel("sn_stencil", [I32, U16, I64, I32, i64, i64, i64, U8, I32, I32, U8])
_smooth_pass = kernel("sn_smooth_pass", [F32, F32, I32, I64, U8, I32, I32, U8, f64, f64, i64, i64])
#: Stencil slots per vertex in the smoothing passes (SW in surface_nets.c).
_STENCIL_WIDTH = 6
_transform = kernel("sn_transform", [F32, i64, F64, F64, F64, i64, i64])
_place = kernel("sn_place", [F64, i64, I32, I32, F64, F64, f64, i64, i64])
_triangulate = kernel("sn_triangulate", [F64, I32, U16, U8, i64, I64, i64, I32, I64, i64, i64, I32, U16])
_quarters = kernel("sn_quarters", [I32, I64, I64, I32, i64, i64, i64, I32, U16])
_label_lists = kernel("sn_label_lists", [U16, i64, i64, I64, I64])
_label_mesh = kernel("sn_label_mesh", [F64, I32, I64, i64, i64, I32, I64, F64], i64)
_histogram = kernel("sn_histogram", [PTR, i64, i64, i64, i64, i64, I64], i64)
_minmax = kernel("sn_minmax", [PTR, i64, i64, i64, I64])

#: Layer ranges per thread in the extraction passes (structures are unevenly
#: spread over the layers; a thread that finishes takes the next range).
_SPLIT = 4
#: Label ranges up to this size are counted with a histogram (else numpy.unique).
_HIST_MAX = 1 << 24


@dataclass
class LabelSurfaces:
    """The surfaces of a label map's selected labels, sharing vertices and triangles.

    Attributes
    ----------
    vertices : (N, 3) float64
        World LPS millimetres (a few are used by no triangle).
    triangles : (T, 3) int32
        Each wound outward for its front label and used reversed by its back
        label (:attr:`tri_labels`).
    tri_index : (T, 2) uint16
        Front and back label of each triangle as positions in :attr:`labels`
        plus one (0: background or an unselected label).
    labels : (L,) int64
        The selected label values present, ascending.
    voxel_counts : (L,) int64
        Voxels of each label in the map.
    voxel_size_mm3 : float
    stats : dict
        Quads, fat and split cells, volume steps, timings.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    tri_index: np.ndarray
    labels: np.ndarray
    voxel_counts: np.ndarray
    voxel_size_mm3: float
    stats: dict = field(default_factory=dict)
    raw: bool = False
    #: the copies of split cells and the vertices of fat cells, grouped per cell
    #: (CSR starts, vertex ids): where sheets meet, the only places an
    #: unsmoothed surface needs a crossing test (see :meth:`check`)
    groups: tuple | None = field(default=None, repr=False)
    _lists: tuple | None = field(default=None, repr=False)
    _scratch: threading.local = field(default_factory=threading.local, repr=False)
    _pairs: np.ndarray | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def tri_labels(self) -> np.ndarray:
        """(T, 2) front and back label value of each triangle (0: background/unselected)."""
        return np.concatenate([[0], self.labels]).astype(np.int64)[self.tri_index]

    def _label_lists(self):
        with self._lock:
            if self._lists is None:
                self._lists = self._make_label_lists()
        return self._lists

    def _make_label_lists(self):
        """Each label's triangles (CSR over labels; entry = 2 * triangle + reversed)."""
        nlab = len(self.labels)
        start = np.zeros(nlab + 2, np.int64)
        entries = np.empty(2 * len(self.triangles), np.int64)
        _label_lists(np.ascontiguousarray(self.tri_index), len(self.triangles), nlab, start, entries)
        return start, entries

    def index(self, label: int) -> int:
        """Position of a label value in :attr:`labels`."""
        k = int(np.searchsorted(self.labels, label))
        if k >= len(self.labels) or self.labels[k] != label:
            raise KeyError(label)
        return k

    def n_faces(self, label: int) -> int:
        start, _ = self._label_lists()
        k = self.index(label) + 1
        return int(start[k + 1] - start[k])

    def voxel_volume_mm3(self, label: int) -> float:
        return float(self.voxel_counts[self.index(label)] * self.voxel_size_mm3)

    def mesh(self, label: int) -> Mesh:
        """One label's closed mesh: its triangles, outward, over its own vertices."""
        start, entries = self._label_lists()
        k = self.index(label) + 1
        e0, e1 = int(start[k]), int(start[k + 1])
        scratch = getattr(self._scratch, "map", None)
        if scratch is None or len(scratch) != len(self.vertices):
            scratch = self._scratch.map = np.full(len(self.vertices), -1, np.int32)
        faces = np.empty((e1 - e0, 3), np.int64)
        verts = np.empty((min(len(self.vertices), 3 * (e1 - e0)), 3), np.float64)
        n = _label_mesh(self.vertices, self.triangles, entries, e0, e1, scratch, faces, verts)
        return Mesh(verts[:n].copy(), faces, label=int(label))

    def meshes(self) -> list[Mesh]:
        return [self.mesh(int(v)) for v in self.labels]

    def volumes_mm3(self) -> np.ndarray:
        """Signed mesh volume of every label (one pass over the shared triangles)."""
        return volumes(self.vertices, self.triangles, self.tri_index, len(self.labels))[1:]

    def check(self, label: int, *, full: bool | None = None):
        """mcube's print-readiness check of one label's mesh.

        The full self-intersection test runs on smoothed surfaces. An
        unsmoothed one (``raw=True``) cannot self-intersect away from split
        and fat cells (its quads lie in the voxel faces and meet only at shared
        edges and vertices), so there the BVH test is replaced by the local
        crossing test among the triangles on each such cell, and the check
        costs its topology passes only. ``full=True`` forces the full test.
        """
        from ..mesh.check import check_mesh

        mesh = self.mesh(label)
        if full or (full is None and not self.raw):
            return check_mesh(mesh)
        res = check_mesh(mesh, intersections=False)
        n = self.local_crossings(label)
        res.self_intersections = n
        if n:
            res.problems.append(f"{n} self-intersecting face pair{'s' if n != 1 else ''}")
            res.print_ready = False
        return res

    def local_crossings(self, label: int | None = None) -> int:
        """Crossing triangle pairs among the triangles on each split or fat
        cell (of one label's mesh, or all)."""
        if self.groups is None or len(self.groups[0]) <= 1:
            return 0
        with self._lock:  # one test for all labels (the pairs are cached)
            if self._pairs is None:
                vts, vt = incidence(self.vertices, self.triangles, self.groups[1])
                self._pairs = crossings(self.vertices, self.triangles, vts, vt, *self.groups)
        pairs = self._pairs
        if label is None or not len(pairs):
            return int(len(pairs))
        k = self.index(label) + 1
        inl = (self.tri_index[:, 0] == k) | (self.tri_index[:, 1] == k)
        return int(np.count_nonzero(inl[pairs[:, 0]] & inl[pairs[:, 1]]))

    def face_labels(self, label: int) -> np.ndarray:
        """Per face of :meth:`mesh`: the label value on the other side (0: background/unselected)."""
        start, entries = self._label_lists()
        k = self.index(label) + 1
        ent = entries[start[k]:start[k + 1]]
        t, rev = ent >> 1, ent & 1
        return np.concatenate([[0], self.labels]).astype(np.int64)[self.tri_index[t, 1 - rev]]


# ---------------------------------------------------------------------------
# Label values -> dense indices
# ---------------------------------------------------------------------------

def _as_kernel_array(data: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int]]:
    """A C-contiguous integer view (or copy) of the map and the axis order it is in."""
    if data.dtype == np.bool_:
        data = data.view(np.uint8)
    if data.dtype not in _DTYPES:
        if data.dtype.kind == "f":
            if not np.all(np.isfinite(data)) or not np.array_equal(data, np.round(data)):
                raise UsageError("label maps need integer label values")
            data = data.astype(np.int64 if np.abs(data).max() >= 2**31 else np.int32)
        elif data.dtype == np.uint64:
            if data.max() >= 2**63:
                raise UsageError("label values beyond 2**63 are not supported")
            data = data.astype(np.int64)
        else:
            data = data.astype(np.int64)
    if data.flags.c_contiguous:
        return data, (0, 1, 2)
    if data.flags.f_contiguous:
        return data.T, (2, 1, 0)
    return np.ascontiguousarray(data), (0, 1, 2)


def _count_values(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values, counts) of every value present in a C-contiguous integer array."""
    code, n = _DTYPES[arr.dtype], arr.size
    ptr = arr.ctypes.data
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if arr.dtype.itemsize == 1:
        vmin, vmax = (0, 255) if arr.dtype == np.uint8 else (-128, 127)
    elif arr.dtype.itemsize == 2:
        vmin, vmax = (0, 65535) if arr.dtype == np.uint16 else (-32768, 32767)
    else:
        parts = parallel(lambda a, b: _mm(ptr, code, a, b), n, min_items=1 << 20)
        vmin, vmax = min(p[0] for p in parts), max(p[1] for p in parts)
    nbin = vmax - vmin + 1
    if nbin > _HIST_MAX:
        vals, counts = np.unique(arr, return_counts=True)
        return vals.astype(np.int64), counts.astype(np.int64)

    def hist(a, b):
        c = np.zeros(nbin, np.int64)
        _histogram(ptr, code, vmin, nbin, a, b, c)
        return c

    counts = sum(parallel(hist, n, min_items=1 << 22))
    vals = np.flatnonzero(counts)
    return vals + vmin, counts[vals]


def _mm(ptr, code, a, b):
    out = np.zeros(2, np.int64)
    _minmax(ptr, code, a, b, out)
    return int(out[0]), int(out[1])


# ---------------------------------------------------------------------------
# The engine
# ---------------------------------------------------------------------------


_TABLE: np.ndarray | None = None


def _cell_table() -> np.ndarray:
    """The configurations of every cell with at most three labels (sn_build_table), built once."""
    global _TABLE
    if _TABLE is None:
        t = np.empty(6561 * 20, np.uint8)
        _build_table(t)
        _TABLE = t
    return _TABLE


def _ok(ret: int) -> None:
    if ret < 0:
        raise MemoryError("surface nets: out of memory")


def _det3(m: np.ndarray) -> float:
    """Determinant of a 3x3 matrix (no LAPACK call: it would wake BLAS threads)."""
    return float(m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]) - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
                 + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))


def label_surfaces(volume: Volume, labels=None, *, smoothing_iterations: int = DEFAULT_ITERATIONS,
                   relaxation: float = DEFAULT_RELAXATION, pass_band: float = DEFAULT_PASS_BAND,
                   raw: bool = False, preserve_volume: bool = True) -> LabelSurfaces:
    """Surfaces of the selected labels of a label map, in one pass.

    Parameters
    ----------
    volume : Volume
        A label map (any integer dtype; values are label ids, 0 background).
    labels : iterable of int, optional
        Label values to mesh (default: every non-zero value present). Other
        labels count as background.
    smoothing_iterations : int
        lambda|mu pairs (0: none).
    relaxation, pass_band : float
        lambda, and the pass-band frequency that sets mu (Taubin 1995).
    raw : bool
        The unsmoothed voxel surface (exactly the voxel volume), no volume step.
    preserve_volume : bool
        Offset the smoothed surfaces so each label's mesh volume equals its voxel volume.
    """
    import time

    t_start = time.perf_counter()
    arr, perm = _as_kernel_array(volume.data)
    code = _DTYPES[arr.dtype]
    n0, n1, n2 = (int(s) for s in arr.shape)
    vals, counts = _count_values(arr)
    present = vals[vals != 0]
    if labels is None:
        sel = present
    else:
        want = np.unique(np.asarray(list(labels), dtype=np.int64))
        sel = present[np.isin(present, want)]
    if len(sel) > 65535:
        raise UsageError(f"{len(sel)} labels selected; at most 65535 at once")
    sel_counts = counts[np.searchsorted(vals, sel)] if len(sel) else np.zeros(0, np.int64)
    lut_min = int(sel[0]) if len(sel) else 0
    lut_size = int(sel[-1] - sel[0] + 1) if len(sel) else 1
    if lut_size > _HIST_MAX:  # sparse huge ids: a dense copy of the map instead of a huge table
        dense = np.zeros(arr.shape, np.uint16)
        idx = np.searchsorted(sel, arr)
        hit = (idx < len(sel)) & (sel[np.minimum(idx, len(sel) - 1)] == arr)
        dense[hit] = (idx[hit] + 1).astype(np.uint16)
        arr, code, lut_min, lut_size = dense, _DTYPES[np.dtype(np.uint16)], 0, len(sel) + 1
        lut = np.arange(lut_size, dtype=np.uint16)
    else:
        lut = np.zeros(lut_size, np.uint16)
        lut[sel - lut_min] = np.arange(1, len(sel) + 1, dtype=np.uint16)
    ptr = arr.ctypes.data
    N0, N1, N2 = n0 + 1, n1 + 1, n2 + 1
    nlab = len(sel)
    stats = {"labels": nlab}

    tab = _cell_table()
    # Pass A: classify every cell.
    cellbyte = np.zeros(N0 * N1 * N2, np.uint8)
    row_nv = np.zeros(N0 * N1, np.int64)
    row_nq = np.zeros(N0 * N1, np.int64)
    layer = np.zeros((N0, 5), np.int64)

    parallel(lambda a, b: _ok(_classify(ptr, code, n0, n1, n2, lut, lut_min, lut_size, tab, a, b, cellbyte, row_nv,
                                        row_nq, layer)), N0, chunks=_SPLIT * threads())
    row_vbase = np.zeros(N0 * N1 + 1, np.int64)
    np.cumsum(row_nv, out=row_vbase[1:])
    row_qbase = np.zeros(N0 * N1 + 1, np.int64)
    np.cumsum(row_nq, out=row_qbase[1:])
    nvs, nq = int(row_vbase[-1]), int(row_qbase[-1])
    fat_base = np.zeros((N0 + 1, 4), np.int64)
    np.cumsum(layer[:, [0, 1, 3, 2]], axis=0, out=fat_base[1:])
    nfat, ntv, ncap, nxtra = (int(x) for x in fat_base[-1])
    if nvs + ntv >= 2**31 - 1 or 4 * nq >= 2**31 - 1:
        raise UsageError("label map too large for one surface-nets pass")
    stats.update(quads=nq, fat_cells=nfat, split_cells=int(layer[:, 4].sum()))

    # Pass B: vertices, quads, fat cells.
    pos = np.empty((nvs, 3), np.float32)
    vcell = np.empty((nvs, 3), np.int32)
    vflag = np.empty(nvs, np.uint8)
    quad = np.empty((nq, 4), np.int32)
    qlab = np.empty((nq, 2), np.uint16)
    qflag = np.empty(nq, np.uint8)
    fat_cell = np.empty(nfat, np.int64)
    fat_v = np.empty(nfat, np.int64)
    fat_gof = np.empty((nfat, 24), np.int32)
    tv_anchor = np.empty(ntv, np.int32)
    tv_toward = np.empty(ntv, np.int32)
    tv_off = np.empty((ntv, 3), np.float64)
    fat_qoff = np.empty(nfat, np.int64)
    fat_q = np.empty(max(ncap, 1), np.int32)
    fat_x = np.empty(nfat, np.int64)
    fb = np.ascontiguousarray(fat_base[:-1])

    parallel(lambda a, b: _ok(_emit(ptr, code, n0, n1, n2, lut, lut_min, lut_size, tab, a, b, cellbyte, row_vbase,
                                    row_qbase, fb, nvs, pos, vcell, vflag, quad, qlab, qflag, fat_cell, fat_v, fat_gof,
                                    tv_anchor, tv_toward, tv_off, fat_qoff, fat_q, fat_x)), N0,
             chunks=_SPLIT * threads())
    cellbyte = row_vbase = row_qbase = row_nv = row_nq = None  # (one byte per cell: not needed any more)
    t_extract = time.perf_counter()

    # Smoothing graph and passes.
    start = np.empty(nvs + 1, np.int64)
    inc = np.empty(4 * nq, np.int32)
    _incidence(quad, nq, nvs, start, inc)
    x = pos
    raw_pos = None
    if not raw and smoothing_iterations > 0:
        raw_pos = pos
        x = np.zeros((nvs, 4), np.float32)  # (4 floats a vertex: one load per neighbour)
        x[:, :3] = pos
        scount = np.empty(nvs, np.uint8)
        nb = np.empty(len(inc), np.int32)
        pack = np.empty(_STENCIL_WIDTH * nvs, np.int32)
        parallel(lambda a, b: _stencil(quad, qlab, start, inc, a, b, 0, scount, pack, nb, vflag), nvs,
                 min_items=1 << 15)
        mu = 1.0 / (pass_band - 1.0 / relaxation)
        y = np.empty_like(x)
        for w in [relaxation, mu] * int(smoothing_iterations):
            parallel(lambda a, b: _smooth_pass(x, y, pack, start, scount, nb, vcell, vflag, w, BOX, a, b), nvs,
                     min_items=1 << 15)
            x, y = y, x
        y = nb = scount = pack = None
    t_smooth = time.perf_counter()

    # World coordinates.
    A = np.asarray(volume.affine, dtype=np.float64)
    M = np.ascontiguousarray(A[:3, :3][:, list(perm)])
    tvec = np.ascontiguousarray(A[:3, 3])
    V = np.empty((nvs + ntv, 3), np.float64)
    parallel(lambda a, b: _transform(x, x.shape[1], V, M, tvec, a, b), nvs, min_items=1 << 16)
    x = None

    def place(V):
        if ntv:
            _place(V, nvs, tv_anchor, tv_toward, tv_off, M, FAT_TAU, 0, ntv)

    place(V)
    nt = 2 * nq + nxtra
    T = np.empty((nt, 3), np.int32)
    tl = np.empty((nt, 2), np.uint16)
    parallel(lambda a, b: _triangulate(V, quad, qlab, qflag, nq, fat_v, nfat, fat_gof, fat_x, a, b, T, tl), nq,
             min_items=1 << 15)
    if nfat:
        _quarters(fat_gof, fat_x, fat_qoff, fat_q, nq, 0, nfat, T, tl)
    if _det3(M) < 0:
        T[:, [1, 2]] = T[:, [2, 1]]
        qflip = True
    else:
        qflip = False

    t_place = time.perf_counter()

    # Volume: offsets per label pair so that every label has its voxel volume.
    target = np.zeros(nlab + 1)
    target[1:] = sel_counts * abs(float(_det3(A[:3, :3])))
    sweeps = 0
    if not raw and preserve_volume and smoothing_iterations > 0 and nlab:
        V, sweeps = match_volumes(V, T, tl, quad, qlab, start, inc, vflag, nvs, nlab, target, sel_counts,
                                   -1.0 if qflip else 1.0, MAX_OFFSET_VOXELS * float(volume.spacing.min()), place)
    t_volume = time.perf_counter()
    groups = cell_groups(nvs, len(V), tv_anchor, vflag, vcell)
    if raw_pos is not None:
        V, rounds, back = guard(V, T, nvs, tv_anchor, groups, raw_pos, M, tvec, place, quad, start, inc)
        stats.update(guard_rounds=rounds, guard_vertices=back)
    stats.update(volume_steps=sweeps, seconds_extract=round(t_extract - t_start, 4),
                 seconds_smooth=round(t_smooth - t_extract, 4),
                 seconds_triangulate=round(t_place - t_smooth, 4), seconds_volume=round(t_volume - t_place, 4),
                 seconds_guard=round(time.perf_counter() - t_volume, 4),
                 seconds_total=round(time.perf_counter() - t_start, 4))
    return LabelSurfaces(V, T, tl, sel.astype(np.int64), sel_counts.astype(np.int64),
                         abs(float(_det3(A[:3, :3]))), stats, raw=bool(raw or smoothing_iterations <= 0),
                         groups=groups)
