"""Print-readiness check: is a mesh a valid solid a slicer will accept as is?

:func:`check_mesh` is the engine of ``mcube check`` and the final validation
of every ``mcube extract``. A mesh is print-ready when it is non-empty, every
edge is shared by exactly two faces traversing it in opposite directions,
every vertex has a single fan of faces, no face is degenerate or duplicated,
no two faces intersect, and every shell faces outward - except cavity walls:
an inward-facing shell that lies inside an outward one (a hollowed part, a
bone's marrow space) is a legitimate cavity.

The top of the mesh layer: it composes the topology counts
(:mod:`mcube.mesh.topology`), the search tree (:mod:`mcube.mesh.bvh`) and the
exact pair tests (:mod:`mcube.mesh.selfintersect`), and adds its own passes
in C (``native/check.c``): extents, per-face volume/area/degeneracy in one
pass about the centroid, and the cavity test's ray-cast winding numbers. One
tree serves the cavity test and the intersection test, and one vertex ->
corner incidence the topology counts and the flat-fan test. The per-face,
per-vertex and search passes run on all cores; the serial ones (incidence,
welding, components, extents) take about a tenth of the time. Of the rest,
the pair search is about half and the tree's kd ordering a sixth.
See tests/test_check.py::test_million_face_timing (MCUBE_BENCH=1).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..model import Mesh
from ..native import F64, I64, U8, f64, i64, kernel, parallel
from .bvh import TriangleBVH
from .selfintersect import count_self_intersections, self_intersections, star_vertices
from .topology import (boundary_loops, canonical_vertex_ids, face_components, finite_rows, inconsistent_face_count,
                       topology_counts)

__all__ = ["CheckResult", "check_mesh", "winding_numbers"]

_extents_kernel = kernel("chk_extents", [F64, i64, I64, i64, U8, U8, F64, F64], i64)
_face_geometry_kernel = kernel("chk_face_geometry", [F64, I64, U8, F64, f64, i64, i64, F64, F64, U8])
_largest_face = kernel("chk_largest_face_per_shell", [F64, I64, i64, I64])
_winding_kernel = kernel("chk_winding", [F64, I64, i64, F64, i64, I64, I64, F64, F64, i64, i64, I64])

#: Faces per thread of the per-face pass at least.
_MIN_ROWS = 20_000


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
    n_shells, shell_of_face = face_components(f, nv)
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


def _extents(v, f, finite):
    """Used finite vertices (bool), their bounding box (2, 3) and count, and the
    largest side of the finite vertices' box (the degenerate-area scale)."""
    used = np.zeros(v.shape[0], dtype=np.bool_)
    box = np.empty((2, 3))
    scale = np.zeros(1)
    n_used = _extents_kernel(v, v.shape[0], f, f.shape[0], finite.view(np.uint8), used.view(np.uint8), box, scale)
    return used, box, int(n_used), float(scale[0])


def _face_geometry(v, f, finite, o, scale):
    """Six times the signed volume of the tetrahedron (o, face) and twice the
    area of each face (non-finite vertices at 0), and the degenerate mask."""
    m = f.shape[0]
    vol6, area2, deg = np.empty(m), np.empty(m), np.empty(m, dtype=np.bool_)
    o = np.ascontiguousarray(o, dtype=np.float64)
    fin = finite.view(np.uint8)
    parallel(lambda a, b: _face_geometry_kernel(v, f, fin, o, float(scale), a, b, vol6, area2, deg.view(np.uint8)),
             m, min_items=_MIN_ROWS)
    return vol6, area2, deg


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


def _largest_face_per_shell(area2, shell_of_face, n_shells):
    """Index of the largest face of each shell (ties: the last; NaN counts as largest, as in a sort)."""
    best = np.full(n_shells, -1, dtype=np.int64)
    _largest_face(np.ascontiguousarray(area2, dtype=np.float64), np.ascontiguousarray(shell_of_face, dtype=np.int64),
                  len(area2), best)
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


def winding_numbers(vertices, faces, points, *, shell_of_face=None, probe_shells=None, bvh=None) -> np.ndarray:
    """Winding number of the mesh around each point, by ray casting (3 rays, median).

    When ``probe_shells`` is given, point ``n`` ignores the faces of shell
    ``probe_shells[n]`` (labels of ``shell_of_face``): the winding number of
    the rest of the mesh around a point on that shell. Rays go in three
    fixed, irrational-ish directions; the median guards against a ray grazing
    an edge and counting a face twice or not at all. ``bvh``: a prebuilt
    :class:`~mcube.mesh.bvh.TriangleBVH` of these faces.
    """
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
    out = np.empty(len(pts), dtype=np.int64)
    parallel(lambda a, b: _winding_kernel(v, bvh.faces, len(bvh.faces), bvh.node_box, bvh.log2_leaves, shell, own, pts,
                                          dirs, a, b, out), len(pts))
    return out
