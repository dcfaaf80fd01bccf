"""Two-sided surface deviation between two meshes (e.g. final vs raw marching cubes).

The distance from a point to a mesh is exact (closest point on each candidate
triangle, candidates found by branch-and-bound over a triangle BVH), so the
only approximation is *where* the distance is sampled. Why the sampling can
be trusted:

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
Cost: 3.8-5.6 s of CPU for a 1.1 M-face raw surface against a smoothed or
10 %-decimated copy (2.2 M samples, both trees), run on two cores. numba is
imported at module level: the pipeline imports this module only when asked
for deviation. (trimesh.proximity was not an option: it needs rtree, which is
not installed.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from numba import njit, prange

from ..model import Mesh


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
                      max_samples: int = 500_000) -> tuple[float, float]:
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

    Returns
    -------
    max_mm : float
        Largest distance from either surface to the other (underestimates the
        Hausdorff distance by at most the covering radius, see module docs).
    mean_mm : float
        Mean of the two area-weighted one-sided mean distances.
    """
    d = deviation_details(mesh_a, mesh_b, samples_per_mm2=samples_per_mm2, max_samples=max_samples)
    return d.max_mm, d.mean_mm


def deviation_details(mesh_a: Mesh, mesh_b: Mesh, *, samples_per_mm2: float | None = None,
                      max_samples: int = 500_000) -> Deviation:
    """:func:`surface_deviation` with both directions and the sampling bound."""
    if mesh_a.is_empty or mesh_b.is_empty:
        raise ValueError("surface deviation needs two non-empty meshes")
    va, fa = _finite(mesh_a)
    vb, fb = _finite(mesh_b)
    if samples_per_mm2 is not None:
        if not samples_per_mm2 > 0:
            raise ValueError(f"samples_per_mm2 must be positive, got {samples_per_mm2}")
        h = 1.0 / np.sqrt(samples_per_mm2)
    else:
        h = 0.5 * min(_median_edge(va, fa), _median_edge(vb, fb))
    ea, eb = _longest_edges(va, fa), _longest_edges(vb, fb)
    h = max(h, _spacing_for_budget(ea, max_samples), _spacing_for_budget(eb, max_samples))
    max_ab, mean_ab, n_ab = _one_sided(va, fa, ea, vb, fb, h)
    max_ba, mean_ba, n_ba = _one_sided(vb, fb, eb, va, fa, h)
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
    """Exact unsigned distance from each point to the triangle mesh (mm)."""
    from ..selfintersect import LEAF, TriangleBVH

    bvh = TriangleBVH(vertices, faces)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return _nearest_kernel(pts, np.ascontiguousarray(vertices, dtype=np.float64), bvh.faces, bvh.node_box,
                           bvh.log2_leaves, LEAF)


# --------------------------------------------------------------------------


def _finite(mesh: Mesh):
    v, f = mesh.vertices, mesh.faces
    ok = np.all(np.isfinite(v), axis=1)
    if not ok.all():
        f = f[np.all(ok[f], axis=1)]
        if f.size == 0:
            raise ValueError("mesh has no face with finite coordinates")
    return v, f


def _longest_edges(v, f) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e = np.stack([np.einsum("ij,ij->i", b - a, b - a), np.einsum("ij,ij->i", c - b, c - b),
                  np.einsum("ij,ij->i", a - c, a - c)], 1)
    return np.sqrt(e.max(axis=1))


def _median_edge(v, f) -> float:
    e = v[f[:, 1]] - v[f[:, 0]]
    med = float(np.median(np.sqrt(np.einsum("ij,ij->i", e, e))))
    return med if med > 0 else 1.0


def _divisions(longest: np.ndarray, h: float) -> np.ndarray:
    return np.maximum(1, np.ceil(longest / h)).astype(np.int64)


def _lattice_count(n: np.ndarray) -> int:
    """Lattice samples beyond the three corners, summed over faces."""
    return int(((n + 1) * (n + 2) // 2 - 3).sum())


def _spacing_for_budget(longest: np.ndarray, budget: int) -> float:
    """Smallest spacing (to 2 %) whose lattice stays within ``budget`` samples."""
    lo, hi = 1e-6, float(longest.max()) + 1e-6  # at hi: n = 1 everywhere, no lattice samples
    if _lattice_count(_divisions(longest, lo)) <= budget:
        return lo
    while hi / lo > 1.02:
        mid = np.sqrt(lo * hi)
        if _lattice_count(_divisions(longest, mid)) <= budget:
            hi = mid
        else:
            lo = mid
    return hi


def _one_sided(vs, fs, longest, vt, ft, h):
    """(max, area-weighted mean, samples) of distances from surface s to surface t."""
    from ..selfintersect import LEAF, TriangleBVH

    bvh = TriangleBVH(vt, ft)
    vt = np.ascontiguousarray(vt, dtype=np.float64)
    used = np.unique(fs)
    dist_v = np.zeros(vs.shape[0])
    dist_v[used] = _nearest_kernel(np.ascontiguousarray(vs[used]), vt, bvh.faces, bvh.node_box, bvh.log2_leaves,
                                   LEAF)
    n = _divisions(longest, h)
    pts, owner = _lattice_points(vs, fs, n)
    dist_l = _nearest_kernel(pts, vt, bvh.faces, bvh.node_box, bvh.log2_leaves, LEAF) if len(pts) else np.zeros(0)
    # Per-face equal-weight quadrature over the full lattice (corners included).
    per_face = dist_v[fs].sum(axis=1) + np.bincount(owner, weights=dist_l, minlength=fs.shape[0])
    per_face /= (n + 1) * (n + 2) // 2
    a = vs[fs[:, 1]] - vs[fs[:, 0]]
    b = vs[fs[:, 2]] - vs[fs[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(a, b), axis=1)
    mean = float((per_face * area).sum() / area.sum()) if area.sum() > 0 else float(per_face.mean())
    dmax = float(max(dist_v[used].max(), dist_l.max() if dist_l.size else 0.0))
    return dmax, mean, int(used.size + pts.shape[0])


def _lattice_points(v, f, n):
    """Barycentric lattice points (i/n, j/n) of each face, corners excluded; with owning face."""
    multi = np.flatnonzero(n > 1)
    if multi.size == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return _lattice_kernel(np.ascontiguousarray(v), np.ascontiguousarray(f[multi]), n[multi], multi)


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


@njit(cache=True, parallel=True)
def _nearest_kernel(P, V, F, NB, logp, leaf):
    """Exact distance from each point to the nearest triangle: depth-first
    branch-and-bound, nearer child first, pruning boxes farther than the best."""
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
            best = np.inf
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
            out[i] = np.sqrt(best)
    return out

