"""Planar sections of meshes and masks: the closed contours where they meet slice planes.

* :func:`mesh_plane_contours`: the plane-mesh intersection per plane. A vertex
  exactly on a plane counts as above it (symbolic perturbation), so every
  crossed triangle gives one segment between two of its edges, and segments
  chain through shared edges into closed loops - for a closed 2-manifold
  mesh, exactly. Segments follow the mesh winding, so outer boundaries run
  counter-clockwise about the plane normal and holes clockwise. Open
  fragments (a mesh that is not closed) are counted and dropped.
* :func:`mask_slice_contours`: marching squares (``skimage.measure.find_contours``
  at 0.5 on the padded slice) around a 2-D mask's voxels. The polygons pass
  between voxel centres (their vertices are at half-voxel positions), so
  rasterising them back with the even-odd rule at voxel centres gives the
  same voxels.

Either gives non-crossing contours whose even-odd reading is the section;
:mod:`mcube.mesh.polygons` turns them into outlines with holes.
"""
from __future__ import annotations

import numpy as np


def mesh_plane_contours(vertices: np.ndarray, faces: np.ndarray, normal: np.ndarray, heights: np.ndarray):
    """Closed polygons where a mesh crosses planes ``x . normal = h``.

    Parameters
    ----------
    vertices : ndarray (N, 3)
    faces : ndarray (M, 3)
        Consistently wound (outward, counter-clockwise).
    normal : ndarray (3,)
        Unit normal shared by the planes.
    heights : ndarray (K,)
        Plane offsets, increasing.

    Returns
    -------
    loops : dict[int, list[ndarray]]
        Plane index -> closed polygons, each (P, 3) without the closing
        repeat, counter-clockwise about ``normal`` for outer boundaries.
    n_open : int
        Chains that did not close (open or non-manifold mesh), dropped.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    h = np.asarray(heights, dtype=np.float64)
    if f.size == 0 or h.size == 0:
        return {}, 0
    d = v @ np.asarray(normal, dtype=np.float64)
    df = d[f]
    # Plane k crosses a face when some vertex is below it and some at/above: dmin < h_k <= dmax.
    first = np.searchsorted(h, df.min(axis=1), side="right")
    last = np.searchsorted(h, df.max(axis=1), side="right")
    count = last - first
    face = np.repeat(np.arange(f.shape[0]), count)
    if face.size == 0:
        return {}, 0
    plane = first[face] + (np.arange(face.size) - np.repeat(np.cumsum(count) - count, count))
    above = df[face] >= h[plane][:, None]
    n_above = above.sum(axis=1)
    # The lone vertex (alone on its side) and its two neighbours in winding order.
    lone = np.where(n_above == 1, np.argmax(above, axis=1), np.argmin(above, axis=1))
    fv = f[face]
    rows = np.arange(face.size)
    a = fv[rows, lone]
    b = fv[rows, (lone + 1) % 3]
    c = fv[rows, (lone + 2) % 3]
    # Lone vertex above: the cut runs from edge ab to edge ca along n x (face normal).
    up = n_above == 1
    s_from = np.where(up, _edge_key(plane, a, b, v.shape[0]), _edge_key(plane, c, a, v.shape[0]))
    s_to = np.where(up, _edge_key(plane, c, a, v.shape[0]), _edge_key(plane, a, b, v.shape[0]))
    keys, inv = np.unique(np.concatenate([s_from, s_to]), return_inverse=True)
    start, end = inv[: face.size], inv[face.size:]
    points, point_plane = _edge_points(keys, v, d, h)
    succ = np.full(keys.size, -1, dtype=np.int64)
    succ[start] = end
    loops, n_open = _chain(succ, np.bincount(start, minlength=keys.size), np.bincount(end, minlength=keys.size))
    out: dict[int, list[np.ndarray]] = {}
    for loop in loops:
        poly = clean_polygon(points[loop])
        if poly is not None:
            out.setdefault(int(point_plane[loop[0]]), []).append(poly)
    for k in list(out):
        out[k] = _drop_twins(out[k])
        if not out[k]:
            del out[k]
    return out, n_open


def _drop_twins(polys: list[np.ndarray]) -> list[np.ndarray]:
    """Remove pairs of loops made of the same points (a plane touching the mesh along a ring).

    Cut just below a ring of vertices lying in the plane (the top of a torus,
    the lid of a box), the surface gives an infinitely thin band: two loops
    through the same points with opposite orientation. Even-odd readers
    cancel them anyway; others would fill the disc.
    """
    if len(polys) < 2:
        return polys
    keys = [frozenset(map(tuple, np.round(p, 6).tolist())) for p in polys]
    drop: set[int] = set()
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            if i not in drop and j not in drop and len(keys[i]) == len(keys[j]) and keys[i] == keys[j]:
                drop.update((i, j))
    return [p for i, p in enumerate(polys) if i not in drop]


def _edge_key(plane: np.ndarray, p: np.ndarray, q: np.ndarray, n: int) -> np.ndarray:
    """One id per (plane, undirected edge): both faces of an edge name its crossing alike."""
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    return (plane.astype(np.int64) * n + lo) * n + hi


def _edge_points(keys: np.ndarray, v: np.ndarray, d: np.ndarray, h: np.ndarray):
    n = v.shape[0]
    plane = keys // (n * n)
    lo = (keys // n) % n
    hi = keys % n
    # Interpolated from the (lo, hi) order, so both faces get bit-identical points.
    t = (h[plane] - d[lo]) / (d[hi] - d[lo])
    return v[lo] + t[:, None] * (v[hi] - v[lo]), plane


def _chain(succ: np.ndarray, n_out: np.ndarray, n_in: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Cycles of the successor map; chains that end or branch are counted, not returned."""
    bad = (n_out != 1) | (n_in != 1)
    seen = np.zeros(succ.size, dtype=bool)
    succ_l = succ.tolist()
    loops, n_open = [], 0
    for s in range(succ.size):
        if seen[s]:
            continue
        path = [s]
        seen[s] = True
        nxt = succ_l[s]
        while nxt >= 0 and not seen[nxt]:
            seen[nxt] = True
            path.append(nxt)
            nxt = succ_l[nxt]
        idx = np.asarray(path, dtype=np.int64)
        if nxt == s and not bad[idx].any():
            loops.append(idx)
        else:
            n_open += 1
    return loops, n_open


def clean_polygon(p: np.ndarray, tol: float = 1e-7) -> np.ndarray | None:
    """Drop repeated points (a vertex on the plane yields one per edge); None if degenerate."""
    step = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1)
    p = p[step > tol]
    if p.shape[0] < 3:
        return None
    centred = p - p.mean(axis=0)
    area2 = np.linalg.norm(np.cross(centred, np.roll(centred, -1, axis=0)).sum(axis=0))
    return p if area2 > 1e-9 else None


# --------------------------------------------------------------- mask -> contours
def mask_slice_contours(mask2d: np.ndarray) -> list[np.ndarray]:
    """Closed marching-squares polygons (P, 2) of (i, j) indices around a 2-D mask's voxels."""
    from skimage.measure import find_contours

    m = np.asarray(mask2d).astype(np.float32)
    out = []
    for c in find_contours(np.pad(m, 1), 0.5):
        c = c[:-1] if c.shape[0] > 1 and np.allclose(c[0], c[-1]) else c
        if c.shape[0] >= 3:
            out.append(c - 1.0)
    return out


