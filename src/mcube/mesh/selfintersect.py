"""Triangle-triangle self-intersection detection for print-readiness checks.

manifold3d (checked, v3) exposes no self-intersection query (only ``status``
of an input mesh and ``min_gap`` between two solids), so this module does it
itself: a bounding volume hierarchy over triangle boxes as the broad phase,
and orientation-predicate tests as the narrow phase, both compiled with numba
(cached on disk; this module is imported only when a mesh is checked, so
``mcube --help`` never pays for numba).

What counts as an intersection
------------------------------
* Faces sharing no vertex: any contact of the closed triangles (crossing,
  touching, coplanar overlap).
* Faces sharing one vertex ``v``: any common point other than ``v`` (one
  pierces the other, or coplanar wedges overlap). Reduced exactly to "the edge
  opposite ``v`` in one face meets the other face", and not tested at all
  when ``v``'s fan provably lies flat (:func:`star_vertices`; the check
  passes it: 93 % of the vertices of a decimated CT surface).
* Faces sharing an edge: non-coplanar faces can only meet along that edge, so
  only a coplanar fold-over (both third vertices on the same side) counts.
* Faces sharing all three vertices are duplicates (``check`` reports them
  separately) and degenerate faces are skipped: both have no usable plane.
* Vertices at identical positions count as one vertex (welding, as slicers
  do), so an unwelded triangle soup is not reported as touching itself
  everywhere. Two faces that coincide only after welding are therefore
  duplicates, not intersections: :func:`mcube.mesh.check.check_mesh` welds first
  and reports them as duplicated faces.

Precision
---------
Everything is float64 on differences of the input coordinates, with two
tolerances relative to the pair's longest edge ``L``:

* a vertex within ``1e-9 L`` of a face's plane is *on* it. A segment with an
  end on the plane is then decided in 2-D in the plane's projection, where a
  point within ``1e-9 L`` of a line is on it and two segments each with both
  ends on the other's line are collinear (decided by overlap): the 3-D line
  test is degenerate for a segment lying nearly in the plane, and area-based
  2-D tolerances gave inconsistent signs for nearly collinear edges
  (measured: smoothed + decimated CT bones with long edges on one line to
  1e-10 mm, 2.5 mm apart, gave false pairs before these rules);
* a segment whose ends are strictly on opposite sides crosses the plane at an
  angle of at least ~``1e-9``, where the three line-through-face orientations
  are well conditioned; their signs use Shewchuk's static error bound
  (``orient3d`` errboundA), so a sign outside it is exact for the given
  floats and one inside counts as zero (contact).

So contacts closer than about ``1e-9 L`` may be reported as intersections,
and crossings deeper than that are found; it is not exact-arithmetic robust in
between. Tested against a linear-programming reference on random pairs.

Incremental use
---------------
``self_intersections(V, F, among=faces, bvh=bvh)`` returns exactly the pairs
of the full result that involve one of ``faces``, searching the tree from
those faces only (a guard re-checking what it touched). On the 848 k-face
CT surface the full search is ~5.5 M narrow-phase tests, three quarters of
them neighbours sharing one vertex; the BVH build is ~0.2 s of CPU.
"""
from __future__ import annotations

import numpy as np
from .._numba import njit, prange

#: Triangles per BVH leaf.
LEAF = 4
#: A vertex within this fraction of the pair's longest edge from a face's plane
#: is on the plane (below it, 3-D orientation tests are ill-conditioned); in
#: 2-D, a point that close to a line is on the line.
_REL_TOL = 1e-9
# Shewchuk's o3derrboundA = (7 + 56 eps) eps, eps = 2^-53, rounded up.
_O3D_ERR = 7.771561172376103e-16 * 1.0000001


def canonical_vertex_ids(vertices: np.ndarray) -> np.ndarray:
    """Map each vertex to the smallest index of a vertex at the identical position.

    One pass through an open-addressing hash table keyed by the coordinates'
    bit patterns (O(N); a hash-and-argsort took 4x longer on 424 k vertices).
    Candidates are compared exactly, so a hash collision never merges two
    distinct vertices; -0.0 equals 0.0 and NaN matches nothing.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    bits = (v + 0.0).view(np.uint64)  # + 0.0 turns -0.0 into 0.0
    return _canonical_kernel(v, bits)


@njit(cache=True)
def _canonical_kernel(V, bits):
    n = V.shape[0]
    cap = 1
    while cap < 2 * n:
        cap *= 2
    mask = np.uint64(cap - 1)
    table = np.full(cap, -1, dtype=np.int64)
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        h = ((bits[i, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[i, 1] * np.uint64(0xC2B2AE3D27D4EB4F))
             ^ (bits[i, 2] * np.uint64(0x165667B19E3779F9)))
        h ^= h >> np.uint64(31)
        slot = h & mask
        rep = i
        while True:
            j = table[slot]
            if j < 0:
                table[slot] = i
                break
            if V[j, 0] == V[i, 0] and V[j, 1] == V[i, 1] and V[j, 2] == V[i, 2]:
                rep = j  # the first inserted, so the smallest index
                break
            slot = (slot + np.uint64(1)) & mask
        out[i] = rep
    return out


@njit(cache=True, parallel=True)
def _boxes_and_centroids(V, F):
    """Triangle boxes and rows (centroid x, y, z, face id) for the kd ordering.

    Non-finite centroids become 0 (they would break the selection's comparisons).
    """
    m = F.shape[0]
    lo = np.empty((m, 3))
    hi = np.empty((m, 3))
    P = np.empty((m, 4))
    for t in prange(m):
        for k in range(3):
            a = V[F[t, 0], k]
            b = V[F[t, 1], k]
            c = V[F[t, 2], k]
            lo[t, k] = min(a, min(b, c))
            hi[t, k] = max(a, max(b, c))
            x = (a + b + c) / 3.0
            P[t, k] = x if np.isfinite(x) else 0.0
        P[t, 3] = t
    return lo, hi, P


#: Sample size for the selection's pivot on large ranges.
_SAMPLE = 63


@njit(cache=True)
def _select_rows(P, s, e, k, ax):
    """Reorder rows P[s:e] so the k smallest values of column ax come first (Hoare quickselect, median-of-3).

    Rows move with their keys: every pass reads memory in order (indirect
    keys through an index array cost cache misses at every comparison).
    """
    lo = s
    hi = e - 1
    target = s + k
    sample = np.empty(_SAMPLE)
    while hi > lo:
        n = hi - lo + 1
        if n > 32 * _SAMPLE:
            # Pivot from an evenly spaced sample at the target's rank: one pass
            # then leaves a few percent of the range (median-of-3 needs ~3).
            for q in range(_SAMPLE):
                sample[q] = P[lo + (q * (n - 1)) // (_SAMPLE - 1), ax]
            sample.sort()
            pivot = sample[min(_SAMPLE - 1, ((target - lo) * _SAMPLE) // n)]
        else:
            mid = (lo + hi) // 2
            a, b, c = P[lo, ax], P[mid, ax], P[hi, ax]
            pivot = max(min(a, b), min(max(a, b), c))
        i = lo
        j = hi
        while i <= j:
            while P[i, ax] < pivot:
                i += 1
            while P[j, ax] > pivot:
                j -= 1
            if i <= j:
                for q in range(4):
                    tmp = P[i, q]
                    P[i, q] = P[j, q]
                    P[j, q] = tmp
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break


@njit(cache=True, parallel=True)
def _kd_order(P, logp):
    """Order triangles by recursive median splits along the widest centroid extent.

    ``P``: rows (centroid, face id), reordered in place. Node ranges of the
    implicit complete tree (capacity P*LEAF slots, halved at each level) are
    filled left first, so real triangles stay contiguous and every node is a
    kd-tree cell: tight boxes. (A Morton order split at index medians gave
    leaf boxes up to 155 mm wide on a 187 mm mesh and 725 node visits per
    nearest-point query.) Returns sorted position -> face id.
    """
    m = P.shape[0]
    starts = np.zeros(1, dtype=np.int64)
    ends = np.full(1, m, dtype=np.int64)
    cap = (1 << logp) * LEAF
    while cap > LEAF:
        half = cap // 2
        n = starts.shape[0]
        ns = np.empty(2 * n, dtype=np.int64)
        ne = np.empty(2 * n, dtype=np.int64)
        for r in prange(n):  # cells of one level are disjoint ranges
            s = starts[r]
            e = ends[r]
            k = min(e - s, half)
            if k < e - s:
                x0 = y0 = z0 = np.inf
                x1 = y1 = z1 = -np.inf
                for i in range(s, e):
                    x0 = min(x0, P[i, 0])
                    x1 = max(x1, P[i, 0])
                    y0 = min(y0, P[i, 1])
                    y1 = max(y1, P[i, 1])
                    z0 = min(z0, P[i, 2])
                    z1 = max(z1, P[i, 2])
                ax = 0
                if y1 - y0 > x1 - x0 and y1 - y0 >= z1 - z0:
                    ax = 1
                elif z1 - z0 > x1 - x0 and z1 - z0 > y1 - y0:
                    ax = 2
                _select_rows(P, s, e, k, ax)
            ns[2 * r] = s
            ne[2 * r] = s + k
            ns[2 * r + 1] = s + k
            ne[2 * r + 1] = e
        starts = ns
        ends = ne
        cap = half
    order = np.empty(m, dtype=np.int64)
    for i in prange(m):
        order[i] = np.int64(P[i, 3])
    return order


@njit(cache=True, parallel=True)
def _build_nodes(lo, hi, F, order, logp):
    """Sorted faces, interleaved (lo, hi) boxes and node boxes of the implicit complete tree."""
    m = order.shape[0]
    p = 1 << logp
    fs = np.empty((m, 3), dtype=np.int64)
    tb = np.empty((m, 6))
    for i in prange(m):
        t = order[i]
        for k in range(3):
            fs[i, k] = F[t, k]
            tb[i, k] = lo[t, k]
            tb[i, k + 3] = hi[t, k]
    nb = np.empty((2 * p, 6))
    for n in prange(p, 2 * p):  # leaves
        for k in range(3):
            nb[n, k] = np.inf
            nb[n, k + 3] = -np.inf
        i0 = (n - p) * LEAF
        for i in range(i0, min(i0 + LEAF, m)):
            for k in range(3):
                nb[n, k] = min(nb[n, k], tb[i, k])
                nb[n, k + 3] = max(nb[n, k + 3], tb[i, k + 3])
    nb[0, :3] = np.inf
    nb[0, 3:] = -np.inf
    width = p // 2
    while width >= 1:  # one level at a time, bottom-up
        for n in prange(width, 2 * width):
            for k in range(3):
                nb[n, k] = min(nb[2 * n, k], nb[2 * n + 1, k])
                nb[n, k + 3] = max(nb[2 * n, k + 3], nb[2 * n + 1, k + 3])
        width //= 2
    return fs, tb, nb


class TriangleBVH:
    """A bounding volume hierarchy over triangles, shared by the geometry kernels.

    Triangles are ordered by recursive median splits of their centroids (a
    kd-tree whose cells are the nodes) and grouped ``LEAF`` at a time; the tree
    is the implicit complete binary tree over the leaves (node ``k`` has
    children ``2k`` and ``2k+1``, leaves are ``P..2P-1``), with boxes computed
    bottom-up. Empty leaves carry an inverted box that overlaps nothing.

    Attributes
    ----------
    order : ndarray (M,)
        Sorted position -> original face index. Given to the constructor
        (a permutation of the faces), it replaces the kd-ordering: the
        guard passes the previous check's order after a local edit.
    faces : ndarray (M, 3)
        Faces in sorted order.
    tri_box : ndarray (M, 6)
        Per-triangle boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)``, sorted order.
    node_box : ndarray (2P, 6)
        Node boxes (index 0 unused). Interleaved boxes and branch-free overlap
        tests measured 8x faster than separate lo/hi arrays.
    log2_leaves : int
        ``log2(P)``.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, order: np.ndarray | None = None):
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = _checked_faces(faces, v.shape[0])
        lo, hi, rows = _boxes_and_centroids(v, f)
        n_leaves = max(1, -(-f.shape[0] // LEAF))
        self.log2_leaves = int(n_leaves - 1).bit_length()
        # ``order``: a face order to use instead of the kd-ordering (any
        # permutation gives a correct tree; a near-kd one a fast tree).
        self.order = _kd_order(rows, self.log2_leaves) if order is None else np.ascontiguousarray(order, np.int64)
        self.faces, self.tri_box, self.node_box = _build_nodes(lo, hi, f, self.order, self.log2_leaves)
        self.vertices = v


# --------------------------------------------------------------------------
# numba kernels (compiled on first use, cached on disk)
# --------------------------------------------------------------------------


@njit(cache=True, inline="always")
def sgn(x, tol):
    if x > tol:
        return 1
    if x < -tol:
        return -1
    return 0


@njit(cache=True)
def orient3d(V, a, b, c, d):
    # Sign of det[a-d, b-d, c-d] with Shewchuk's static filter; 0 = uncertain/zero.
    adx = V[a, 0] - V[d, 0]
    ady = V[a, 1] - V[d, 1]
    adz = V[a, 2] - V[d, 2]
    bdx = V[b, 0] - V[d, 0]
    bdy = V[b, 1] - V[d, 1]
    bdz = V[b, 2] - V[d, 2]
    cdx = V[c, 0] - V[d, 0]
    cdy = V[c, 1] - V[d, 1]
    cdz = V[c, 2] - V[d, 2]
    bc = bdx * cdy - cdx * bdy
    ca = cdx * ady - adx * cdy
    ab = adx * bdy - bdx * ady
    det = adz * bc + bdz * ca + cdz * ab
    perm = ((abs(bdx * cdy) + abs(cdx * bdy)) * abs(adz)
            + (abs(cdx * ady) + abs(adx * cdy)) * abs(bdz)
            + (abs(adx * bdy) + abs(bdx * ady)) * abs(cdz))
    return sgn(det, _O3D_ERR * perm)


@njit(cache=True)
def normal(V, t0, t1, t2):
    ux = V[t1, 0] - V[t0, 0]
    uy = V[t1, 1] - V[t0, 1]
    uz = V[t1, 2] - V[t0, 2]
    wx = V[t2, 0] - V[t0, 0]
    wy = V[t2, 1] - V[t0, 1]
    wz = V[t2, 2] - V[t0, 2]
    nx = uy * wz - uz * wy
    ny = uz * wx - ux * wz
    nz = ux * wy - uy * wx
    return nx, ny, nz, np.sqrt(nx * nx + ny * ny + nz * nz)


@njit(cache=True)
def drop_axis(nx, ny, nz):
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax >= ay and ax >= az:
        return 0
    if ay >= az:
        return 1
    return 2


@njit(cache=True)
def o2d(V, ax, a, b, c, tol):
    # Side of c w.r.t. line ab in the plane dropping axis `ax`; 0 when c is
    # within distance tol of the line. A distance (not an area) tolerance
    # keeps the signs of nearly collinear segments mutually consistent.
    i = 1 if ax == 0 else 0
    j = 1 if ax == 2 else 2
    ux = V[b, i] - V[a, i]
    uy = V[b, j] - V[a, j]
    v = ux * (V[c, j] - V[a, j]) - uy * (V[c, i] - V[a, i])
    return sgn(v, tol * np.sqrt(ux * ux + uy * uy))


@njit(cache=True)
def seg_seg_2d(V, ax, a, b, c, d, tol):
    s1 = o2d(V, ax, a, b, c, tol)
    s2 = o2d(V, ax, a, b, d, tol)
    if s1 * s2 > 0:
        return False
    s3 = o2d(V, ax, c, d, a, tol)
    s4 = o2d(V, ax, c, d, b, tol)
    if s3 * s4 > 0:
        return False
    if (s1 == 0 and s2 == 0) or (s3 == 0 and s4 == 0):
        # (Nearly) collinear - one segment has both ends on the other's line.
        # With tolerances the four signs need not agree then, so decide by the
        # overlap of the projections on the longest axis.
        k = 0
        best = -1.0
        for q in range(3):
            if q == ax:
                continue
            e = abs(V[b, q] - V[a, q]) + abs(V[d, q] - V[c, q])
            if e > best:
                best = e
                k = q
        lo1 = min(V[a, k], V[b, k])
        hi1 = max(V[a, k], V[b, k])
        lo2 = min(V[c, k], V[d, k])
        hi2 = max(V[c, k], V[d, k])
        return lo1 <= hi2 and lo2 <= hi1
    return True


@njit(cache=True)
def point_in_tri_2d(V, ax, p, t0, t1, t2, tol):
    s0 = o2d(V, ax, t0, t1, p, tol)
    s1 = o2d(V, ax, t1, t2, p, tol)
    s2 = o2d(V, ax, t2, t0, p, tol)
    has_pos = s0 > 0 or s1 > 0 or s2 > 0
    has_neg = s0 < 0 or s1 < 0 or s2 < 0
    return not (has_pos and has_neg)


@njit(cache=True, inline="always")
def _dist(V, p, T, t, NRM):
    # Signed distance of vertex p from the plane of face t (unit normal NRM[t]).
    t0 = T[t, 0]
    return ((V[p, 0] - V[t0, 0]) * NRM[t, 0] + (V[p, 1] - V[t0, 1]) * NRM[t, 1]
            + (V[p, 2] - V[t0, 2]) * NRM[t, 2])


@njit(cache=True, inline="always")
def _one_side(d0, d1, d2, tol):
    return ((d0 > tol) & (d1 > tol) & (d2 > tol)) | ((d0 < -tol) & (d1 < -tol) & (d2 < -tol))


@njit(cache=True)
def _seg_tri_2d(V, p, q, p_on, q_on, T, t, NRM, tol):
    """Segment pq against face t in its plane's projection: both ends on the
    plane (coplanar segment), or just one (the segment meets the plane there)."""
    t0 = T[t, 0]
    t1 = T[t, 1]
    t2 = T[t, 2]
    ax = drop_axis(NRM[t, 0], NRM[t, 1], NRM[t, 2])
    if p_on and point_in_tri_2d(V, ax, p, t0, t1, t2, tol):
        return True
    if q_on and point_in_tri_2d(V, ax, q, t0, t1, t2, tol):
        return True
    if not (p_on and q_on):
        return False
    return (seg_seg_2d(V, ax, p, q, t0, t1, tol) or seg_seg_2d(V, ax, p, q, t1, t2, tol)
            or seg_seg_2d(V, ax, p, q, t2, t0, tol))


@njit(cache=True, inline="always")
def _seg_tri(V, p, q, dp, dq, T, t, NRM, tol):
    """Closed segment pq against closed face t; dp, dq: signed distances of p, q from its plane."""
    sp = sgn(dp, tol)
    sq = sgn(dq, tol)
    if sp * sq > 0:
        return False
    if sp == 0 or sq == 0:
        # In the plane, or touching it at one end: decided in 2-D. (The 3-D line
        # test is degenerate for a segment lying nearly in the plane, e.g.
        # collinear with one of the face's edges.)
        return _seg_tri_2d(V, p, q, sp == 0, sq == 0, T, t, NRM, tol)
    # The segment crosses the plane at an angle: does the line pass through the face?
    t0 = T[t, 0]
    t1 = T[t, 1]
    t2 = T[t, 2]
    o1 = orient3d(V, p, q, t0, t1)
    o2 = orient3d(V, p, q, t1, t2)
    if o1 * o2 < 0:
        return False
    o3 = orient3d(V, p, q, t2, t0)
    has_pos = o1 > 0 or o2 > 0 or o3 > 0
    has_neg = o1 < 0 or o2 < 0 or o3 < 0
    return not (has_pos and has_neg)


@njit(cache=True)
def seg_tri(V, p, q, T, t, NRM, tol):
    """Closed segment pq (vertex ids) against closed face t (row of T, unit normal NRM[t])."""
    return _seg_tri(V, p, q, _dist(V, p, T, t, NRM), _dist(V, q, T, t, NRM), T, t, NRM, tol)


@njit(cache=True)
def _edges_meet(V, T, f, g, NRM, tol):
    """Does any edge of f meet face g, or any edge of g meet face f?"""
    for i in range(3):
        if seg_tri(V, T[f, i], T[f, (i + 1) % 3], T, g, NRM, tol):
            return True
    for i in range(3):
        if seg_tri(V, T[g, i], T[g, (i + 1) % 3], T, f, NRM, tol):
            return True
    return False


@njit(cache=True, parallel=True)
def face_geometry(V, F):
    """Per-face unit normal and doubled area ``(nx, ny, nz, |n|)``; plane tolerance ``1e-9 x`` longest edge."""
    m = F.shape[0]
    nrm = np.empty((m, 4))
    tol = np.empty(m)
    for t in prange(m):
        a = F[t, 0]
        b = F[t, 1]
        c = F[t, 2]
        nx, ny, nz, nlen = normal(V, a, b, c)
        inv = 1.0 / nlen if nlen > 0 else 0.0
        nrm[t, 0] = nx * inv
        nrm[t, 1] = ny * inv
        nrm[t, 2] = nz * inv
        nrm[t, 3] = nlen
        e = 0.0
        for (x, y) in ((a, b), (b, c), (c, a)):
            dx = V[x, 0] - V[y, 0]
            dy = V[x, 1] - V[y, 1]
            dz = V[x, 2] - V[y, 2]
            e = max(e, dx * dx + dy * dy + dz * dz)
        tol[t] = _REL_TOL * np.sqrt(e)
    return nrm, tol


def _shared_table() -> np.ndarray:
    """For each 9-bit mask of vertex equalities (bit 3i+j: vertex i of f == vertex j of g):
    (number shared, last shared i, last shared j, unshared i, unshared j).

    Decoding the equality pattern by table instead of nested branches measured
    3x faster on the adjacent pairs that dominate a closed mesh.
    """
    # (vectorised: the loop version took 5-10 ms of every check's import)
    bits = (np.arange(512)[:, None] >> np.arange(9)) & 1  # (mask, 3i+j)
    grid = bits.reshape(512, 3, 3).astype(bool)
    lut = np.full((512, 5), -1, dtype=np.int64)
    lut[:, 0] = bits.sum(axis=1)
    last = 8 - np.argmax(bits[:, ::-1], axis=1)  # highest set bit = last (i, j) in row-major order
    some = lut[:, 0] > 0
    lut[some, 1], lut[some, 2] = last[some] // 3, last[some] % 3
    free_i, free_j = ~grid.any(axis=2), ~grid.any(axis=1)
    lut[:, 3] = np.where(free_i.any(axis=1), np.argmax(free_i, axis=1), -1)
    lut[:, 4] = np.where(free_j.any(axis=1), np.argmax(free_j, axis=1), -1)
    return lut


_SHARED = _shared_table()


@njit(cache=True, inline="always")
def tri_tri(V, T, CT, NRM, TOL, STAR, f, g):
    """Intersection test for faces f and g (rows of T; CT holds canonical ids), see module docs."""
    mask = 0
    for i in range(3):
        for j in range(3):
            mask |= (CT[f, i] == CT[g, j]) << (3 * i + j)
    shared = _SHARED[mask, 0]
    tol = max(TOL[f], TOL[g])
    if shared == 1:
        # One vertex v in common: a common point other than v exists iff the edge
        # opposite v in one face meets the other face - impossible when v's
        # fan projects to a plane without overlap (STAR, see star_vertices).
        sf = _SHARED[mask, 1]
        sg = _SHARED[mask, 2]
        if STAR[CT[f, sf]]:
            return False
        a = T[f, (sf + 1) % 3]
        b = T[f, (sf + 2) % 3]
        c = T[g, (sg + 1) % 3]
        d = T[g, (sg + 2) % 3]
        da = _dist(V, a, T, g, NRM)
        db = _dist(V, b, T, g, NRM)
        dc = _dist(V, c, T, f, NRM)
        dd = _dist(V, d, T, f, NRM)
        return _seg_tri(V, a, b, da, db, T, g, NRM, tol) or _seg_tri(V, c, d, dc, dd, T, f, NRM, tol)
    if shared == 2:
        # Edge neighbours: non-coplanar faces meet only along the shared edge;
        # a coplanar fold-over (third vertices on the same side) overlaps.
        k = _SHARED[mask, 3]
        d = T[g, _SHARED[mask, 4]]
        if abs(_dist(V, d, T, f, NRM)) > tol:
            return False
        c = T[f, k]
        a = T[f, (k + 1) % 3]
        b = T[f, (k + 2) % 3]
        ax = drop_axis(NRM[f, 0], NRM[f, 1], NRM[f, 2])
        return o2d(V, ax, a, b, c, tol) * o2d(V, ax, a, b, d, tol) > 0
    if shared >= 3:
        return False
    # Disjoint: quick rejection on each other's plane, then the six edges.
    if _one_side(_dist(V, T[f, 0], T, g, NRM), _dist(V, T[f, 1], T, g, NRM), _dist(V, T[f, 2], T, g, NRM), tol):
        return False
    if _one_side(_dist(V, T[g, 0], T, f, NRM), _dist(V, T[g, 1], T, f, NRM), _dist(V, T[g, 2], T, f, NRM), tol):
        return False
    return _edges_meet(V, T, f, g, NRM, tol)


@njit(cache=True, inline="always")
def _overlap(A, i, B, j):
    # Non-short-circuit '&': no unpredictable branches in the hottest test.
    return ((A[i, 0] <= B[j, 3]) & (B[j, 0] <= A[i, 3]) & (A[i, 1] <= B[j, 4]) & (B[j, 1] <= A[i, 4])
            & (A[i, 2] <= B[j, 5]) & (B[j, 2] <= A[i, 5]))


@njit(cache=True)
def _traverse(a0, b0, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, out, n_out):
    """Self-collision of the tree below the node pair (a0, b0); (a, a) means "within a".

    Both nodes of a pair always sit at the same depth of the complete tree, so
    they reach the leaves together. Returns the number of intersecting pairs.
    The leaf test appears once, with the narrow phase inlined: calls between
    jitted functions that take arrays cost more than the test itself.
    """
    p = 1 << logp
    m = F.shape[0]
    stack = np.empty((4 * (logp + 2), 2), dtype=np.int64)
    stack[0, 0] = a0
    stack[0, 1] = b0
    top = 1
    count = 0
    while top > 0:
        top -= 1
        a = stack[top, 0]
        b = stack[top, 1]
        if a == b:
            if NB[a, 0] > NB[a, 3]:
                continue  # an empty subtree (inverted box)
            if a < p:
                stack[top, 0] = 2 * a
                stack[top, 1] = 2 * a
                stack[top + 1, 0] = 2 * a + 1
                stack[top + 1, 1] = 2 * a + 1
                stack[top + 2, 0] = 2 * a
                stack[top + 2, 1] = 2 * a + 1
                top += 3
                continue
            if (a - p) * LEAF >= m:
                continue
        else:
            if not _overlap(NB, a, NB, b):
                continue
            if a < p:
                for ca in (2 * a, 2 * a + 1):
                    for cb in (2 * b, 2 * b + 1):
                        stack[top, 0] = ca
                        stack[top, 1] = cb
                        top += 1
                continue
        # Leaf pair (or one leaf with itself).
        i0 = (a - p) * LEAF
        i1 = min(i0 + LEAF, m)
        j0 = (b - p) * LEAF
        j1 = min(j0 + LEAF, m)
        for i in range(i0, i1):
            if skip[i] or (a != b and not _overlap(TB, i, NB, b)):
                continue
            for j in range(i + 1 if a == b else j0, j1):
                if skip[j] or not _overlap(TB, i, TB, j):
                    continue
                if tri_tri(V, F, CF, NRM, TOL, STAR, i, j):
                    if n_out + count < out.shape[0]:
                        out[n_out + count, 0] = i
                        out[n_out + count, 1] = j
                    count += 1
    return count


@njit(cache=True)
def _work_items(logp, depth):
    """Node pairs (a, b) at `depth` whose traversals together cover the whole tree.

    Self pairs of the 2^depth nodes plus the cross pairs of every ancestor's
    two children, expanded down to `depth`; a parallel loop takes one each.
    """
    d = min(depth, logp)
    items = [(1, 1)]
    for _ in range(d):
        nxt = []
        for (a, b) in items:
            if a == b:
                nxt.append((2 * a, 2 * a))
                nxt.append((2 * a + 1, 2 * a + 1))
                nxt.append((2 * a, 2 * a + 1))
            else:
                for ca in (2 * a, 2 * a + 1):
                    for cb in (2 * b, 2 * b + 1):
                        nxt.append((ca, cb))
        items = nxt
    arr = np.empty((len(items), 2), dtype=np.int64)
    for i in range(len(items)):
        arr[i, 0] = items[i][0]
        arr[i, 1] = items[i][1]
    return arr


#: Work items are dealt to this many strided chunks, so both threads of
#: numba's static schedule get a fair share of the few expensive items (the
#: items list is in tree order, and contiguous halves measured 0.646 s vs
#: 0.005 s of work on the 848 k-face CT surface).
_CHUNKS = 64


@njit(cache=True, parallel=True)
def _run(V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, items, offsets, out, slot):
    """Intersecting pairs per work item; with ``out`` sized to the total, item
    ``w`` also writes its pairs at ``out[offsets[w]:]`` (disjoint regions, so
    the second pass runs in parallel too). With ``slot > 0`` item ``w`` writes
    its first ``slot`` pairs to ``out[w * slot:]`` instead, so one pass both
    counts and lists when no item finds more. One function for all passes:
    numba compiles the inlined narrow phase once, not once per caller."""
    n_items = items.shape[0]
    counts = np.zeros(n_items, dtype=np.int64)
    write = out.shape[0] > 0
    for ch in prange(_CHUNKS):
        for w in range(ch, n_items, _CHUNKS):
            a = items[w, 0]
            b = items[w, 1]
            if a != b and not _overlap(NB, a, NB, b):
                continue
            if slot > 0:
                counts[w] = _traverse(a, b, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp,
                                      out[w * slot:(w + 1) * slot], 0)
            else:
                counts[w] = _traverse(a, b, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, out,
                                      offsets[w] if write else 0)
    return counts


@njit(cache=True)
def _query(i, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, in_sub, out, n_out):
    """Pairs of face i (tree position) with every face whose box overlaps its
    box; a partner j also in the subset is taken only when j > i, so each
    pair is found once. Returns the number found, writing them from n_out."""
    p = 1 << logp
    m = F.shape[0]
    stack = np.empty(2 * (logp + 2), dtype=np.int64)
    stack[0] = 1
    top = 1
    count = 0
    while top > 0:
        top -= 1
        n = stack[top]
        if not _overlap(TB, i, NB, n):
            continue
        if n < p:
            stack[top] = 2 * n
            stack[top + 1] = 2 * n + 1
            top += 2
            continue
        j0 = (n - p) * LEAF
        for j in range(j0, min(j0 + LEAF, m)):
            if j == i or skip[j] or (in_sub[j] and j < i) or not _overlap(TB, i, TB, j):
                continue
            # Same argument order as the full traversal (lower tree position
            # first): the narrow phase is not bit-for-bit symmetric.
            hit = tri_tri(V, F, CF, NRM, TOL, STAR, i, j) if i < j else tri_tri(V, F, CF, NRM, TOL, STAR, j, i)
            if hit:
                if n_out + count < out.shape[0]:
                    out[n_out + count, 0] = min(i, j)
                    out[n_out + count, 1] = max(i, j)
                count += 1
    return count


@njit(cache=True, parallel=True)
def _run_subset(V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, sub, in_sub, offsets, out):
    """:func:`_query` for each subset face (tree positions); two passes like :func:`_run`."""
    counts = np.zeros(sub.shape[0], dtype=np.int64)
    write = out.shape[0] > 0
    for c in prange(sub.shape[0]):
        i = sub[c]
        if not skip[i]:
            counts[c] = _query(i, V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, in_sub, out,
                               offsets[c] if write else 0)
    return counts


@njit(cache=True)
def _renumber(F, n_vertices):
    """Vertex ids in order of first use by the (tree-ordered) faces, for memory locality."""
    new = np.full(n_vertices, -1, dtype=np.int64)
    nxt = 0
    for t in range(F.shape[0]):
        for k in range(3):
            v = F[t, k]
            if new[v] < 0:
                new[v] = nxt
                nxt += 1
    for v in range(n_vertices):
        if new[v] < 0:
            new[v] = nxt
            nxt += 1
    return new


def _checked_faces(faces, n_vertices: int) -> np.ndarray:
    # The kernels do not bounds-check: a bad index must fail here, not crash.
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"face indices must lie in [0, {n_vertices}); got {f.min()}..{f.max()}")
    return f


#: Depth of the node pairs handed to the parallel loop (a few thousand items).
_WORK_DEPTH = 7


@njit(cache=True, parallel=True)
def _prepare(V, FS, canon, weld, TB, star):
    """Locality-ordered vertices, faces and canonical faces in tree order, face
    geometry, the skip mask and ``star`` in the canonical faces' numbering
    (see :class:`_Prepared`)."""
    n = V.shape[0]
    m = FS.shape[0]
    new = _renumber(FS, n)
    Vn = np.empty_like(V)
    STAR = star.copy() if weld else np.empty_like(star)
    for x in prange(n):
        for k in range(3):
            Vn[new[x], k] = V[x, k]
        if not weld:
            STAR[new[x]] = star[x]
    Fn = np.empty_like(FS)
    CF = np.empty_like(FS) if weld else Fn
    for t in prange(m):
        for k in range(3):
            Fn[t, k] = new[FS[t, k]]
            if weld:
                CF[t, k] = canon[FS[t, k]]
    # Extent of the finite vertices: the area criterion of topology.degenerate_faces.
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    any_finite = False
    for x in range(n):
        if np.isfinite(V[x, 0]) and np.isfinite(V[x, 1]) and np.isfinite(V[x, 2]):
            any_finite = True
            lo0 = min(lo0, V[x, 0])
            hi0 = max(hi0, V[x, 0])
            lo1 = min(lo1, V[x, 1])
            hi1 = max(hi1, V[x, 1])
            lo2 = min(lo2, V[x, 2])
            hi2 = max(hi2, V[x, 2])
    scale = max(hi0 - lo0, max(hi1 - lo1, hi2 - lo2)) if any_finite else 0.0
    thr = (1e-12 * scale * scale) ** 2
    nrm, tol = face_geometry(Vn, Fn)
    skip = np.empty(m, dtype=np.bool_)
    for t in prange(m):
        a = CF[t, 0]
        b = CF[t, 1]
        c = CF[t, 2]
        bad = a == b or b == c or a == c or not nrm[t, 3] * nrm[t, 3] > thr
        for k in range(6):
            if not np.isfinite(TB[t, k]):
                bad = True
        skip[t] = bad
    return Vn, Fn, CF, nrm, tol, skip, STAR


#: Pairs each work item can list in the one-pass search (:meth:`_Prepared.all_pairs`).
_SLOT = 8

#: Subsets larger than this fraction of the faces use the full traversal.
_SUBSET_FULL = 0.15


class _Prepared:
    """Everything the kernels need, in tree order with locality-ordered vertices.

    Faces with no usable plane are skipped: repeated (canonical) index,
    non-finite coordinates, or the area criterion of topology.degenerate_faces.
    """

    def __init__(self, vertices, faces, weld=True, bvh=None, star=None):
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = _checked_faces(faces, v.shape[0])
        if bvh is None:
            bvh = TriangleBVH(v, f)
        elif bvh.faces.shape != f.shape:
            raise ValueError("bvh was built for other faces")
        canon = canonical_vertex_ids(v) if weld else np.zeros(0, dtype=np.int64)
        if star is None:
            star = np.zeros(v.shape[0], dtype=np.bool_)
        elif star.shape != (v.shape[0],) or star.dtype != np.bool_:
            raise ValueError(f"star: a bool mask with one entry per vertex ({v.shape[0]})")
        self.v, self.f, self.cf, self.nrm, self.tol, self.skip, self.star = _prepare(
            v, bvh.faces, canon, weld, bvh.tri_box, star)
        self.bvh = bvh
        self.items = _work_items(bvh.log2_leaves, _WORK_DEPTH)

    def args(self):
        b = self.bvh
        return (self.v, self.f, self.cf, self.nrm, self.tol, self.star, self.skip, b.tri_box, b.node_box,
                b.log2_leaves)

    def counts(self):
        return _run(*self.args(), self.items, np.zeros(self.items.shape[0], dtype=np.int64),
                    np.empty((0, 2), dtype=np.int64), 0)

    def pairs(self, counts):
        """All pairs, in tree order (i, j), given the per-item counts of the first pass."""
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        out = np.empty((int(counts.sum()), 2), dtype=np.int64)
        _run(*self.args(), self.items, offsets, out, 0)
        return out

    def all_pairs(self):
        """``(counts, pairs)`` in one traversal when every work item finds at most
        :data:`_SLOT` pairs (a print-ready or nearly print-ready mesh), else two."""
        n = self.items.shape[0]
        out = np.empty((n * _SLOT, 2), dtype=np.int64)
        counts = _run(*self.args(), self.items, np.zeros(n, dtype=np.int64), out, _SLOT)
        if counts.max(initial=0) > _SLOT:
            return counts, self.pairs(counts)
        filled = np.arange(_SLOT)[None, :] < counts[:, None]
        return counts, out.reshape(n, _SLOT, 2)[filled]

    def subset_pairs(self, among, count_only=False):
        """Pairs (tree positions) with at least one face in ``among`` (original indices or mask)."""
        m = self.f.shape[0]
        among = np.asarray(among)
        if among.dtype == bool:
            if among.shape != (m,):
                raise ValueError(f"among: a mask must have one entry per face ({m})")
            idx = np.flatnonzero(among)
        else:
            idx = np.unique(among.astype(np.int64).ravel())
            if idx.size and (idx[0] < 0 or idx[-1] >= m):
                raise ValueError(f"among: face indices must lie in [0, {m})")
        pos = np.empty(m, dtype=np.int64)
        pos[self.bvh.order] = np.arange(m)
        sub = np.sort(pos[idx])
        in_sub = np.zeros(m, dtype=np.bool_)
        in_sub[sub] = True
        none = np.empty((0, 2), dtype=np.int64)
        if sub.size > _SUBSET_FULL * m:
            # A query per face descends from the root (~5 us per face on the CT
            # surface, 7x the dual-tree traversal's share): for big subsets
            # the full traversal, filtered, is cheaper and finds the same pairs.
            counts, pairs = self.all_pairs()
            pairs = pairs[in_sub[pairs].any(axis=1)]
            return np.array([len(pairs)]), pairs
        counts = _run_subset(*self.args(), sub, in_sub, np.zeros(sub.size, dtype=np.int64), none)
        if count_only or counts.sum() == 0:
            return counts, none
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        out = np.empty((int(counts.sum()), 2), dtype=np.int64)
        _run_subset(*self.args(), sub, in_sub, offsets, out)
        return counts, out


def count_self_intersections(vertices: np.ndarray, faces: np.ndarray, *, weld: bool = True,
                             bvh: TriangleBVH | None = None, among=None, star=None) -> int:
    """Number of intersecting face pairs (see :func:`self_intersections`), without listing them."""
    if len(faces) < 2:
        return 0
    prep = _Prepared(vertices, faces, weld, bvh, star)
    if among is not None:
        return int(prep.subset_pairs(among, count_only=True)[0].sum())
    return int(prep.counts().sum())


def self_intersections(vertices: np.ndarray, faces: np.ndarray, max_pairs: int | None = None, *,
                       weld: bool = True, bvh: TriangleBVH | None = None, among=None, star=None) -> np.ndarray:
    """Pairs of faces that intersect each other.

    Parameters
    ----------
    vertices : ndarray, shape (N, 3)
        World coordinates (float64).
    faces : ndarray, shape (M, 3)
        Vertex indices.
    max_pairs : int, optional
        Return at most this many pairs (the first in sorted order; all by
        default). Use :func:`count_self_intersections` for just the number.
    weld : bool
        Treat vertices at identical positions as one (default). ``False`` when
        the caller has welded already (saves ~0.2 s per million vertices).
    bvh : TriangleBVH, optional
        Prebuilt for these vertices and faces (saves rebuilding it).
    among : array_like of int or bool mask (M,), optional
        Only the pairs in which at least one face is one of these (an
        incremental guard re-checking the faces it touched). The tree is
        searched from these faces only, so the search costs in proportion to
        their number; the BVH (pass ``bvh``) and per-face set-up stay O(M).
    star : ndarray of bool (N,), optional
        :func:`star_vertices` of these faces (of the welded faces, with
        ``weld``): pairs sharing only such a vertex are not tested, since they
        cannot meet (on the decimated CT bone surface 0.195 -> 0.132 s). Same
        result.

    Returns
    -------
    ndarray, shape (K, 2), int64
        Original face indices ``(i, j)`` with ``i < j``, sorted. With
        ``among``: exactly the rows of the full result that contain a face
        of the subset.

    Notes
    -----
    See the module docstring for what counts (adjacent faces included) and the
    precision argument. Degenerate faces are skipped. Cost: 0.2-0.4 s for
    850 k faces on two cores (BVH build included), after a one-off numba
    compilation (cached).
    """
    if len(faces) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    prep = _Prepared(vertices, faces, weld, bvh, star)
    if among is not None:
        counts, tree_pairs = prep.subset_pairs(among)
    else:
        counts, tree_pairs = prep.all_pairs()
    if counts.sum() == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.sort(prep.bvh.order[tree_pairs], axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs if max_pairs is None else pairs[: int(max_pairs)]


#: A fan sector thinner than this (sine of its projected angle), or a direction
#: test closer than this to a sector's edge, leaves the fan to the full test.
_STAR_SIN = 1e-6
#: Fans of more faces are left to the full test (the closed-fan test is quadratic).
_STAR_MAX = 64


def star_vertices(vertices: np.ndarray, faces: np.ndarray, incidence=None, only=None) -> np.ndarray:
    """Vertices whose fan projects onto a plane without overlap (bool per vertex).

    Such a vertex ``v`` is an interior manifold vertex (each neighbour is once
    the next and once the previous corner of its faces) whose faces, projected
    along the normalised sum ``n`` of their normals, are all counter-clockwise
    (positive area) and wind around ``v`` exactly once. The projected faces
    then tile the plane around ``v``, each a sector meeting the others only
    along shared edges, so two faces that share only ``v`` have no other
    common point (a common point would project to a common point):
    :func:`self_intersections` need not test those pairs. The winding number
    is counted with triple products (how many sectors contain the direction
    of the first neighbour); a fan with a sector thinner than ``_STAR_SIN``
    or a direction that close to a sector edge is left to the full test, as
    are non-manifold, open and non-finite fans. Folded fans (a decimation's
    fold-over) wind twice or have a clockwise face, and fail.

    ``incidence``: ``(start, nxt, prv)`` of :func:`mcube.mesh.check._corner_csr` for
    these faces, when the caller has it. ``only``: the vertices to examine
    (int array; the rest come out False), e.g. those of the faces an
    incremental check searches from.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    if incidence is None:
        from .check import _corner_csr

        start, _, nxt, prv = _corner_csr(_checked_faces(faces, v.shape[0]), v.shape[0])
    else:
        start, nxt, prv = incidence
    todo = np.arange(v.shape[0], dtype=np.int64) if only is None else np.unique(np.asarray(only, dtype=np.int64))
    return _star_kernel(v, start, nxt, prv, todo)


@njit(cache=True, parallel=True)
def _star_kernel(V, start, nxt, prv, todo):
    n = start.shape[0] - 1
    star = np.zeros(n, dtype=np.bool_)
    for q in prange(todo.shape[0]):
        v = todo[q]
        s = start[v]
        e = start[v + 1]
        if e - s < 3 or e - s > _STAR_MAX:
            continue
        ok = True
        for i in range(s, e):  # a closed fan: each neighbour once as next, once as previous corner
            a = nxt[i]
            n_next = 0
            n_prev = 0
            for j in range(s, e):
                n_next += nxt[j] == a
                n_prev += prv[j] == a
            if n_next != 1 or n_prev != 1 or a == v or prv[i] == v:
                ok = False
                break
        if not ok:
            continue
        px, py, pz = V[v, 0], V[v, 1], V[v, 2]
        nx = ny = nz = 0.0
        for i in range(s, e):
            ux, uy, uz = V[nxt[i], 0] - px, V[nxt[i], 1] - py, V[nxt[i], 2] - pz
            wx, wy, wz = V[prv[i], 0] - px, V[prv[i], 1] - py, V[prv[i], 2] - pz
            nx += uy * wz - uz * wy
            ny += uz * wx - ux * wz
            nz += ux * wy - uy * wx
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not nn > 0.0:  # (zero or NaN)
            continue
        nx /= nn
        ny /= nn
        nz /= nn
        r0 = nxt[s]
        rx, ry, rz = V[r0, 0] - px, V[r0, 1] - py, V[r0, 2] - pz
        rl = np.sqrt(rx * rx + ry * ry + rz * rz)
        covering = 0  # sectors that contain the direction r (half-open: a sector's start edge is in it)
        for i in range(s, e):
            ux, uy, uz = V[nxt[i], 0] - px, V[nxt[i], 1] - py, V[nxt[i], 2] - pz
            wx, wy, wz = V[prv[i], 0] - px, V[prv[i], 1] - py, V[prv[i], 2] - pz
            ul = np.sqrt(ux * ux + uy * uy + uz * uz)
            wl = np.sqrt(wx * wx + wy * wy + wz * wz)
            area = nx * (uy * wz - uz * wy) + ny * (uz * wx - ux * wz) + nz * (ux * wy - uy * wx)
            if not area > _STAR_SIN * ul * wl:
                ok = False
                break
            if nxt[i] == r0:
                covering += 1
                continue
            if prv[i] == r0:
                continue
            c1 = nx * (uy * rz - uz * ry) + ny * (uz * rx - ux * rz) + nz * (ux * ry - uy * rx)
            c2 = nx * (ry * wz - rz * wy) + ny * (rz * wx - rx * wz) + nz * (rx * wy - ry * wx)
            if abs(c1) <= _STAR_SIN * ul * rl or abs(c2) <= _STAR_SIN * rl * wl:
                ok = False
                break
            if c1 > 0.0 and c2 > 0.0:
                covering += 1
        star[v] = ok and covering == 1
    return star


def triangles_intersect(vertices: np.ndarray, face_a, face_b) -> bool:
    """The narrow-phase test for one pair of faces (exposed for tests and debugging)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    t = np.array([face_a, face_b], dtype=np.int64)
    ct = canonical_vertex_ids(v)[t]
    nrm, tol = face_geometry(v, t)
    return bool(tri_tri(v, t, ct, nrm, tol, np.zeros(v.shape[0], dtype=np.bool_), 0, 1))
