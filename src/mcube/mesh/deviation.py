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
:data:`_RINGS` rings of cells when that cell is empty) -- and then visits
exactly the cells within that distance, skipping cells and triangle boxes
farther than the best so far. Every triangle nearer than the start distance
has a point, and hence a binned cell, inside that range, so the result is
exact (tested bit-identical to the BVH on the CT bone). A point whose range
would exceed :data:`_MAX_CELLS` cells (far from the surface: an arbitrary
query point, a removed shell) goes to the BVH branch-and-bound, starting
from the bound already found.

Both meshes are first renumbered in Morton order (marching-cubes output is
not spatially coherent), so consecutive samples are neighbours and the
triangles they read are in cache. Measured on the CT bone surface (424 k
decimated vs 848 k raw faces, 1.39 M samples), old and new in one process on
a loaded 2-core machine: 3.1-3.9x faster than the BVH-only search, with
bit-identical maxima and means equal to 2e-14. Only the search kernel is
``parallel=True``: loading a cached parallel kernel costs 0.05-0.2 s per
process (measured), more than the serial O(M) passes take. numba is imported
at module level: the pipeline imports this module only when asked for
deviation.
(trimesh.proximity was not an option: it needs rtree, which is not
installed.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._numba import njit, prange

from ..model import Mesh
from .topology import all_corners, finite_rows

#: A query whose search range spans more grid cells than this goes to the BVH.
_MAX_CELLS = 512
#: Cap on the dense block map (int32 per 4x4x4 cells; 4 M = 16 MB).
_MAX_BLOCKS = 4_000_000
#: Cap on grid entries per triangle (measured 2-4 on marching-cubes surfaces).
_MAX_ITEMS_PER_TRI = 16
#: Longest own-cell list sorted by box distance first (longer ones are scanned plainly).
_SCRATCH = 256
#: Rings of cells searched for a start bound when the previous point's is poor.
_RINGS = 2
#: Grid cell edge as a multiple of the target's mean longest triangle edge.
_CELL_FACTOR = 1.0
#: Chunks of consecutive query points per parallel task (each chunk carries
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
        self.longest, self.first_edge, self.area = _face_stats(self.v, self.f)
        self.grid = _Grid(self.v, self.f, self.longest)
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
    out[order] = _Grid(v, f, _face_stats(v, f)[0]).distances(np.ascontiguousarray(pts[order]))
    return out


# --------------------------------------------------------------------------


class _Grid:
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
                               self.blockmap, self.start, self.items, _MAX_CELLS, _CHUNKS)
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
    pts, owner = _lattice_points(vs, fs, n)
    dist_l = grid_t.distances(pts)
    weighted, total, plain = _quadrature(fs, n, dist_v, owner, dist_l, area)
    # Per-face equal-weight quadrature over the full lattice (corners included).
    mean = weighted / total if total > 0 else plain
    dmax = float(max(dist_v[used].max(), dist_l.max() if dist_l.size else 0.0))
    return dmax, float(mean), int(used.size + pts.shape[0])


def _lattice_points(v, f, n):
    """Barycentric lattice points (i/n, j/n) of each face, corners excluded; with owning face."""
    multi = np.flatnonzero(n > 1)
    if multi.size == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return _lattice_kernel(v, np.ascontiguousarray(f[multi]), n[multi], multi)


# --------------------------------------------------------------------------
# numba kernels (compiled on first use, cached on disk; one signature each:
# float64 coordinates, int64 faces)
# --------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _face_stats(V, F):
    """Longest edge, first-edge length and area of every face."""
    m = F.shape[0]
    longest = np.empty(m)
    first = np.empty(m)
    area = np.empty(m)
    for t in range(m):
        a, b, c = F[t, 0], F[t, 1], F[t, 2]
        ux, uy, uz = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
        wx, wy, wz = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
        sx, sy, sz = V[c, 0] - V[b, 0], V[c, 1] - V[b, 1], V[c, 2] - V[b, 2]
        e0 = ux * ux + uy * uy + uz * uz
        e1 = sx * sx + sy * sy + sz * sz
        e2 = wx * wx + wy * wy + wz * wz
        longest[t] = np.sqrt(max(e0, e1, e2))
        first[t] = np.sqrt(e0)
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        area[t] = 0.5 * np.sqrt(nx * nx + ny * ny + nz * nz)
    return longest, first, area


@njit(cache=True)
def _over_budget(longest, h, budget):
    """Whether the lattice at spacing ``h`` has more than ``budget`` samples beyond the corners."""
    total = 0.0  # float: exact below 2^53, and cannot wrap at absurd spacings
    for t in range(longest.shape[0]):
        n = max(1.0, np.ceil(longest[t] / h))
        total += (n + 1.0) * (n + 2.0) / 2.0 - 3.0
        if total > budget:
            return True
    return False


@njit(cache=True)
def _spacing_for_budget(longest, budget):
    """Smallest spacing (to 2 %) whose lattice stays within ``budget`` samples."""
    lo = 1e-6
    hi = longest.max() + 1e-6  # at hi: n = 1 everywhere, no lattice samples
    if not _over_budget(longest, lo, budget):
        return lo
    cand = longest
    while hi / lo > 1.02:
        mid = np.sqrt(lo * hi)
        if not _over_budget(cand, mid, budget):
            hi = mid
        else:
            lo = mid
            # Faces no longer than lo have one division at every spacing >= lo.
            cand = cand[cand > lo]
    return hi


@njit(cache=True)
def _lattice_kernel(v, f, n, face_ids):
    """Lattice points of faces ``f`` with ``n`` divisions each (see :func:`_lattice_points`)."""
    total = 0
    for t in range(f.shape[0]):
        total += (n[t] + 1) * (n[t] + 2) // 2 - 3
    pts = np.empty((total, 3))
    owner = np.empty(total, dtype=np.int64)
    k = 0
    for t in range(f.shape[0]):
        nt = n[t]
        a, b, c = f[t, 0], f[t, 1], f[t, 2]
        for i in range(nt + 1):
            for j in range(nt + 1 - i):
                if (i == 0 and j == 0) or i == nt or j == nt:
                    continue  # the corners are the vertices, sampled once each
                u = i / nt
                w = j / nt
                for q in range(3):
                    pts[k, q] = (1.0 - u - w) * v[a, q] + u * v[b, q] + w * v[c, q]
                owner[k] = face_ids[t]
                k += 1
    return pts, owner


@njit(cache=True)
def _quadrature(F, n, dist_v, owner, dist_l, area):
    """Sums over faces of (mean distance over the face's lattice) x area, of area, and the plain mean.

    ``owner`` is sorted (lattice points are generated face by face).
    """
    m = F.shape[0]
    weighted = 0.0
    total = 0.0
    plain = 0.0
    k = 0
    for t in range(m):
        s = dist_v[F[t, 0]] + dist_v[F[t, 1]] + dist_v[F[t, 2]]
        while k < owner.shape[0] and owner[k] == t:
            s += dist_l[k]
            k += 1
        s /= (n[t] + 1) * (n[t] + 2) // 2
        weighted += s * area[t]
        total += area[t]
        plain += s
    return weighted, total, plain / m


@njit(cache=True, nogil=True)
def _triangle_boxes(V, F):
    """Per-triangle boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)`` and the box of them all."""
    m = F.shape[0]
    tb = np.empty((m, 6))
    nchunk = 16
    step = (m + nchunk - 1) // nchunk
    part = np.empty((nchunk, 6))
    for ci in range(nchunk):
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for t in range(ci * step, min((ci + 1) * step, m)):
            for k in range(3):
                a = V[F[t, 0], k]
                b = V[F[t, 1], k]
                c = V[F[t, 2], k]
                tb[t, k] = min(a, b, c)
                tb[t, k + 3] = max(a, b, c)
            lo0 = min(lo0, tb[t, 0])
            lo1 = min(lo1, tb[t, 1])
            lo2 = min(lo2, tb[t, 2])
            hi0 = max(hi0, tb[t, 3])
            hi1 = max(hi1, tb[t, 4])
            hi2 = max(hi2, tb[t, 5])
        part[ci, 0] = lo0
        part[ci, 1] = lo1
        part[ci, 2] = lo2
        part[ci, 3] = hi0
        part[ci, 4] = hi1
        part[ci, 5] = hi2
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = part[:, k].min()
        hi[k] = part[:, k + 3].max()
    return tb, lo, hi


@njit(cache=True, inline="always")
def _cell_index(x, o, cell, dim):
    i = np.floor((x - o) / cell)
    if not i > 0.0:  # also NaN: an index must never leave the grid
        return 0
    if i > dim - 1:
        return dim - 1
    return int(i)


@njit(cache=True, inline="always")
def _block_key(ix, iy, iz, dims):
    return ((ix >> 2) * ((dims[1] + 3) >> 2) + (iy >> 2)) * ((dims[2] + 3) >> 2) + (iz >> 2)


@njit(cache=True, inline="always")
def _bucket(ix, iy, iz, dims, blockmap):
    """Bucket of cell (ix, iy, iz): the 64 cells of a 4x4x4 block are contiguous.

    Keeping neighbouring cells' lists next to each other in memory matters:
    hashing single cells cost a cache miss per visited cell. Empty blocks map
    to block 0, whose buckets are all empty.
    """
    return (np.int64(blockmap[_block_key(ix, iy, iz, dims)]) << 6) | ((ix & 3) << 4) | ((iy & 3) << 2) | (iz & 3)


@njit(cache=True, inline="always")
def _cell_range(TB, t, origin, cell, dims, eps):
    """Cells ``x0, x1, y0, y1, z0, z1`` (inclusive) touched by triangle ``t``'s box grown by ``eps``."""
    x0 = _cell_index(TB[t, 0] - eps, origin[0], cell, dims[0])
    x1 = _cell_index(TB[t, 3] + eps, origin[0], cell, dims[0])
    y0 = _cell_index(TB[t, 1] - eps, origin[1], cell, dims[1])
    y1 = _cell_index(TB[t, 4] + eps, origin[1], cell, dims[1])
    z0 = _cell_index(TB[t, 2] - eps, origin[2], cell, dims[2])
    z1 = _cell_index(TB[t, 5] + eps, origin[2], cell, dims[2])
    return x0, x1, y0, y1, z0, z1


@njit(cache=True, nogil=True)
def _item_count(TB, origin, cell, dims):
    """Number of (cell, triangle) entries :func:`_grid_build` would make."""
    eps = 1e-9 * cell
    total = 0
    for t in range(TB.shape[0]):
        x0, x1, y0, y1, z0, z1 = _cell_range(TB, t, origin, cell, dims, eps)
        total += (x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1)
    return total


@njit(cache=True, nogil=True)
def _grid_build(TB, origin, cell, dims):
    """Counting sort of triangles into every cell their (slightly grown) box touches.

    Boxes grow by ``1e-9`` cells so that rounding in the cell arithmetic can
    only add a triangle to a cell, never lose it. Returns the dense block map
    (block -> slot, 0 = empty), bucket starts and triangle ids.
    """
    m = TB.shape[0]
    eps = 1e-9 * cell
    nblocks = ((dims[0] + 3) >> 2) * ((dims[1] + 3) >> 2) * ((dims[2] + 3) >> 2)
    blockmap = np.zeros(nblocks, dtype=np.int32)
    count = np.empty(m + 1, dtype=np.int64)
    count[0] = 0
    for t in range(m):  # items per triangle; mark the blocks touched
        x0, x1, y0, y1, z0, z1 = _cell_range(TB, t, origin, cell, dims, eps)
        count[t + 1] = (x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1)
        for bx in range(x0 >> 2, (x1 >> 2) + 1):
            for by in range(y0 >> 2, (y1 >> 2) + 1):
                for bz in range(z0 >> 2, (z1 >> 2) + 1):
                    blockmap[_block_key(bx << 2, by << 2, bz << 2, dims)] = 1
    nslot = 1
    for k in range(nblocks):
        if blockmap[k]:
            blockmap[k] = nslot
            nslot += 1
    for t in range(m):
        count[t + 1] += count[t]
    ib = np.empty(count[m], dtype=np.int64)
    for t in range(m):
        x0, x1, y0, y1, z0, z1 = _cell_range(TB, t, origin, cell, dims, eps)
        k = count[t]
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                for iz in range(z0, z1 + 1):
                    ib[k] = _bucket(ix, iy, iz, dims, blockmap)
                    k += 1
    nb = nslot << 6
    start = np.zeros(nb + 1, dtype=np.int64)
    for k in range(ib.shape[0]):
        start[ib[k] + 1] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    items = np.empty(ib.shape[0], dtype=np.int32)
    pos = start[:-1].copy()
    for t in range(m):
        for k in range(count[t], count[t + 1]):
            b = ib[k]
            items[pos[b]] = t
            pos[b] += 1
    return blockmap, start, items


@njit(cache=True, inline="always")
def _spread10(x):
    """Bits of a 10-bit integer moved to every third position (Morton interleave)."""
    x &= 0x3FF
    x = (x | (x << 16)) & 0x30000FF
    x = (x | (x << 8)) & 0x300F00F
    x = (x | (x << 4)) & 0x30C30C3
    x = (x | (x << 2)) & 0x9249249
    return x


@njit(cache=True, nogil=True)
def _morton_frame(V):
    """Origin and inverse cell size of a 1024^3 grid over the finite vertices."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(V.shape[0]):
        x, y, z = V[i, 0], V[i, 1], V[i, 2]
        if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            lo[0] = min(lo[0], x)
            lo[1] = min(lo[1], y)
            lo[2] = min(lo[2], z)
            hi[0] = max(hi[0], x)
            hi[1] = max(hi[1], y)
            hi[2] = max(hi[2], z)
    if not lo[0] <= hi[0]:
        return np.zeros(3), 1.0
    extent = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2])
    return lo, (1023.0 / extent if extent > 0 else 1.0)


@njit(cache=True, nogil=True)
def _morton_keys(X, lo, inv_cell):
    """30-bit Morton code of each row's cell (1024 cells per axis; non-finite rows get 0)."""
    n = X.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = 0
        for a in range(3):
            x = (X[i, a] - lo[a]) * inv_cell
            c = 0
            if x > 0.0:  # also False for NaN
                c = 1023 if x >= 1023.0 else int(x)
            k |= _spread10(c) << a
        keys[i] = k
    return keys


@njit(cache=True, nogil=True)
def _radix_argsort(keys):
    """Stable argsort of 30-bit keys: three counting-sort passes of 10 bits, keys carried along."""
    n = keys.shape[0]
    idx = np.arange(n)
    key = keys.copy()
    idx2 = np.empty(n, dtype=np.int64)
    key2 = np.empty(n, dtype=np.int64)
    for shift in (0, 10, 20):
        count = np.zeros(1025, dtype=np.int64)
        for i in range(n):
            count[((key[i] >> shift) & 0x3FF) + 1] += 1
        for d in range(1024):
            count[d + 1] += count[d]
        for i in range(n):
            d = (key[i] >> shift) & 0x3FF
            c = count[d]
            idx2[c] = idx[i]
            key2[c] = key[i]
            count[d] = c + 1
        idx, idx2 = idx2, idx
        key, key2 = key2, key
    return idx


@njit(cache=True, nogil=True)
def _renumber(V, F, perm, lo, inv_cell):
    """Vertices in ``perm`` order, faces renumbered and sorted by the Morton code of their centroid."""
    n = V.shape[0]
    m = F.shape[0]
    new = np.empty(n, dtype=np.int64)
    V2 = np.empty((n, 3))
    for i in range(n):
        new[perm[i]] = i
        V2[i, 0] = V[perm[i], 0]
        V2[i, 1] = V[perm[i], 1]
        V2[i, 2] = V[perm[i], 2]
    F2 = np.empty((m, 3), dtype=np.int64)
    C = np.empty((m, 3))
    for t in range(m):
        a, b, c = new[F[t, 0]], new[F[t, 1]], new[F[t, 2]]
        F2[t, 0] = a
        F2[t, 1] = b
        F2[t, 2] = c
        for k in range(3):
            C[t, k] = (V2[a, k] + V2[b, k] + V2[c, k]) / 3.0
    order = _radix_argsort(_morton_keys(C, lo, inv_cell))
    F3 = np.empty((m, 3), dtype=np.int64)
    for t in range(m):
        F3[t, 0] = F2[order[t], 0]
        F3[t, 1] = F2[order[t], 1]
        F3[t, 2] = F2[order[t], 2]
    return V2, F3


@njit(cache=True, inline="always")
def _closest_sq(px, py, pz, V, a, b, c):
    """Squared distance from p to triangle abc (Ericson, Real-Time Collision Detection 5.1.5)."""
    ax, ay, az = V[a, 0], V[a, 1], V[a, 2]
    abx, aby, abz = V[b, 0] - ax, V[b, 1] - ay, V[b, 2] - az
    acx, acy, acz = V[c, 0] - ax, V[c, 1] - ay, V[c, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - V[b, 0], py - V[b, 1], pz - V[b, 2]
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - V[c, 0], py - V[c, 1], pz - V[c, 2]
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = V[b, 0], V[b, 1], V[b, 2]
        elif d6 >= 0.0 and d5 <= d6:
            qx, qy, qz = V[c, 0], V[c, 1], V[c, 2]
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            t = d1 / (d1 - d3)
            qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            t = d2 / (d2 - d6)
            qx, qy, qz = ax + t * acx, ay + t * acy, az + t * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx = V[b, 0] + t * (V[c, 0] - V[b, 0])
            qy = V[b, 1] + t * (V[c, 1] - V[b, 1])
            qz = V[b, 2] + t * (V[c, 2] - V[b, 2])
        else:
            denom = va + vb + vc
            if denom > 0.0:
                s = vb / denom
                t = vc / denom
            else:  # degenerate face: fall back to its first corner
                s = 0.0
                t = 0.0
            qx, qy, qz = ax + s * abx + t * acx, ay + s * aby + t * acy, az + s * abz + t * acz
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, inline="always")
def _box_sq(px, py, pz, NB, n):
    dx = max(NB[n, 0] - px, 0.0, px - NB[n, 3])
    dy = max(NB[n, 1] - py, 0.0, py - NB[n, 4])
    dz = max(NB[n, 2] - pz, 0.0, pz - NB[n, 5])
    return dx * dx + dy * dy + dz * dz



@njit(cache=True, inline="always")
def _scan_bucket(px, py, pz, V, F, TB, items, s, e, best, bt):
    """Nearest of the bucket's triangles if nearer than ``best`` (triangle boxes farther are skipped)."""
    for q in range(s, e):
        t = items[q]
        if _box_sq(px, py, pz, TB, t) < best:
            d = _closest_sq(px, py, pz, V, F[t, 0], F[t, 1], F[t, 2])
            if d < best:
                best = d
                bt = t
    return best, bt


@njit(cache=True, inline="always")
def _scan_own(px, py, pz, V, F, TB, items, s, e, best, bt, scratch):
    """:func:`_scan_bucket` for the point's own cell: nearest box first.

    The previous point's triangle is often a few triangles away, so a plain
    scan runs exact tests on most triangles it passes; testing the triangle
    with the nearest box first lets the box test reject the rest.
    """
    if e - s > scratch.shape[0]:
        return _scan_bucket(px, py, pz, V, F, TB, items, s, e, best, bt)
    qmin = -1
    dmin = best
    for q in range(s, e):
        d = _box_sq(px, py, pz, TB, items[q])
        scratch[q - s] = d
        if d < dmin:
            dmin = d
            qmin = q
    if qmin < 0:
        return best, bt
    t = items[qmin]
    d = _closest_sq(px, py, pz, V, F[t, 0], F[t, 1], F[t, 2])
    if d < best:
        best = d
        bt = t
    for q in range(s, e):
        if scratch[q - s] < best and q != qmin:
            t = items[q]
            d = _closest_sq(px, py, pz, V, F[t, 0], F[t, 1], F[t, 2])
            if d < best:
                best = d
                bt = t
    return best, bt


@njit(cache=True)
def _scan_ring(px, py, pz, V, F, TB, items, start, cx, cy, cz, k, origin, cell, dims, blockmap, best, bt):
    """Scan the cells at Chebyshev distance ``k`` from cell (cx, cy, cz) that are nearer than ``best``."""
    for ix in range(max(cx - k, 0), min(cx + k, dims[0] - 1) + 1):
        dx = max(origin[0] + ix * cell - px, 0.0, px - (origin[0] + (ix + 1) * cell))
        for iy in range(max(cy - k, 0), min(cy + k, dims[1] - 1) + 1):
            dy = max(origin[1] + iy * cell - py, 0.0, py - (origin[1] + (iy + 1) * cell))
            edge = abs(ix - cx) == k or abs(iy - cy) == k
            for iz in range(max(cz - k, 0), min(cz + k, dims[2] - 1) + 1):
                if not edge and abs(iz - cz) != k:
                    continue  # inside the ring
                dz = max(origin[2] + iz * cell - pz, 0.0, pz - (origin[2] + (iz + 1) * cell))
                if dx * dx + dy * dy + dz * dz >= best:
                    continue
                b = _bucket(ix, iy, iz, dims, blockmap)
                best, bt = _scan_bucket(px, py, pz, V, F, TB, items, start[b], start[b + 1], best, bt)
    return best, bt


@njit(cache=True, parallel=True)
def _grid_nearest(P, V, F, TB, origin, cell, dims, blockmap, start, items, max_cells, nchunk):
    """Squared distance from each point to its nearest triangle, and whether it is final.

    Start bound: the previous point's nearest triangle and the point's own
    cell; then every cell within the bound (see the module docs). Points whose
    range exceeds ``max_cells`` cells are returned unfinished with the best
    squared distance found (an attained upper bound, or inf).
    """
    n = P.shape[0]
    out = np.empty(n)
    ok = np.ones(n, dtype=np.bool_)
    eps = 1e-9 * cell
    ox, oy, oz = origin[0], origin[1], origin[2]
    step = (n + nchunk - 1) // nchunk
    for ci in prange(nchunk):
        prev = -1
        scratch = np.empty(_SCRATCH)
        for i in range(ci * step, min((ci + 1) * step, n)):
            px, py, pz = P[i, 0], P[i, 1], P[i, 2]
            if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
                out[i] = np.inf
                ok[i] = False
                continue
            best = np.inf
            bt = -1
            if prev >= 0:
                d = _closest_sq(px, py, pz, V, F[prev, 0], F[prev, 1], F[prev, 2])
                if d < best:  # False for the NaN of some degenerate faces
                    best = d
                    bt = prev
            cx = _cell_index(px, ox, cell, dims[0])
            cy = _cell_index(py, oy, cell, dims[1])
            cz = _cell_index(pz, oz, cell, dims[2])
            b = _bucket(cx, cy, cz, dims, blockmap)
            best, bt = _scan_own(px, py, pz, V, F, TB, items, start[b], start[b + 1], best, bt, scratch)
            # The previous point's triangle can be far (a jump to another
            # shell): look for a nearer start in the next rings of cells.
            for k in range(1, _RINGS + 1):
                if best <= (k * cell) ** 2:
                    break
                best, bt = _scan_ring(px, py, pz, V, F, TB, items, start, cx, cy, cz, k, origin, cell, dims, blockmap,
                                      best, bt)
            if bt < 0:  # nothing nearby to bound the search
                out[i] = np.inf
                ok[i] = False
                continue
            r = np.sqrt(best) + eps
            x0 = _cell_index(px - r, ox, cell, dims[0])
            x1 = _cell_index(px + r, ox, cell, dims[0])
            y0 = _cell_index(py - r, oy, cell, dims[1])
            y1 = _cell_index(py + r, oy, cell, dims[1])
            z0 = _cell_index(pz - r, oz, cell, dims[2])
            z1 = _cell_index(pz + r, oz, cell, dims[2])
            if (x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1) > max_cells:
                out[i] = best
                ok[i] = False
                prev = bt
                continue
            for ix in range(x0, x1 + 1):
                dx = max(ox + ix * cell - eps - px, 0.0, px - (ox + (ix + 1) * cell + eps))
                dx2 = dx * dx
                if dx2 >= best:
                    continue
                for iy in range(y0, y1 + 1):
                    dy = max(oy + iy * cell - eps - py, 0.0, py - (oy + (iy + 1) * cell + eps))
                    dxy2 = dx2 + dy * dy
                    if dxy2 >= best:
                        continue
                    for iz in range(z0, z1 + 1):
                        if ix == cx and iy == cy and iz == cz:
                            continue  # scanned first
                        dz = max(oz + iz * cell - eps - pz, 0.0, pz - (oz + (iz + 1) * cell + eps))
                        if dxy2 + dz * dz >= best:
                            continue
                        b = _bucket(ix, iy, iz, dims, blockmap)
                        best, bt = _scan_bucket(px, py, pz, V, F, TB, items, start[b], start[b + 1], best, bt)
            out[i] = best
            prev = bt
    return out, ok


@njit(cache=True, parallel=True)
def _bvh_nearest(P, V, F, NB, logp, leaf, best0):
    """Squared distance from each point to the nearest triangle: depth-first
    branch-and-bound over the BVH, nearer child first, pruning boxes farther
    than the best; ``best0`` is an attained squared distance to start from (or inf)."""
    n_pts = P.shape[0]
    m = F.shape[0]
    p2 = 1 << logp
    out = np.empty(n_pts)
    nchunk = 64
    step = (n_pts + nchunk - 1) // nchunk
    for ci in prange(nchunk):
        stack = np.empty(2 * logp + 4, dtype=np.int64)
        for i in range(ci * step, min((ci + 1) * step, n_pts)):
            px, py, pz = P[i, 0], P[i, 1], P[i, 2]
            best = best0[i]
            stack[0] = 1
            top = 1
            while top > 0:
                top -= 1
                node = stack[top]
                if _box_sq(px, py, pz, NB, node) >= best:
                    continue
                if node < p2:
                    l = 2 * node
                    r = l + 1
                    if _box_sq(px, py, pz, NB, l) <= _box_sq(px, py, pz, NB, r):
                        stack[top] = r
                        stack[top + 1] = l
                    else:
                        stack[top] = l
                        stack[top + 1] = r
                    top += 2
                    continue
                t0 = (node - p2) * leaf
                for t in range(t0, min(t0 + leaf, m)):
                    d = _closest_sq(px, py, pz, V, F[t, 0], F[t, 1], F[t, 2])
                    if d < best:
                        best = d
            out[i] = best
    return out
