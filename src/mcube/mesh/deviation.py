"""Two-sided surface deviation between two meshes (e.g. final vs raw marching cubes).

The distance from a point to a mesh is exact (closest point on every
triangle that could be nearer than the best found so far), so the only
approximation is *where* the distance is sampled. Why the sampling can be
trusted:

* The distance to a fixed surface is 1-Lipschitz along the other surface, so
  if every point of the sampled surface lies within ``r`` of a sample, the
  largest sampled distance is at most ``r`` below the true (Hausdorff)
  maximum, and never above it. Samples are a barycentric lattice on every
  face with ``n = ceil(longest edge / h)`` divisions plus every vertex: a
  point of a lattice cell (a copy of the face scaled by ``1/n``, longest edge
  ``<= h``) is within ``h / sqrt(3)`` of a cell corner, so ``r <= h/sqrt(3)``,
  reported as ``covering_radius_mm``.
* Every vertex is always a sample: smoothing and decimation move vertices, and
  where the other surface is locally flat or convex the distance is convex
  over a face, so the maximum sits at a vertex and is found exactly.
* The mean is an area-weighted lattice quadrature: equal weights over a
  face's lattice (corners included) integrate any linear function exactly, so
  even ``n = 1`` (the three corners) is exact where the distance is linear.
  Where it is not (a coarse face over a bumpy surface) the mean has no such
  bound and converges with the spacing: measured -3.5 % at the default and
  -1.4 % at 16 samples/mm^2 on a deliberately bumpy test (tests/test_deviation.py).

The lattice spacing ``h`` is ``1/sqrt(samples_per_mm2)`` when given, by
default half the median edge of the finer mesh, and is widened only as far as
needed to keep each side under ``max_samples`` (the bound is then reported).

Nearest-triangle search
-----------------------
The two surfaces being compared are usually close (sub-millimetre against
millimetre triangles), so the search is local: each target triangle is
binned into every cell of a uniform grid that its bounding box touches (cell
= the mean longest edge; lists stored per 4x4x4 block, only non-empty blocks
get storage; O(M) to build, where the kd-ordered BVH of
:mod:`mcube.mesh.selfintersect` took 0.1-0.25 s per side). A query starts from an
attained distance -- the triangle nearest to the previous sample, improved
by the sample's own cell, scanned nearest box first (and by up to
two rings of cells when that cell is empty) -- and then visits
exactly the cells within that distance, skipping cells and triangle boxes
farther than the best so far. Every triangle nearer than the start distance
has a point, and hence a binned cell, inside that range, so the result is
exact (tested bit-identical to the BVH on the CT bone). A point whose range
would exceed :data:`_MAX_CELLS` cells (far from the surface: an arbitrary
query point, a removed shell) goes to the BVH branch-and-bound, starting
from the bound already found.

Both meshes are first put in a spatially coherent order (Morton order,
unless their own order already is one, see :func:`_spatial_order`), so
consecutive samples are neighbours and the triangles they read are in cache.
Measured on the CT bone surface (424 k decimated vs 848 k raw faces, 1.39 M
samples): 3.1-3.9x faster than the BVH-only search, with bit-identical
maxima and means equal to 2e-14.

The kernels are C (:mod:`mcube.native`, ``native/deviation.c``). The two
searches run on all cores through :func:`mcube.native.parallel`, and the two
sides are prepared at once (their kernels are serial, O(M)). The grid
search carries its start bound from one point to the next within fixed
chunks of :data:`_CHUNKS` (not per thread; the threads take every n-th
chunk, which balances them where the work varies along the surface), and
the mean is summed in one fixed order, so the figures do not depend on the
number of threads.
(trimesh.proximity was not an option: it needs rtree, which is not
installed.)
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from ..model import Mesh
from ..native import F64, I32, I64, U8, f64, i64, kernel, parallel, threads
from .topology import all_corners, finite_rows

#: A query whose search range spans more grid cells than this goes to the BVH.
_MAX_CELLS = 512
#: Cap on the dense block map (int32 per 4x4x4 cells; 4 M = 16 MB).
_MAX_BLOCKS = 4_000_000
#: Cap on grid entries per triangle (measured 2-4 on marching-cubes surfaces).
_MAX_ITEMS_PER_TRI = 16
#: Grid cell edge as a multiple of the target's mean longest triangle edge.
_CELL_FACTOR = 1.0
#: Chunks of consecutive query points of the grid search (each chunk carries
#: its previous-nearest-triangle bound from one point to the next).
_CHUNKS = 64


@dataclass
class Deviation:
    """Both one-sided figures and the sampling behind them (mm)."""

    max_mm: float
    mean_mm: float
    max_a_to_b: float
    max_b_to_a: float
    mean_a_to_b: float
    mean_b_to_a: float
    samples: int
    covering_radius_mm: float


def surface_deviation(mesh_a: Mesh, mesh_b: Mesh, *, samples_per_mm2: float | None = None,
                      max_samples: int = 500_000, prepared_a: "PreparedSurface | None" = None,
                      prepared_b: "PreparedSurface | None" = None) -> tuple[float, float]:
    """Two-sided (Hausdorff-style) deviation between two surfaces.

    Parameters
    ----------
    mesh_a, mesh_b : Mesh
        E.g. the final mesh and the raw marching-cubes surface.
    samples_per_mm2 : float, optional
        Lattice density; the spacing is ``1/sqrt(samples_per_mm2)`` mm.
        Default: spacing half the median edge length of the finer mesh.
    max_samples : int
        Cap on lattice samples per side (vertices come on top); the spacing
        widens to respect it.
    prepared_a, prepared_b : PreparedSurface, optional
        ``mesh_a`` / ``mesh_b`` prepared ahead (to measure several meshes
        against one reference); same result.

    Returns
    -------
    max_mm : float
        Largest distance from either surface to the other (underestimates the
        Hausdorff distance by at most the covering radius, see module docs).
    mean_mm : float
        Mean of the two area-weighted one-sided mean distances.
    """
    d = deviation_details(mesh_a, mesh_b, samples_per_mm2=samples_per_mm2, max_samples=max_samples,
                          prepared_a=prepared_a, prepared_b=prepared_b)
    return d.max_mm, d.mean_mm


class PreparedSurface:
    """One side of a measurement made ready: spatially ordered, per-face figures, nearest-triangle grid.

    Everything here depends on that mesh alone, so one reference can be
    prepared once and measured against several candidates.
    """

    def __init__(self, mesh: Mesh, max_samples: int = 500_000):
        if mesh.is_empty:
            raise ValueError("surface deviation needs two non-empty meshes")
        self.v, self.f = _spatial_order(*_finite(mesh))
        self.longest, self.first_edge, self.area = face_stats(self.v, self.f)
        self.grid = TriangleGrid(self.v, self.f, self.longest)
        self.median_edge = _median(self.first_edge)
        self.max_samples = max_samples
        self.budget_spacing = _spacing_for_budget(self.longest, max_samples)

    def spacing_for(self, max_samples: int) -> float:
        """The smallest lattice spacing that keeps this side within ``max_samples``."""
        if max_samples == self.max_samples:
            return self.budget_spacing
        return _spacing_for_budget(self.longest, max_samples)


def deviation_details(mesh_a: Mesh, mesh_b: Mesh, *, samples_per_mm2: float | None = None,
                      max_samples: int = 500_000, prepared_a: PreparedSurface | None = None,
                      prepared_b: PreparedSurface | None = None) -> Deviation:
    """:func:`surface_deviation` with both directions and the sampling bound."""
    if mesh_a.is_empty or mesh_b.is_empty:
        raise ValueError("surface deviation needs two non-empty meshes")
    if samples_per_mm2 is not None and not samples_per_mm2 > 0:
        raise ValueError(f"samples_per_mm2 must be positive, got {samples_per_mm2}")
    if prepared_a is None and prepared_b is None:  # both at once: their kernels are serial
        a, b = parallel(lambda s, e: PreparedSurface((mesh_a, mesh_b)[s], max_samples), 2, chunks=2)
    else:
        a = prepared_a if prepared_a is not None else PreparedSurface(mesh_a, max_samples)
        b = prepared_b if prepared_b is not None else PreparedSurface(mesh_b, max_samples)
    if samples_per_mm2 is not None:
        h = 1.0 / np.sqrt(samples_per_mm2)
    else:
        h = 0.5 * min(a.median_edge, b.median_edge)
    h = max(h, a.spacing_for(max_samples), b.spacing_for(max_samples))
    max_ab, mean_ab, n_ab = _one_sided(a.v, a.f, a.longest, a.area, b.grid, h)
    max_ba, mean_ba, n_ba = _one_sided(b.v, b.f, b.longest, b.area, a.grid, h)
    return Deviation(
        max_mm=max(max_ab, max_ba),
        mean_mm=0.5 * (mean_ab + mean_ba),
        max_a_to_b=max_ab,
        max_b_to_a=max_ba,
        mean_a_to_b=mean_ab,
        mean_b_to_a=mean_ba,
        samples=n_ab + n_ba,
        covering_radius_mm=float(h / np.sqrt(3.0)),
    )


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to the triangle mesh (mm).

    Consecutive points should be near each other where possible (raster or
    surface order): each query starts from the previous point's nearest
    triangle.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"face indices must lie in [0, {v.shape[0]}); got {f.min()}..{f.max()}")
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if f.shape[0] == 0:
        return np.full(pts.shape[0], np.inf)
    v, f = _spatial_order(v, f)
    order = _radix_argsort(_morton_keys(pts, *_morton_frame(v)))
    out = np.empty(pts.shape[0])
    out[order] = TriangleGrid(v, f, face_stats(v, f)[0]).distances(np.ascontiguousarray(pts[order]))
    return out


# --------------------------------------------------------------------------


class TriangleGrid:
    """Uniform grid over a mesh's triangles (lists per 4x4x4 block), with a BVH fallback built on demand."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, longest: np.ndarray):
        self.v = np.ascontiguousarray(vertices, dtype=np.float64)
        self.f = np.ascontiguousarray(faces, dtype=np.int64)
        finite = longest[np.isfinite(longest)]
        cell = _CELL_FACTOR * float(finite.mean()) if finite.size else 0.0
        self.tri_box, lo, hi = _triangle_boxes(self.v, self.f)
        extent = hi - lo
        if not cell > 0:  # a mesh of points only (all faces degenerate): one cell
            cell = max(float(extent.max()), 1.0)
        # The dense block map (one int32 per 4x4x4 cells) stays within _MAX_BLOCKS.
        blocks = float(np.prod(extent / (4.0 * cell) + 1.0))
        if blocks > _MAX_BLOCKS:
            cell *= (blocks / _MAX_BLOCKS) ** (1.0 / 3.0)
        # A few huge triangles among small ones would be binned into
        # (size / cell)^3 cells each: coarser cells keep the lists O(M).
        while _item_count(self.tri_box, lo, cell, np.floor(extent / cell).astype(np.int64) + 1) > _MAX_ITEMS_PER_TRI * (
                self.f.shape[0] + 4096):
            cell *= 2.0
        self.cell = cell
        self.origin = lo
        self.dims = np.floor(extent / self.cell).astype(np.int64) + 1
        self.blockmap, self.start, self.items = _grid_build(self.tri_box, self.origin, self.cell, self.dims)
        self._bvh = None

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Exact distances from ``points`` ((N, 3) float64) to the mesh."""
        if points.shape[0] == 0:
            return np.zeros(0)
        d2, ok = _grid_nearest(points, self.v, self.f, self.tri_box, self.origin, self.cell, self.dims,
                               self.blockmap, self.start, self.items)
        if not ok.all():
            from .bvh import LEAF, TriangleBVH

            if self._bvh is None:
                self._bvh = TriangleBVH(self.v, self.f)
            bvh = self._bvh
            rest = np.flatnonzero(~ok)
            d2[rest] = _bvh_nearest(np.ascontiguousarray(points[rest]), self.v, bvh.faces, bvh.node_box,
                                    bvh.log2_leaves, LEAF, d2[rest])
        return np.sqrt(d2)


def _finite(mesh: Mesh):
    v, f = mesh.vertices, mesh.faces
    ok = finite_rows(v)
    if not ok.all():
        f = f[all_corners(ok, f)]
        if f.size == 0:
            raise ValueError("mesh has no face with finite coordinates")
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)


def _spatial_order(v, f):
    """The same mesh with vertices and faces renumbered in Morton order, unless already coherent.

    The searches start from the previous point's answer and read triangles
    by index, so an incoherent order misses the cache (a shuffled mesh:
    4 -> 0.8 us per query in Morton order, one thread). The pancreas CT's
    bone surface from mcube's marching cubes (and its decimation, which keeps
    that order) steps a median 2.4 edge lengths from one vertex to the next
    and 0.5 from face to face: Morton order made its queries only 6 % faster
    (0.348 -> 0.328 s, 1.4 M queries) for 0.09 s of ordering, so an order
    within :data:`_COHERENT` edge lengths per step is kept as it is (a small
    sphere's vertices step 24-77 edges: ordered). Each face keeps its corner
    order, so windings and lattices are unchanged.
    """
    if _coherent(v, f):
        return v, f
    lo, inv = _morton_frame(v)
    perm = _radix_argsort(_morton_keys(v, lo, inv))
    return _renumber(v, f, perm, lo, inv)


#: Median step between consecutive vertices (and face centroids), in median
#: edge lengths, up to which a mesh's own order is kept (:func:`_spatial_order`).
_COHERENT = 8.0


def _coherent(v, f) -> bool:
    """Whether consecutive vertices and faces are near each other (on a sample of 4 k steps)."""
    if f.shape[0] < 1000:
        return False  # (ordering a small mesh costs nothing)

    def centroid(t):
        return (v[f[t, 0]] + v[f[t, 1]] + v[f[t, 2]]) / 3.0

    fi = np.arange(0, f.shape[0] - 1, max(1, f.shape[0] // 4096))
    vi = np.arange(0, v.shape[0] - 1, max(1, v.shape[0] // 4096))

    def median_length(d):
        x = np.sqrt(np.einsum("ij,ij->i", d, d))
        x = x[np.isfinite(x)]  # (non-finite vertices)
        return float(np.median(x)) if x.size else np.inf

    edge = median_length(v[f[fi, 1]] - v[f[fi, 0]])
    step_f = median_length(centroid(fi + 1) - centroid(fi))
    step_v = median_length(v[vi + 1] - v[vi])
    return bool(0 < edge < np.inf and step_v <= _COHERENT * edge and step_f <= _COHERENT * edge)


def _median(x: np.ndarray) -> float:
    med = float(np.median(x))
    return med if med > 0 else 1.0


def _divisions(longest: np.ndarray, h: float) -> np.ndarray:
    return np.maximum(1, np.ceil(longest / h)).astype(np.int64)


def _one_sided(vs, fs, longest, area, grid_t, h):
    """(max, area-weighted mean, samples) of distances from surface s to surface t."""
    used = np.zeros(vs.shape[0], dtype=bool)
    used[fs.ravel()] = True
    used = np.flatnonzero(used)
    dist_v = np.zeros(vs.shape[0])
    dist_v[used] = grid_t.distances(np.ascontiguousarray(vs[used]))
    n = _divisions(longest, h)
    pts, owner = lattice_points(vs, fs, n)
    dist_l = grid_t.distances(pts)
    weighted, total, plain = _quadrature(fs, n, dist_v, owner, dist_l, area)
    # Per-face equal-weight quadrature over the full lattice (corners included).
    mean = weighted / total if total > 0 else plain
    dmax = float(max(dist_v[used].max(), dist_l.max() if dist_l.size else 0.0))
    return dmax, float(mean), int(used.size + pts.shape[0])


def lattice_points(v: np.ndarray, f: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric lattice points ``(i/n, j/n)`` of each face with ``n`` divisions, corners excluded.

    Points come face by face, each with its face's index (``owner``, sorted).
    The one sampling routine of the deviation and of the decimation's bound
    (:mod:`mcube.mesh.bounds`).
    """
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    n = np.ascontiguousarray(n, dtype=np.int64)
    per = (n + 1) * (n + 2) // 2 - 3
    offset = np.zeros(n.shape[0] + 1, dtype=np.int64)
    np.cumsum(per, out=offset[1:])
    total = int(offset[-1])
    pts = np.empty((total, 3))
    owner = np.empty(total, dtype=np.int64)
    if total:
        def fill(a, b):
            _lattice_k(v, f, n, a, b, int(offset[a]), pts, owner)

        parallel(fill, n.shape[0], min_items=20_000)
    return pts, owner


# --------------------------------------------------------------------------
# C kernels (native/deviation.c): float64 coordinates, int64 faces
# --------------------------------------------------------------------------

_face_stats_k = kernel("dev_face_stats", [F64, I64, i64, F64, F64, F64])
_spacing_k = kernel("dev_spacing_for_budget", [F64, i64, f64], f64)
_lattice_k = kernel("dev_lattice", [F64, I64, I64, i64, i64, i64, F64, I64])
_quadrature_k = kernel("dev_quadrature", [I64, i64, I64, F64, I64, i64, F64, F64, F64])
_boxes_k = kernel("dev_triangle_boxes", [F64, I64, i64, F64, F64])
_item_count_k = kernel("dev_item_count", [F64, i64, F64, f64, I64], i64)
_grid_blocks_k = kernel("dev_grid_blocks", [F64, i64, F64, f64, I64, I32, I64], i64)
_grid_fill_k = kernel("dev_grid_fill", [F64, i64, F64, f64, I64, I32, I64, i64, I64, I32], ctypes.c_int)
_grid_nearest_k = kernel("dev_grid_nearest", [F64, i64, F64, I64, F64, F64, f64, I64, I32, I64, I32, i64, i64, i64,
                                              i64, F64, U8])
_bvh_nearest_k = kernel("dev_bvh_nearest", [F64, F64, I64, i64, F64, i64, i64, F64, i64, i64, F64])
_morton_frame_k = kernel("dev_morton_frame", [F64, i64, F64], f64)
_morton_keys_k = kernel("dev_morton_keys", [F64, i64, F64, f64, I64])
_radix_argsort_k = kernel("dev_radix_argsort", [I64, i64, I64], ctypes.c_int)
_renumber_k = kernel("dev_renumber", [F64, i64, I64, i64, I64, F64, f64, F64, I64], ctypes.c_int)


def _ok(rc: int) -> None:
    if rc != 0:
        raise MemoryError("out of memory in a deviation kernel")


def face_stats(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longest edge, first-edge length and area of every face (float64 ``V``, int64 ``F``, contiguous)."""
    m = F.shape[0]
    longest, first, area = np.empty(m), np.empty(m), np.empty(m)
    _face_stats_k(V, F, m, longest, first, area)
    return longest, first, area


def _spacing_for_budget(longest, budget):
    """Smallest spacing (to 2 %) whose lattice stays within ``budget`` samples beyond the corners."""
    h = _spacing_k(np.ascontiguousarray(longest, dtype=np.float64), longest.shape[0], float(budget))
    if h == -1.0:
        raise MemoryError("out of memory in a deviation kernel")
    return h


def _quadrature(F, n, dist_v, owner, dist_l, area):
    """Sums over faces of (mean distance over the face's lattice) x area, of area, and the plain mean."""
    out = np.empty(3)
    _quadrature_k(F, F.shape[0], n, dist_v, owner, owner.shape[0], dist_l, area, out)
    return out[0], out[1], out[2]


def _triangle_boxes(V, F):
    """Per-triangle boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)`` and the box of them all."""
    tb = np.empty((F.shape[0], 6))
    lohi = np.empty(6)
    _boxes_k(V, F, F.shape[0], tb, lohi)
    return tb, lohi[:3].copy(), lohi[3:].copy()


def _item_count(TB, origin, cell, dims):
    """Number of (cell, triangle) entries :func:`_grid_build` would make."""
    return int(_item_count_k(TB, TB.shape[0], np.ascontiguousarray(origin, dtype=np.float64), float(cell),
                             np.ascontiguousarray(dims, dtype=np.int64)))


def _grid_build(TB, origin, cell, dims):
    """Counting sort of triangles into every cell their (slightly grown) box touches.

    Returns the dense block map (block -> slot, 0 = empty), bucket starts and triangle ids.
    """
    origin = np.ascontiguousarray(origin, dtype=np.float64)
    dims = np.ascontiguousarray(dims, dtype=np.int64)
    m = TB.shape[0]
    nblocks = int(np.prod((dims + 3) >> 2))
    blockmap = np.zeros(nblocks, dtype=np.int32)
    count = np.empty(m + 1, dtype=np.int64)
    nslot = int(_grid_blocks_k(TB, m, origin, float(cell), dims, blockmap, count))
    nb = nslot << 6
    start = np.zeros(nb + 1, dtype=np.int64)
    items = np.empty(int(count[m]), dtype=np.int32)
    _ok(_grid_fill_k(TB, m, origin, float(cell), dims, blockmap, count, nb, start, items))
    return blockmap, start, items


def _grid_nearest(P, V, F, TB, origin, cell, dims, blockmap, start, items, max_cells=_MAX_CELLS, nchunk=_CHUNKS):
    """Squared distance from each point to its nearest triangle, and whether it is final
    (see ``dev_grid_nearest``; unfinished points carry an attained bound or inf)."""
    n = P.shape[0]
    out = np.empty(n)
    ok = np.empty(n, dtype=np.uint8)
    origin = np.ascontiguousarray(origin, dtype=np.float64)
    dims = np.ascontiguousarray(dims, dtype=np.int64)

    nt = max(1, min(threads(), int(nchunk)))

    def run(s, e):  # threads s..e-1 of nt, each taking every nt-th chunk
        for first in range(s, e):
            _grid_nearest_k(P, n, V, F, TB, origin, float(cell), dims, blockmap, start, items, int(max_cells),
                            int(nchunk), first, nt, out, ok)

    parallel(run, nt, chunks=nt)
    return out, ok.view(bool)


def _bvh_nearest(P, V, F, NB, logp, leaf, best0):
    """Squared distance from each point to the nearest triangle of a TriangleBVH (branch and
    bound from ``best0``, an attained squared distance per point, or inf)."""
    P = np.ascontiguousarray(P, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    NB = np.ascontiguousarray(NB, dtype=np.float64)
    best0 = np.ascontiguousarray(best0, dtype=np.float64)
    out = np.empty(P.shape[0])

    def run(a, b):
        _bvh_nearest_k(P, V, F, F.shape[0], NB, int(logp), int(leaf), best0, a, b, out)

    parallel(run, P.shape[0], min_items=64)
    return out


def _morton_frame(V):
    """Origin and inverse cell size of a 1024^3 grid over the finite vertices."""
    lo = np.empty(3)
    inv = _morton_frame_k(V, V.shape[0], lo)
    return lo, inv


def _morton_keys(X, lo, inv_cell):
    """30-bit Morton code of each row's cell (1024 cells per axis; non-finite rows get 0)."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    keys = np.empty(X.shape[0], dtype=np.int64)
    _morton_keys_k(X, X.shape[0], lo, float(inv_cell), keys)
    return keys


def _radix_argsort(keys):
    """Stable argsort of 30-bit keys."""
    idx = np.empty(keys.shape[0], dtype=np.int64)
    _ok(_radix_argsort_k(keys, keys.shape[0], idx))
    return idx


def _renumber(V, F, perm, lo, inv_cell):
    """Vertices in ``perm`` order, faces renumbered and sorted by the Morton code of their centroid."""
    V2 = np.empty((V.shape[0], 3))
    F3 = np.empty((F.shape[0], 3), dtype=np.int64)
    _ok(_renumber_k(V, V.shape[0], F, F.shape[0], perm, lo, float(inv_cell), V2, F3))
    return V2, F3
