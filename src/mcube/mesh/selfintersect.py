"""Triangle-triangle self-intersection detection for print-readiness checks.

manifold3d (checked, v3) exposes no self-intersection query (only ``status``
of an input mesh and ``min_gap`` between two solids), so this module does it
itself: the bounding volume hierarchy of :mod:`mcube.mesh.bvh` as the broad
phase, and orientation-predicate tests as the narrow phase, both in C
(``native/selfintersect.c``).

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
between (an exact fallback inside the filter would decide nothing the plane
tolerance has not already decided, and would change verdicts). Tested against
a linear-programming reference on random pairs. The C code fixes the
operation order of every expression and is built without FMA contraction, so
the pairs are the same on every machine and thread count.

Incremental use
---------------
``self_intersections(V, F, among=faces, bvh=bvh)`` returns exactly the pairs
of the full result that involve one of ``faces``, searching the tree from
those faces only (a guard re-checking what it touched). On the 848 k-face
CT surface the full search is ~5.5 M narrow-phase tests, three quarters of
them neighbours sharing one vertex.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..native import F64, I64, U8, f64, i64, kernel, parallel
from .bvh import TriangleBVH, checked_faces
from .topology import Incidence, canonical_vertex_ids, vertex_face_incidence

__all__ = ["count_self_intersections", "self_intersections", "star_vertices", "triangles_intersect"]

_TREE = [F64, I64, I64, F64, F64, U8, U8, F64, F64, i64, i64]  # V, F, CF, NRM, TOL, STAR, skip, TB, NB, logp, m
_run = kernel("si_run", _TREE + [I64, i64, I64, I64, i64, i64, i64, i64, I64])
_run_subset = kernel("si_run_subset", _TREE + [I64, i64, U8, I64, I64, i64, i64, i64, I64])
_tri_tri = kernel("si_tri_tri", [F64, I64, I64, F64, F64, U8, i64, i64], i64)
_face_geometry = kernel("si_face_geometry", [F64, I64, i64, i64, F64, F64])
_renumber = kernel("si_renumber", [F64, i64, I64, i64, I64], f64)
_prepare_vertices = kernel("si_prepare_vertices", [F64, I64, U8, i64, i64, i64, F64, U8])
_prepare_faces = kernel("si_prepare_faces", [F64, I64, I64, I64, i64, F64, f64, i64, i64, I64, I64, F64, F64, U8])
_star = kernel("si_star", [F64, I64, I64, I64, I64, i64, i64, U8])

#: Work items go to this many strided chunks (``CHUNKS`` in the C file), so
#: every thread gets a fair share of the few expensive items (the items are
#: in tree order, and contiguous halves measured 0.646 s vs 0.005 s of work
#: on the 848 k-face CT surface).
_CHUNKS = 64
#: Depth of the node pairs handed to the parallel search (a few thousand items).
_WORK_DEPTH = 7
#: Pairs each work item can list in the one-pass search (:meth:`_Prepared.all_pairs`).
_SLOT = 8
#: Subsets larger than this fraction of the faces use the full traversal.
_SUBSET_FULL = 0.15
#: Rows per thread of the set-up passes at least.
_MIN_ROWS = 20_000


@lru_cache(maxsize=64)
def _work_items(logp: int, depth: int) -> np.ndarray:
    """Node pairs (a, b) at ``depth`` whose traversals together cover the whole tree.

    Self pairs of the 2^depth nodes plus the cross pairs of every ancestor's
    two children, expanded down to ``depth``, in depth-first child order.
    """
    items = np.array([[1, 1]], dtype=np.int64)
    for _ in range(min(depth, logp)):
        a, b = items[:, :1], items[:, 1:]
        self_pair = (a == b)[:, 0]
        kids = np.stack([np.c_[2 * a, 2 * b], np.c_[2 * a, 2 * b + 1], np.c_[2 * a + 1, 2 * b],
                         np.c_[2 * a + 1, 2 * b + 1]], axis=1)
        # a self pair (a, a) has children (2a, 2a), (2a+1, 2a+1), (2a, 2a+1)
        kids[self_pair, 1] = kids[self_pair, 3]
        kids[self_pair, 2] = np.c_[2 * a[self_pair], 2 * a[self_pair] + 1]
        keep = np.ones((len(items), 4), dtype=bool)
        keep[self_pair, 3] = False
        items = kids[keep]
    items.flags.writeable = False
    return np.ascontiguousarray(items)


class _Prepared:
    """Everything the kernels need, in tree order with locality-ordered vertices.

    Faces with no usable plane are skipped: repeated (canonical) index,
    non-finite coordinates, or the area criterion of topology.degenerate_faces.
    With ``weld``, canonical ids (and ``star``) stay in the input numbering;
    without, the faces' own ids are the canonical ones.
    """

    def __init__(self, vertices, faces, weld=True, bvh=None, star=None):
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = checked_faces(faces, v.shape[0])
        if bvh is None:
            bvh = TriangleBVH(v, f)
        elif bvh.faces.shape != f.shape:
            raise ValueError("bvh was built for other faces")
        n, m = v.shape[0], f.shape[0]
        canon = canonical_vertex_ids(v) if weld else np.zeros(0, dtype=np.int64)
        if star is None:
            star = np.zeros(n, dtype=np.bool_)
        elif star.shape != (n,) or star.dtype != np.bool_:
            raise ValueError(f"star: a bool mask with one entry per vertex ({n})")
        star = np.ascontiguousarray(star).view(np.uint8)
        new = np.empty(n, dtype=np.int64)
        scale = _renumber(v, n, bvh.faces, m, new)
        vn = np.empty_like(v)
        st = star if weld else np.empty(n, dtype=np.uint8)
        parallel(lambda a, b: _prepare_vertices(v, new, star, int(weld), a, b, vn, st), n, min_items=_MIN_ROWS)
        fn = np.empty((m, 3), dtype=np.int64)
        cf = np.empty((m, 3), dtype=np.int64) if weld else fn
        nrm, tol, skip = np.empty((m, 4)), np.empty(m), np.empty(m, dtype=np.uint8)
        parallel(lambda a, b: _prepare_faces(vn, bvh.faces, new, canon, int(weld), bvh.tri_box, scale, a, b,
                                             fn, cf, nrm, tol, skip), m, min_items=_MIN_ROWS)
        self.v, self.f, self.cf, self.nrm, self.tol, self.skip, self.star = vn, fn, cf, nrm, tol, skip, st
        self.bvh = bvh
        self.items = _work_items(bvh.log2_leaves, _WORK_DEPTH)

    def args(self):
        b = self.bvh
        return (self.v, self.f, self.cf, self.nrm, self.tol, self.star, self.skip, b.tri_box, b.node_box,
                b.log2_leaves, self.f.shape[0])

    def _search(self, offsets, out, slot):
        n = self.items.shape[0]
        counts = np.zeros(n, dtype=np.int64)
        args = self.args()
        parallel(lambda a, b: _run(*args, self.items, n, offsets, out, out.shape[0], slot, a, b, counts), _CHUNKS)
        return counts

    def counts(self):
        """Intersecting pairs per work item."""
        n = self.items.shape[0]
        return self._search(np.zeros(n, dtype=np.int64), np.empty((0, 2), dtype=np.int64), 0)

    def pairs(self, counts):
        """All pairs, in tree order (i, j), given the per-item counts of the first pass."""
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        out = np.empty((int(counts.sum()), 2), dtype=np.int64)
        self._search(offsets, out, 0)
        return out

    def all_pairs(self):
        """``(counts, pairs)`` in one traversal when every work item finds at most
        :data:`_SLOT` pairs (a print-ready or nearly print-ready mesh), else two."""
        n = self.items.shape[0]
        out = np.empty((n * _SLOT, 2), dtype=np.int64)
        counts = self._search(np.zeros(n, dtype=np.int64), out, _SLOT)
        if counts.max(initial=0) > _SLOT:
            return counts, self.pairs(counts)
        filled = np.arange(_SLOT)[None, :] < counts[:, None]
        return counts, out.reshape(n, _SLOT, 2)[filled]

    def _subset_search(self, sub, in_sub, offsets, out):
        counts = np.zeros(sub.size, dtype=np.int64)
        args = self.args()
        parallel(lambda a, b: _run_subset(*args, sub, sub.size, in_sub, offsets, out, out.shape[0], a, b, counts),
                 _CHUNKS, min_items=max(1, _CHUNKS * 128 // max(sub.size, 1)))
        return counts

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
        in_sub = np.zeros(m, dtype=np.uint8)
        in_sub[sub] = 1
        none = np.empty((0, 2), dtype=np.int64)
        if sub.size > _SUBSET_FULL * m:
            # A query per face descends from the root (~5 us per face on the CT
            # surface, 7x the dual-tree traversal's share): for big subsets
            # the full traversal, filtered, is cheaper and finds the same pairs.
            counts, pairs = self.all_pairs()
            pairs = pairs[in_sub.view(bool)[pairs].any(axis=1)]
            return np.array([len(pairs)]), pairs
        counts = self._subset_search(sub, in_sub, np.zeros(sub.size, dtype=np.int64), none)
        if count_only or counts.sum() == 0:
            return counts, none
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        out = np.empty((int(counts.sum()), 2), dtype=np.int64)
        self._subset_search(sub, in_sub, offsets, out)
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
        the caller has welded already.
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
        cannot meet (on the decimated CT bone surface a third less time).
        Same result.

    Returns
    -------
    ndarray, shape (K, 2), int64
        Original face indices ``(i, j)`` with ``i < j``, sorted. With
        ``among``: exactly the rows of the full result that contain a face
        of the subset.

    Notes
    -----
    See the module docstring for what counts (adjacent faces included) and the
    precision argument. Degenerate faces are skipped.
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
    of the first neighbour); a fan with a sector thinner than 1e-6 (sine of
    its projected angle) or a direction that close to a sector edge is left
    to the full test, as are fans of more than 64 faces (the closed-fan test
    is quadratic), non-manifold, open and non-finite fans. Folded fans (a
    decimation's fold-over) wind twice or have a clockwise face, and fail.

    ``incidence``: the :class:`~mcube.mesh.topology.Incidence` of these
    faces (or its ``(start, nxt, prv)``), when the caller has it. ``only``:
    the vertices to examine (int array; the rest come out False), e.g. those
    of the faces an incremental check searches from.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    n = v.shape[0]
    if incidence is None:
        incidence = vertex_face_incidence(checked_faces(faces, n), n)
    if isinstance(incidence, Incidence):
        start, nxt, prv = incidence.start, incidence.nxt, incidence.prv
    else:
        start, nxt, prv = (np.ascontiguousarray(a, dtype=np.int64) for a in incidence)
    if start.shape != (n + 1,):
        raise ValueError(f"incidence: not of {n} vertices")
    todo = np.arange(n, dtype=np.int64) if only is None else np.unique(np.asarray(only, dtype=np.int64))
    if todo.size and (todo[0] < 0 or todo[-1] >= n):
        raise ValueError(f"only: vertex indices must lie in [0, {n})")
    star = np.zeros(n, dtype=np.bool_)
    parallel(lambda a, b: _star(v, start, nxt, prv, todo, a, b, star.view(np.uint8)), todo.size,
             min_items=_MIN_ROWS)
    return star


def triangles_intersect(vertices: np.ndarray, face_a, face_b) -> bool:
    """The narrow-phase test for one pair of faces (exposed for tests and debugging)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = checked_faces(np.array([face_a, face_b], dtype=np.int64), v.shape[0])
    ct = np.ascontiguousarray(canonical_vertex_ids(v)[t])
    nrm, tol = np.empty((2, 4)), np.empty(2)
    _face_geometry(v, t, 0, 2, nrm, tol)
    return bool(_tri_tri(v, t, ct, nrm, tol, np.zeros(v.shape[0], dtype=np.uint8), 0, 1))
