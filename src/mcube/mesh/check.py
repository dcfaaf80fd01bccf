"""Print-readiness check: is a mesh a valid solid a slicer will accept as is?

:func:`check_mesh` is the engine of ``mcube check`` and the final validation
of every ``mcube extract``. A mesh is print-ready when it is non-empty, every
edge is shared by exactly two faces traversing it in opposite directions,
every vertex has a single fan of faces, no face is degenerate or duplicated,
no two faces intersect, and every shell faces outward - except cavity walls:
an inward-facing shell that lies inside an outward one (a hollowed part, a
bone's marrow space) is a legitimate cavity.

Cost, after the one-off numba compilation (cached on disk): 1.3 s of CPU
for the 848 k-face smoothed CT bone surface (1302 shells, 342 cavities),
half of it the self-intersection narrow phase; every pass but the CSR
build runs on both cores. (It was 2.4 s of CPU before the topology counts
became one compiled per-vertex pass, components a union-find, welding a
hash table and the cavity rays parallel.) Loading the cached kernels in a
fresh process costs ~0.1 s on top of numba's own ~0.2 s start-up.
See tests/test_check.py::test_million_face_timing (MCUBE_BENCH=1).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from .._numba import njit, prange

from ..model import Mesh
from .topology import finite_rows


@dataclass
class CheckResult:
    """Outcome of :func:`check_mesh`; ``to_dict()`` gives the JSON form.

    Counts are of the named defect; ``problems`` holds one short reason per
    kind of defect found, e.g. ``"12 open edges (2 holes)"``.
    ``welded_vertices`` counts vertices at exactly the position of an earlier
    one: they are merged before checking, as slicers and admesh do (an STL
    has no shared vertices at all), so it is information, not a problem.
    """

    print_ready: bool
    problems: list[str] = field(default_factory=list)
    faces: int = 0
    vertices: int = 0
    shells: int = 0
    cavities: int = 0
    volume_mm3: float = 0.0
    area_mm2: float = 0.0
    bbox_mm: list | None = None
    boundary_edges: int = 0
    holes: int = 0
    nonmanifold_edges: int = 0
    nonmanifold_vertices: int = 0
    misoriented_edges: int = 0
    inconsistent_faces: int = 0
    inverted_shells: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    self_intersections: int | None = 0
    nonfinite_vertices: int = 0
    welded_vertices: int = 0
    name: str | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["problems"] = list(self.problems)
        return d


def _is_permutation(order, m: int) -> bool:
    if order is None or len(order) != m:
        return False
    order = np.asarray(order)
    if order.size and (order.min() < 0 or order.max() >= m):
        return False
    seen = np.zeros(m, dtype=bool)
    seen[order] = True
    return bool(seen.all())


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def check_mesh(mesh: Mesh | list[Mesh], *, intersections: bool = True, locate: bool = False,
               changed: np.ndarray | None = None, known_pairs: np.ndarray | None = None,
               tree_order: np.ndarray | None = None) -> CheckResult | list[CheckResult]:
    """Check a mesh (or each body of a multi-body file) for print-readiness.

    Parameters
    ----------
    mesh : Mesh or list of Mesh
        A list (a multi-body 3MF) is checked body by body.
    intersections : bool
        Run the self-intersection test (the most expensive part).
    locate : bool
        Also set ``bad_faces`` (bool per face): degenerate faces and faces in
        a self-intersecting pair, from the same passes (the guarded stages
        repair around them), and ``intersecting_pairs`` (K, 2).
    changed, known_pairs : optional
        Incremental self-intersection test after a local edit: ``changed`` is
        a bool mask of the faces that are new or moved, ``known_pairs`` the
        intersecting pairs among the other faces (current face indices, from
        an earlier check's ``intersecting_pairs``). Only pairs involving a
        changed face are searched for; everything else is checked in full.
    tree_order : ndarray of int, optional
        A face order for the search tree (a permutation of the faces), e.g.
        an earlier check's ``tree_order`` carried through a local edit: it
        saves the kd-ordering (0.09 s on 424 k faces). The result is the same
        for any order; a wrong one (not a permutation) is ignored. With
        ``locate``, the order used is returned as ``tree_order``.

    Returns
    -------
    CheckResult or list of CheckResult
    """
    if isinstance(mesh, (list, tuple)):
        return [check_mesh(m, intersections=intersections, locate=locate) for m in mesh]
    t0 = time.perf_counter()
    if (changed is None) != (known_pairs is None):
        raise ValueError("changed and known_pairs go together")
    res = _check(mesh, intersections, locate, changed, known_pairs, tree_order)
    res.name = mesh.name
    res.print_ready = not res.problems
    res.seconds = round(time.perf_counter() - t0, 4)
    return res


def _check(mesh: Mesh, intersections: bool, locate: bool = False, changed=None, known_pairs=None,
           tree_order=None) -> CheckResult:
    from .selfintersect import (TriangleBVH, canonical_vertex_ids, count_self_intersections, self_intersections,
                                star_vertices)

    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    nv, m = mesh.n_vertices, mesh.n_faces
    res = CheckResult(print_ready=False, faces=m, vertices=nv)
    probs = res.problems
    if m == 0:
        probs.append("no faces")
        return res
    if f.min() < 0 or f.max() >= nv:
        probs.append(f"face indices out of range (mesh has {nv} vertices)")
        return res

    # Weld exact duplicates first: the check then sees the solid a slicer sees.
    canon = canonical_vertex_ids(v)
    res.welded_vertices = int(np.count_nonzero(canon != np.arange(nv)))
    if res.welded_vertices:
        f = canon[f]
    finite = finite_rows(v)
    res.nonfinite_vertices = int(nv - finite.sum())
    if res.nonfinite_vertices:
        probs.append(f"{_plural(res.nonfinite_vertices, 'vertex', 'vertices')} with non-finite coordinates")
    used, box, n_used, scale = _extents(v, f, finite)
    vu = v if n_used == nv else v[used]  # no copy in the usual case
    if n_used:
        res.bbox_mm = [box[0].tolist(), box[1].tolist()]

    # One pass over the vertex -> corner incidence for every edge and vertex count.
    topo = topology_counts(f, nv)
    res.boundary_edges, res.nonmanifold_edges = topo.boundary_edges, topo.nonmanifold_edges
    res.misoriented_edges = topo.misoriented_edges
    if topo.boundary_edges:
        res.holes = boundary_loops(f, nv)
        probs.append(f"{_plural(topo.boundary_edges, 'open edge')} ({_plural(res.holes, 'hole')})")
    if topo.nonmanifold_edges:
        probs.append(f"{_plural(topo.nonmanifold_edges, 'non-manifold edge')}")
    res.nonmanifold_vertices = topo.nonmanifold_vertices
    if res.nonmanifold_vertices:
        probs.append(f"{_plural(res.nonmanifold_vertices, 'non-manifold vertex', 'non-manifold vertices')}")
    if topo.misoriented_edges:
        res.inconsistent_faces = inconsistent_face_count(f, nv)
        n = res.inconsistent_faces
        probs.append(f"{_plural(n, 'face')} wound inconsistently" if n else
                     f"{_plural(topo.misoriented_edges, 'edge')} with inconsistent winding (non-orientable)")
    # Per-face geometry once, about the centroid (patient coordinates sit far
    # from the origin): triple products for volumes, cross products for areas.
    # Degenerate: same criterion as mcube.mesh.topology.degenerate_faces (scale from finite vertices).
    o = vu.mean(axis=0) if n_used else np.zeros(3)
    vol6, area2, deg = _face_geometry(v, f, finite, o, scale)
    res.degenerate_faces = int(deg.sum())
    if res.degenerate_faces:
        probs.append(f"{_plural(res.degenerate_faces, 'degenerate face')}")
    res.duplicate_faces = topo.duplicate_faces
    if res.duplicate_faces:
        probs.append(f"{_plural(res.duplicate_faces, 'duplicated face')}")

    res.volume_mm3 = float(vol6.sum() / 6.0)
    res.area_mm2 = float(area2.sum() / 2.0)
    n_shells, shell_of_face = _face_components_kernel(f, nv)
    res.shells = int(n_shells)
    bvh = None
    if intersections and (locate or changed is not None):
        # One tree for the cavity test and the intersection test, its order returned for the next check.
        bvh = TriangleBVH(v, f, order=tree_order if _is_permutation(tree_order, m) else None)
        res.tree_order = bvh.order
    candidates = _closed_negative_shells(vol6, shell_of_face, n_shells, topo.open_face)
    if candidates.size:
        inverted, cavities = candidates.size, 0
        if n_shells > 1:
            bvh = bvh if bvh is not None else TriangleBVH(v, f)  # shared by the cavity test and the self-intersection test
            cavities = _count_cavities(v, f, area2, shell_of_face, n_shells, candidates, bvh, finite, o)
            inverted -= cavities
        res.inverted_shells, res.cavities = inverted, cavities
        if inverted:
            probs.append("inward-facing (negative volume)" if n_shells == 1
                         else f"{_plural(inverted, 'inward-facing shell')} (negative volume)")

    if locate:
        res.bad_faces = deg.copy()
    # Pairs sharing one vertex whose fan lies flat need no test (selfintersect.star_vertices).
    star = None
    if intersections:  # (an incremental search starts from the changed faces: only their vertices matter)
        star = star_vertices(v, f, topo.incidence, only=None if changed is None else f[changed].ravel())
    topo = None  # (the incidence is 30 MB on 424 k faces)
    if intersections and (locate or changed is not None):
        if changed is None:
            pairs = np.asarray(self_intersections(v, f, weld=False, bvh=bvh, star=star),
                               dtype=np.int64).reshape(-1, 2)
        else:
            # Pairs of two unchanged faces are known; the rest have a changed face.
            fresh = self_intersections(v, f, weld=False, bvh=bvh, among=changed, star=star) if changed.any() \
                else None
            pairs = np.asarray(known_pairs, dtype=np.int64).reshape(-1, 2)
            if fresh is not None and len(fresh):
                pairs = np.concatenate([pairs, fresh])
                pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        res.self_intersections = int(len(pairs))
        if locate:
            res.bad_faces[pairs.ravel()] = True
            res.intersecting_pairs = pairs
    elif intersections:
        res.self_intersections = count_self_intersections(v, f, weld=False, bvh=bvh, star=star)
    if intersections:
        if res.self_intersections:
            probs.append(f"{_plural(res.self_intersections, 'self-intersecting face pair')}")
    else:
        res.self_intersections = None
    return res


@njit(cache=True)
def _extents(V, F, finite):
    """Used finite vertices, their bounding box and count, and the largest
    side of the finite vertices' box (the degenerate-area scale)."""
    n = V.shape[0]
    used = np.zeros(n, dtype=np.bool_)
    for t in range(F.shape[0]):
        for q in range(3):
            used[F[t, q]] = True
    box = np.empty((2, 3))
    box[0, :] = np.inf
    box[1, :] = -np.inf
    fin = np.empty((2, 3))
    fin[0, :] = np.inf
    fin[1, :] = -np.inf
    n_used = 0
    for x in range(n):
        if not finite[x]:
            used[x] = False
            continue
        for k in range(3):
            fin[0, k] = min(fin[0, k], V[x, k])
            fin[1, k] = max(fin[1, k], V[x, k])
        if used[x]:
            n_used += 1
            for k in range(3):
                box[0, k] = min(box[0, k], V[x, k])
                box[1, k] = max(box[1, k], V[x, k])
    scale = 0.0
    for k in range(3):
        if fin[1, k] >= fin[0, k]:
            scale = max(scale, fin[1, k] - fin[0, k])
    return used, box, n_used, scale


@njit(cache=True, parallel=True)
def _face_geometry(V, F, finite, o, scale):
    """Six times the signed volume of the tetrahedron (o, face) and twice the
    area of each face (non-finite vertices at 0), and the degenerate mask."""
    m = F.shape[0]
    vol6 = np.empty(m)
    area2 = np.empty(m)
    deg = np.empty(m, dtype=np.bool_)
    thr = (1e-12 * scale * scale) ** 2
    for t in prange(m):
        i, j, k = F[t, 0], F[t, 1], F[t, 2]
        ax = (V[i, 0] if finite[i] else 0.0) - o[0]
        ay = (V[i, 1] if finite[i] else 0.0) - o[1]
        az = (V[i, 2] if finite[i] else 0.0) - o[2]
        bx = (V[j, 0] if finite[j] else 0.0) - o[0]
        by = (V[j, 1] if finite[j] else 0.0) - o[1]
        bz = (V[j, 2] if finite[j] else 0.0) - o[2]
        cx = (V[k, 0] if finite[k] else 0.0) - o[0]
        cy = (V[k, 1] if finite[k] else 0.0) - o[1]
        cz = (V[k, 2] if finite[k] else 0.0) - o[2]
        vol6[t] = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        ux, uy, uz = bx - ax, by - ay, bz - az
        wx, wy, wz = cx - ax, cy - ay, cz - az
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        a2 = np.sqrt(nx * nx + ny * ny + nz * nz)
        area2[t] = a2
        deg[t] = i == j or j == k or i == k or a2 * a2 <= thr
    return vol6, area2, deg


# --------------------------------------------------------------------------
# Topology counts (compiled; mcube.mesh.topology delegates here)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class TopologyCounts:
    """Edge, vertex and face counts of one pass (see :func:`topology_counts`)."""

    n_edges: int
    boundary_edges: int
    nonmanifold_edges: int
    misoriented_edges: int
    nonmanifold_vertices: int
    duplicate_faces: int
    #: Faces with a boundary edge (used by no other face).
    open_face: np.ndarray
    #: ``(start, nxt, prv)`` of the vertex -> corner incidence (:func:`_corner_csr`)
    incidence: tuple = ()


def topology_counts(faces: np.ndarray, n_vertices: int) -> TopologyCounts:
    """All edge and vertex topology counts of a triangle mesh in one compiled pass.

    Same definitions as :func:`mcube.mesh.topology.edge_stats` (boundary: used by
    one face; non-manifold: by three or more; misoriented: by two in the
    same direction), :func:`mcube.mesh.topology.nonmanifold_vertices` and
    :func:`duplicate_face_count`, without sorting the 3M half-edges: the
    vertex -> corner incidence (CSR) groups them per lower endpoint, where
    there are ~6. 0.08 s for 848 k faces on two cores (the sort-based
    versions took 0.29 s together).
    """
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    nv = int(n_vertices)
    open_face = np.zeros(f.shape[0], dtype=np.bool_)
    if f.shape[0] == 0:
        return TopologyCounts(0, 0, 0, 0, 0, 0, open_face)
    start, corner, nxt, prv = _corner_csr(f, nv)
    c = _topology_kernel(nv, start, corner, nxt, prv, open_face)
    return TopologyCounts(*(int(x) for x in c), open_face, (start, nxt, prv))


@njit(cache=True)
def _corner_csr(F, n_vertices):
    """Vertex -> corner incidence in CSR form, faces ascending per vertex.

    Per corner: ``corner`` (3 t + q), and the next and previous vertex of
    face t (contiguous, so the per-vertex passes never look F up again).
    """
    m = F.shape[0]
    start = np.zeros(n_vertices + 1, dtype=np.int64)
    for t in range(m):
        for q in range(3):
            start[F[t, q] + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    corner = np.empty(3 * m, dtype=np.int64)
    nxt = np.empty(3 * m, dtype=np.int64)
    prv = np.empty(3 * m, dtype=np.int64)
    for t in range(m):
        a = F[t, 0]
        b = F[t, 1]
        c = F[t, 2]
        i = fill[a]
        corner[i] = 3 * t
        nxt[i] = b
        prv[i] = c
        fill[a] = i + 1
        i = fill[b]
        corner[i] = 3 * t + 1
        nxt[i] = c
        prv[i] = a
        fill[b] = i + 1
        i = fill[c]
        corner[i] = 3 * t + 2
        nxt[i] = a
        prv[i] = b
        fill[c] = i + 1
    return start, corner, nxt, prv


@njit(cache=True, inline="always")
def _sort_pairs(key, val, n):
    # Insertion sort of (key, val) by key for the usual ~6-12 entries; argsort for big fans.
    if n <= 32:
        for r in range(1, n):
            kv = key[r]
            vv = val[r]
            q = r - 1
            while q >= 0 and key[q] > kv:
                key[q + 1] = key[q]
                val[q + 1] = val[q]
                q -= 1
            key[q + 1] = kv
            val[q + 1] = vv
    else:
        srt = np.argsort(key[:n], kind="mergesort")
        k2 = key[:n][srt]
        v2 = val[:n][srt]
        key[:n] = k2
        val[:n] = v2


@njit(cache=True, inline="always")
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def _topology_block(v0, v1, n_vertices, start, corner, nxt, prv, open_face, kmax, out):
    """The per-vertex work of :func:`_topology_kernel` for vertices v0..v1-1.

    At vertex v: the edges whose lower end is v (grouped by the other end:
    used once = boundary, more than twice = non-manifold, twice in the same
    direction = misoriented); the faces whose smallest index is v (grouped by
    the other two: duplicates); the fan of non-degenerate faces, linked
    across edges through v by a union-find (more than one group: a
    non-manifold vertex). O(k log k) per vertex of degree k, so huge fans
    (cone apices) stay cheap.
    """
    key = np.empty(2 * kmax + 2, dtype=np.int64)
    val = np.empty(2 * kmax + 2, dtype=np.int64)
    key2 = np.empty(kmax + 1, dtype=np.int64)
    val2 = np.empty(kmax + 1, dtype=np.int64)
    fk = np.empty(2 * kmax + 2, dtype=np.int64)
    fv = np.empty(2 * kmax + 2, dtype=np.int64)
    parent = np.empty(kmax + 1, dtype=np.int64)
    n_e = n_b = n_nm = n_mis = n_nmv = n_dup = 0
    for v in range(v0, v1):
        s0 = start[v]
        k = start[v + 1] - s0
        ne = 0  # edges with lower end v: (other end, 2 t + forward)
        nd = 0  # faces whose smallest index is v: (sorted rest, t)
        nf = 0  # non-degenerate faces of the fan: other ends per face
        for x in range(s0, s0 + k):
            c = corner[x]
            t = c // 3
            w = nxt[x]
            u = prv[x]
            if v <= w:  # v -> w (a self-loop v -> v is counted here, once)
                key[ne] = w
                val[ne] = 2 * t + (1 if v < w else 0)
                ne += 1
            if v < u:  # u -> v, seen from the lower end: backward
                key[ne] = u
                val[ne] = 2 * t
                ne += 1
            if v != w and v != u and w != u:
                fk[2 * nf] = w
                fv[2 * nf] = nf
                fk[2 * nf + 1] = u
                fv[2 * nf + 1] = nf
                parent[nf] = nf
                nf += 1
                if v < w and v < u:
                    key2[nd] = min(w, u) * n_vertices + max(w, u)
                    val2[nd] = t
                    nd += 1
            elif v <= w and v <= u:
                # Degenerate face with smallest index v: counted at one corner only
                # (the first occurrence of v in the face).
                q = c - 3 * t
                first = (q == 0) or (q == 1 and u != v) or (q == 2 and u != v and w != v)
                if first:
                    key2[nd] = min(w, u) * n_vertices + max(w, u)
                    val2[nd] = t
                    nd += 1
        _sort_pairs(key, val, ne)
        r = 0
        while r < ne:
            e = r + 1
            fw = val[r] & 1
            while e < ne and key[e] == key[r]:
                fw += val[e] & 1
                e += 1
            cnt = e - r
            n_e += 1
            if cnt == 1:
                n_b += 1
                open_face[val[r] >> 1] = True
            elif cnt > 2:
                n_nm += 1
            elif fw != 1:
                n_mis += 1
            r = e
        if nd > 1:
            _sort_pairs(key2, val2, nd)
            for r in range(1, nd):
                if key2[r] == key2[r - 1]:
                    n_dup += 1
        if nf > 1:
            _sort_pairs(fk, fv, 2 * nf)
            groups = nf
            for r in range(1, 2 * nf):
                if fk[r] != fk[r - 1]:
                    continue
                x = _find(parent, fv[r - 1])
                y = _find(parent, fv[r])
                if x != y:
                    parent[max(x, y)] = min(x, y)
                    groups -= 1
            if groups > 1:
                n_nmv += 1
    out[0] = n_e
    out[1] = n_b
    out[2] = n_nm
    out[3] = n_mis
    out[4] = n_nmv
    out[5] = n_dup


@njit(cache=True, parallel=True)
def _topology_kernel(n_vertices, start, corner, nxt, prv, open_face):
    """Counts (edges, boundary, non-manifold, misoriented edges, non-manifold
    vertices, duplicate faces), vertex blocks in parallel; marks in
    ``open_face`` the face of every boundary edge."""
    kmax = 0
    for v in range(n_vertices):
        kmax = max(kmax, start[v + 1] - start[v])
    n_chunks = 16
    per = (n_vertices + n_chunks - 1) // n_chunks
    acc = np.zeros((n_chunks, 6), dtype=np.int64)
    for ch in prange(n_chunks):
        _topology_block(ch * per, min((ch + 1) * per, n_vertices), n_vertices, start, corner, nxt, prv,
                        open_face, kmax, acc[ch])
    return acc.sum(axis=0)


@njit(cache=True, nogil=True)
def _any_corner_kernel(mask, F):
    """:func:`mcube.mesh.topology.any_corner` in one pass (numpy's three gathers take 4 ms on 850 k faces)."""
    out = np.empty(F.shape[0], dtype=np.bool_)
    for t in range(F.shape[0]):
        out[t] = mask[F[t, 0]] or mask[F[t, 1]] or mask[F[t, 2]]
    return out


@njit(cache=True, nogil=True)
def _grow_kernel(region, F, rings):
    """``rings`` rings of vertices added to ``region`` through shared faces (in place)."""
    for _ in range(rings):
        touching = _any_corner_kernel(region, F)
        for t in range(F.shape[0]):
            if touching[t]:
                region[F[t, 0]] = True
                region[F[t, 1]] = True
                region[F[t, 2]] = True
    return region


@njit(cache=True)
def _face_components_kernel(F, n_vertices):
    """Components of faces sharing a vertex: union-find over vertices (the lower root wins).

    Labels follow each component's lowest vertex index, the order of
    scipy.sparse.csgraph's labels renumbered to the components holding faces.
    """
    parent = np.arange(n_vertices)
    for t in range(F.shape[0]):
        for q in range(2):
            x = _find(parent, F[t, q])
            y = _find(parent, F[t, q + 1])
            if x < y:
                parent[y] = x
            elif y < x:
                parent[x] = y
    lab = np.full(n_vertices, -1, dtype=np.int64)
    m = F.shape[0]
    for t in range(m):
        lab[_find(parent, F[t, 0])] = 0
    n = 0
    for v in range(n_vertices):
        if lab[v] == 0:
            lab[v] = n
            n += 1
    out = np.empty(m, dtype=np.int64)
    for t in range(m):
        out[t] = lab[_find(parent, F[t, 0])]
    return n, out


def boundary_loops(faces: np.ndarray, n_vertices: int) -> int:
    """Number of holes: connected groups of boundary edges (edges used by one face)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = e[:, 0] * np.int64(n_vertices) + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    b = uniq[counts == 1]
    if b.size == 0:
        return 0
    lo, hi = b // n_vertices, b % n_vertices
    verts, idx = np.unique(np.concatenate([lo, hi]), return_inverse=True)
    g = coo_matrix((np.ones(b.size, np.int8), (idx[: b.size], idx[b.size:])), shape=(verts.size, verts.size))
    return int(connected_components(g, directed=False)[0])


def duplicate_face_count(faces: np.ndarray, n_vertices: int) -> int:
    """Faces that repeat an earlier face's vertex set (either winding)."""
    s = np.sort(faces, axis=1)
    if n_vertices < (1 << 21):
        # Three 21-bit indices pack into one int64: a 1-D unique is ~5x faster
        # than numpy's row-wise unique (topology.duplicate_faces).
        key = (s[:, 0] << 42) | (s[:, 1] << 21) | s[:, 2]
        key.sort()
        return int(np.count_nonzero(key[1:] == key[:-1]))
    return int(faces.shape[0] - np.unique(s, axis=0).shape[0])


def nonmanifold_vertex_count(faces: np.ndarray, n_vertices: int) -> int:
    """Vertices whose incident (non-degenerate) faces split into more than one edge-connected fan."""
    return topology_counts(faces, n_vertices).nonmanifold_vertices


def inconsistent_face_count(faces: np.ndarray, n_vertices: int) -> int:
    """Fewest faces to flip so every manifold edge is traversed once each way.

    Faces are two-coloured across edges shared by exactly two faces: the same
    colour where the edge is traversed in opposite directions, different where
    in the same direction. A connected "double cover" graph over (face, colour)
    does it without a Python loop. Per face-connected patch the minority
    colour is the count; 0 is returned when the winding cannot be made
    consistent at all (a Möbius-like patch), which the caller words apart.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = faces.shape[0]
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fid = np.tile(np.arange(m), 3)
    lo, hi = np.minimum(he[:, 0], he[:, 1]), np.maximum(he[:, 0], he[:, 1])
    key = lo * np.int64(n_vertices) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    two = starts[counts == 2]
    i, j = order[two], order[two + 1]
    same_dir = he[i, 0] == he[j, 0]  # same direction: the two faces disagree
    fi, fj = fid[i], fid[j]
    # Node (f, c) is 2f + c. Consistent edge: (fi,c)-(fj,c); misoriented: (fi,c)-(fj,1-c).
    flip = same_dir.astype(np.int64)
    rows = np.concatenate([2 * fi, 2 * fi + 1])
    cols = np.concatenate([2 * fj + flip, 2 * fj + 1 - flip])
    g = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(2 * m, 2 * m))
    _, lab = connected_components(g, directed=False)
    c0, c1 = lab[0::2], lab[1::2]
    if np.any(c0 == c1):
        return 0
    # Each patch is a pair of double-cover components {A, B}; faces whose colour-0
    # node is in A form one class. Count class sizes and take the smaller of each pair.
    size = np.bincount(c0, minlength=lab.max() + 1)
    partner = np.empty(lab.max() + 1, dtype=np.int64)
    partner[c0] = c1
    seen = np.unique(c0)
    total = 0
    for a in seen:  # one entry per (patch, class): few, not per face
        b = partner[a]
        if size[a] <= size[b] and (size[a] < size[b] or a < b):
            total += int(size[a])
    return total


def _closed_negative_shells(vol6, shell_of_face, n_shells, open_face) -> np.ndarray:
    """Labels of the closed shells with negative signed volume.

    Open shells (a face with a boundary edge) have no meaningful volume sign
    and are left to the "open edges" problem.
    """
    shell_vol = np.bincount(shell_of_face, weights=vol6, minlength=n_shells) / 6.0
    if not np.any(shell_vol < 0):
        return np.zeros(0, dtype=np.int64)
    open_shell = np.zeros(n_shells, dtype=bool)
    open_shell[shell_of_face[open_face]] = True
    return np.flatnonzero((shell_vol < 0) & ~open_shell)


@njit(cache=True)
def _largest_face_per_shell(area2, shell_of_face, n_shells):
    """Index of the largest face of each shell (ties: the last; NaN counts as largest, as in a sort)."""
    best = np.full(n_shells, -1, dtype=np.int64)
    for t in range(area2.shape[0]):
        s = shell_of_face[t]
        b = best[s]
        if b < 0 or np.isnan(area2[t]) or (not np.isnan(area2[b]) and area2[t] >= area2[b]):
            best[s] = t
    return best


def _count_cavities(v, f, area2, shell_of_face, n_shells, neg, bvh, finite, o) -> int:
    """How many of the closed inward-facing shells ``neg`` are cavity walls.

    A closed shell with negative signed volume is a cavity wall when it lies
    inside the rest of the mesh (winding number >= 1 there, by ray casting),
    and an inside-out body otherwise. The winding number of the *other*
    shells is constant on a shell that does not cross them, so the centroid
    of its largest face is a fine probe.
    """
    best = _largest_face_per_shell(area2, shell_of_face, n_shells)
    k = best[neg]
    # Centroids as the face geometry saw them (about o, non-finite vertices at 0).
    vf = [np.where(finite[f[k, q], None], v[f[k, q]], 0.0) - o + o for q in range(3)]
    probes = (vf[0] + vf[1] + vf[2]) / 3.0
    wn = winding_numbers(v, f, probes, shell_of_face=shell_of_face, probe_shells=neg, bvh=bvh)
    return int(np.count_nonzero(wn >= 1))


@njit(cache=True)
def _ray_winding(V, F, NB, logp, leaf, shell, own, p, d):
    """Signed crossings of the ray p + t d (t > 0) with faces not of shell `own`: the winding number."""
    pp = 1 << logp
    m = F.shape[0]
    stack = np.empty(2 * logp + 4, dtype=np.int64)
    stack[0] = 1
    top = 1
    w = 0
    inv = np.empty(3)
    for k in range(3):
        inv[k] = 1.0 / d[k] if d[k] != 0 else np.inf
    while top > 0:
        top -= 1
        n = stack[top]
        if NB[n, 0] > NB[n, 3]:
            # An empty subtree (inverted box): the slab test below would pass
            # it (both slab ends swap to +-inf) and the ray would walk every
            # empty leaf under it - 49 k of them for some probes of the CT.
            continue
        # Slab test of the ray against the node box.
        tmin = 0.0
        tmax = np.inf
        for k in range(3):
            t1 = (NB[n, k] - p[k]) * inv[k]
            t2 = (NB[n, k + 3] - p[k]) * inv[k]
            if t1 > t2:
                t1, t2 = t2, t1
            tmin = max(tmin, t1)
            tmax = min(tmax, t2)
        if not tmin <= tmax:
            continue
        if n < pp:
            stack[top] = 2 * n
            stack[top + 1] = 2 * n + 1
            top += 2
            continue
        i0 = (n - pp) * leaf
        for i in range(i0, min(i0 + leaf, m)):
            if shell[i] == own:
                continue
            a, b, c = F[i, 0], F[i, 1], F[i, 2]
            # Moller-Trumbore, in scalars (no temporary arrays).
            e1x, e1y, e1z = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
            e2x, e2y, e2z = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
            hx = d[1] * e2z - d[2] * e2y
            hy = d[2] * e2x - d[0] * e2z
            hz = d[0] * e2y - d[1] * e2x
            det = e1x * hx + e1y * hy + e1z * hz
            if det == 0.0:
                continue
            sx, sy, sz = p[0] - V[a, 0], p[1] - V[a, 1], p[2] - V[a, 2]
            u = (sx * hx + sy * hy + sz * hz) / det
            if u < 0.0 or u > 1.0:
                continue
            qx = sy * e1z - sz * e1y
            qy = sz * e1x - sx * e1z
            qz = sx * e1y - sy * e1x
            vv = (d[0] * qx + d[1] * qy + d[2] * qz) / det
            if vv < 0.0 or u + vv > 1.0:
                continue
            if (e2x * qx + e2y * qy + e2z * qz) / det <= 0.0:
                continue
            # Leaving an outward face (d . n > 0, i.e. det < 0) counts +1, entering -1.
            w += 1 if det < 0 else -1
    return w


@njit(cache=True, parallel=True)
def _winding_kernel(V, F, NB, logp, leaf, shell, own, P, dirs):
    """Median of the three rays' winding numbers per probe, probes in parallel.

    The third ray is cast only when the first two disagree (the median of
    three equals two that agree)."""
    out = np.empty(P.shape[0], dtype=np.int64)
    for n in prange(P.shape[0]):
        w0 = _ray_winding(V, F, NB, logp, leaf, shell, own[n], P[n], dirs[0])
        w1 = _ray_winding(V, F, NB, logp, leaf, shell, own[n], P[n], dirs[1])
        if w0 == w1:
            out[n] = w0
        else:
            w2 = _ray_winding(V, F, NB, logp, leaf, shell, own[n], P[n], dirs[2])
            out[n] = max(min(w0, w1), min(max(w0, w1), w2))
    return out


def winding_numbers(vertices, faces, points, *, shell_of_face=None, probe_shells=None, bvh=None) -> np.ndarray:
    """Winding number of the mesh around each point, by ray casting (3 rays, median).

    When ``probe_shells`` is given, point ``n`` ignores the faces of shell
    ``probe_shells[n]`` (labels of ``shell_of_face``): the winding number of
    the rest of the mesh around a point on that shell. Rays go in three
    fixed, irrational-ish directions; the median guards against a ray grazing
    an edge and counting a face twice or not at all. ``bvh``: a prebuilt
    :class:`~mcube.mesh.selfintersect.TriangleBVH` of these faces.
    """
    from .selfintersect import LEAF, TriangleBVH

    if bvh is None:
        bvh = TriangleBVH(vertices, faces)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if shell_of_face is None or probe_shells is None:
        shell = np.zeros(len(faces), dtype=np.int64)
        own = np.full(len(pts), -1, dtype=np.int64)
    else:
        shell = np.ascontiguousarray(np.asarray(shell_of_face, dtype=np.int64)[bvh.order])
        own = np.ascontiguousarray(probe_shells, dtype=np.int64)
    dirs = np.array([[0.5773, 0.5774, 0.5775], [-0.6, 0.3001, 0.7416], [0.2673, -0.8018, 0.5347]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    return _winding_kernel(v, bvh.faces, bvh.node_box, bvh.log2_leaves, LEAF, shell, own, pts, dirs)
