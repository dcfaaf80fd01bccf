"""Print-readiness check: is a mesh a valid solid a slicer will accept as is?

:func:`check_mesh` is the engine of ``mcube check`` and the final validation
of every ``mcube extract``. A mesh is print-ready when it is non-empty, every
edge is shared by exactly two faces traversing it in opposite directions,
every vertex has a single fan of faces, no face is degenerate or duplicated,
no two faces intersect, and every shell faces outward - except cavity walls:
an inward-facing shell that lies inside an outward one (a hollowed part, a
bone's marrow space) is a legitimate cavity.

Cost, after the one-off numba compilation (cached on disk): 2.4-3.3 s of CPU
for 0.85-1.1 M-face marching-cubes meshes (a CT bone with 342 cavities, a
gyroid), about a third of it the self-intersection test, which runs on both
cores; wall time 5.8-9 s measured with the shared 2-core machine at load 6-8.
See tests/test_check.py::test_million_face_timing (MCUBE_BENCH=1).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from numba import njit

from .model import Mesh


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


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def check_mesh(mesh: Mesh | list[Mesh], *, intersections: bool = True) -> CheckResult | list[CheckResult]:
    """Check a mesh (or each body of a multi-body file) for print-readiness.

    Parameters
    ----------
    mesh : Mesh or list of Mesh
        A list (a multi-body 3MF) is checked body by body.
    intersections : bool
        Run the self-intersection test (the most expensive part).

    Returns
    -------
    CheckResult or list of CheckResult
    """
    if isinstance(mesh, (list, tuple)):
        return [check_mesh(m, intersections=intersections) for m in mesh]
    t0 = time.perf_counter()
    res = _check(mesh, intersections)
    res.name = mesh.name
    res.print_ready = not res.problems
    res.seconds = round(time.perf_counter() - t0, 4)
    return res


def _check(mesh: Mesh, intersections: bool) -> CheckResult:
    from .selfintersect import TriangleBVH, canonical_vertex_ids, count_self_intersections
    from .topology import edge_stats, face_components

    v, f = mesh.vertices, mesh.faces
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
    finite = np.all(np.isfinite(v), axis=1)
    res.nonfinite_vertices = int(nv - finite.sum())
    if res.nonfinite_vertices:
        probs.append(f"{_plural(res.nonfinite_vertices, 'vertex', 'vertices')} with non-finite coordinates")
    used = np.zeros(nv, dtype=bool)
    used[f.ravel()] = True
    used &= finite
    if used.any():
        res.bbox_mm = [v[used].min(axis=0).tolist(), v[used].max(axis=0).tolist()]

    es = edge_stats(f, nv)
    res.boundary_edges, res.nonmanifold_edges = es.boundary_edges, es.nonmanifold_edges
    res.misoriented_edges = es.misoriented_edges
    if es.boundary_edges:
        res.holes = boundary_loops(f, nv)
        probs.append(f"{_plural(es.boundary_edges, 'open edge')} ({_plural(res.holes, 'hole')})")
    if es.nonmanifold_edges:
        probs.append(f"{_plural(es.nonmanifold_edges, 'non-manifold edge')}")
    res.nonmanifold_vertices = nonmanifold_vertex_count(f, nv)
    if res.nonmanifold_vertices:
        probs.append(f"{_plural(res.nonmanifold_vertices, 'non-manifold vertex', 'non-manifold vertices')}")
    if es.misoriented_edges:
        res.inconsistent_faces = inconsistent_face_count(f, nv)
        n = res.inconsistent_faces
        probs.append(f"{_plural(n, 'face')} wound inconsistently" if n else
                     f"{_plural(es.misoriented_edges, 'edge')} with inconsistent winding (non-orientable)")
    # Per-face geometry once, about the centroid (patient coordinates sit far
    # from the origin): triple products for volumes, cross products for areas.
    vf = np.where(finite[:, None], v, 0.0)
    o = vf[used].mean(axis=0) if used.any() else np.zeros(3)
    a, b, c = vf[f[:, 0]] - o, vf[f[:, 1]] - o, vf[f[:, 2]] - o
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    # Same criterion as mcube.topology.degenerate_faces (scale from finite vertices).
    scale = float(np.ptp(v[finite], axis=0).max()) if finite.any() else 0.0
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    deg = rep | (area2**2 <= (1e-12 * scale * scale) ** 2)
    res.degenerate_faces = int(deg.sum())
    if res.degenerate_faces:
        probs.append(f"{_plural(res.degenerate_faces, 'degenerate face')}")
    res.duplicate_faces = duplicate_face_count(f, nv)
    if res.duplicate_faces:
        probs.append(f"{_plural(res.duplicate_faces, 'duplicated face')}")

    res.volume_mm3 = float(vol6.sum() / 6.0)
    res.area_mm2 = float(area2.sum() / 2.0)
    n_shells, shell_of_face = face_components(f, nv)
    res.shells = n_shells
    bvh = TriangleBVH(v, f)  # shared by the cavity test and the self-intersection test
    inverted, cavities = _inverted_shells(v, f, vol6, area2, a + o, b + o, c + o, shell_of_face, n_shells, nv, bvh)
    res.inverted_shells, res.cavities = inverted, cavities
    if inverted:
        probs.append("inward-facing (negative volume)" if n_shells == 1
                     else f"{_plural(inverted, 'inward-facing shell')} (negative volume)")

    if intersections:
        res.self_intersections = count_self_intersections(v, f, weld=False, bvh=bvh)
        if res.self_intersections:
            probs.append(f"{_plural(res.self_intersections, 'self-intersecting face pair')}")
    else:
        res.self_intersections = None
    return res


# --------------------------------------------------------------------------
# Topology counts not in mcube.topology (or faster than its general versions)
# --------------------------------------------------------------------------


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


@njit(cache=True)
def _nonmanifold_vertices_kernel(F, n_vertices):
    """Vertices whose incident faces split into more than one edge-connected fan.

    Per vertex, faces are linked when they share an edge through the vertex
    (same other endpoint); a manifold vertex has one group. O(k log k) per
    vertex of degree k, so huge fans (cone apices) stay cheap.
    """
    m = F.shape[0]
    deg = np.zeros(n_vertices + 1, dtype=np.int64)
    for t in range(m):
        a, b, c = F[t, 0], F[t, 1], F[t, 2]
        if a == b or b == c or a == c:
            continue  # degenerate index triples have no fan to speak of
        deg[a + 1] += 1
        deg[b + 1] += 1
        deg[c + 1] += 1
    start = np.cumsum(deg)
    fill = start[:-1].copy()
    inc = np.empty(start[-1], dtype=np.int64)
    for t in range(m):
        a, b, c = F[t, 0], F[t, 1], F[t, 2]
        if a == b or b == c or a == c:
            continue
        for v in (a, b, c):
            inc[fill[v]] = t
            fill[v] += 1
    kmax = 0
    for v in range(n_vertices):
        kmax = max(kmax, start[v + 1] - start[v])
    other = np.empty(2 * kmax, dtype=np.int64)
    owner = np.empty(2 * kmax, dtype=np.int64)
    parent = np.empty(kmax, dtype=np.int64)
    bad = 0
    for v in range(n_vertices):
        s0 = start[v]
        k = start[v + 1] - s0
        if k < 2:
            continue
        for x in range(k):
            t = inc[s0 + x]
            n = 0
            for q in range(3):
                w = F[t, q]
                if w != v:
                    other[2 * x + n] = w
                    owner[2 * x + n] = x
                    n += 1
            parent[x] = x
        # Sort (other, owner) by other. Insertion sort for the usual ~6-face
        # fans (np.argsort's allocation per vertex costs more than the sort),
        # argsort for big fans (cone apices) to stay O(k log k).
        if k <= 32:
            for r in range(1, 2 * k):
                ov = other[r]
                ow = owner[r]
                q = r - 1
                while q >= 0 and other[q] > ov:
                    other[q + 1] = other[q]
                    owner[q + 1] = owner[q]
                    q -= 1
                other[q + 1] = ov
                owner[q + 1] = ow
        else:
            srt = np.argsort(other[: 2 * k], kind="mergesort")
            o2 = other[: 2 * k][srt]
            w2 = owner[: 2 * k][srt]
            other[: 2 * k] = o2
            owner[: 2 * k] = w2
        for r in range(1, 2 * k):
            i = r - 1
            j = r
            if other[i] != other[j]:
                continue
            # union(owner[i], owner[j])
            x = owner[i]
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            y = owner[j]
            while parent[y] != y:
                parent[y] = parent[parent[y]]
                y = parent[y]
            if x != y:
                parent[max(x, y)] = min(x, y)
        roots = 0
        for x in range(k):
            if parent[x] == x:
                roots += 1
        if roots > 1:
            bad += 1
    return bad


def nonmanifold_vertex_count(faces: np.ndarray, n_vertices: int) -> int:
    """Same count as :func:`mcube.topology.nonmanifold_vertices`, ~20x faster on big meshes."""
    return int(_nonmanifold_vertices_kernel(np.ascontiguousarray(faces, dtype=np.int64), int(n_vertices)))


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


def _inverted_shells(v, f, vol6, area2, a, b, c, shell_of_face, n_shells, n_vertices, bvh) -> tuple[int, int]:
    """(inward-facing shells that are not cavities, cavity shells).

    A closed shell with negative signed volume is a cavity wall when it lies
    inside the rest of the mesh (winding number >= 1 there, by ray casting),
    and an inside-out body otherwise. Open shells have no meaningful volume
    sign and are left to the "open edges" problem.
    """
    from .topology import directed_edges

    shell_vol = np.bincount(shell_of_face, weights=vol6, minlength=n_shells) / 6.0
    if not np.any(shell_vol < 0):
        return 0, 0
    # Shell closedness: a shell with a boundary edge (used by one face) is open.
    he = directed_edges(f)
    key = np.minimum(he[:, 0], he[:, 1]) * np.int64(n_vertices) + np.maximum(he[:, 0], he[:, 1])
    order = np.argsort(key, kind="stable")
    ks = key[order]
    single = np.ones(ks.size, dtype=bool)
    single[1:] &= ks[1:] != ks[:-1]
    single[:-1] &= ks[:-1] != ks[1:]
    open_shell = np.zeros(n_shells, dtype=bool)
    open_shell[np.tile(shell_of_face, 3)[order[single]]] = True
    neg = np.flatnonzero((shell_vol < 0) & ~open_shell)
    if neg.size == 0:
        return 0, 0
    if n_shells == 1:
        return 1, 0
    # The winding number of the *other* shells is constant on a shell that
    # does not cross them, so the centroid of its largest face is a fine probe.
    order = np.lexsort((area2, shell_of_face))
    last = np.r_[np.flatnonzero(np.diff(shell_of_face[order])), order.size - 1]
    best = order[last]  # largest face of each shell, shells in label order
    k = best[neg]
    probes = (a[k] + b[k] + c[k]) / 3.0
    wn = winding_numbers(v, f, probes, shell_of_face=shell_of_face, probe_shells=neg, bvh=bvh)
    cav = int(np.count_nonzero(wn >= 1))
    return int(neg.size - cav), cav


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


def winding_numbers(vertices, faces, points, *, shell_of_face=None, probe_shells=None, bvh=None) -> np.ndarray:
    """Winding number of the mesh around each point, by ray casting (3 rays, median).

    When ``probe_shells`` is given, point ``n`` ignores the faces of shell
    ``probe_shells[n]`` (labels of ``shell_of_face``): the winding number of
    the rest of the mesh around a point on that shell. Rays go in three
    fixed, irrational-ish directions; the median guards against a ray grazing
    an edge and counting a face twice or not at all. ``bvh``: a prebuilt
    :class:`~mcube.selfintersect.TriangleBVH` of these faces.
    """
    from .selfintersect import LEAF, TriangleBVH

    if bvh is None:
        bvh = TriangleBVH(vertices, faces)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if shell_of_face is None or probe_shells is None:
        shell = np.zeros(len(faces), dtype=np.int64)
        own = np.full(len(pts), -1, dtype=np.int64)
    else:
        shell = np.ascontiguousarray(np.asarray(shell_of_face, dtype=np.int64)[bvh.order])
        own = np.asarray(probe_shells, dtype=np.int64)
    dirs = np.array([[0.5773, 0.5774, 0.5775], [-0.6, 0.3001, 0.7416], [0.2673, -0.8018, 0.5347]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    out = np.empty(len(pts), dtype=np.int64)
    for n, p in enumerate(pts):  # per probe point (one per inward shell), not per face
        w = [_ray_winding(v, bvh.faces, bvh.node_box, bvh.log2_leaves, LEAF, shell, own[n], p, d) for d in dirs]
        out[n] = int(np.median(w))
    return out
