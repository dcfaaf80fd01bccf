"""A bounding volume hierarchy over triangles, shared by the geometry searches.

The self-intersection test (:mod:`mcube.mesh.selfintersect`), the cavity
winding numbers of :mod:`mcube.mesh.check` and the nearest-point queries of
:mod:`mcube.mesh.deviation` all walk the same tree, through its arrays (see
:class:`TriangleBVH`; their layout is part of the interface). Triangles are
ordered by recursive median splits of their centroids, so every node of the
implicit complete binary tree is a kd-tree cell with a tight box (a Morton
order split at index medians gave leaf boxes up to 155 mm wide on a 187 mm
mesh and 725 node visits per nearest-point query).

The build is C (``native/bvh.c``). The kd ordering splits the top levels
breadth-first with each level's cells spread over the threads, then every
thread finishes its cells depth first (where the rows stay in cache); node
boxes are computed per subtree in parallel, then the few levels above them.
A cell's split depends only on its own rows, so the order is the same on any
number of threads.
"""
from __future__ import annotations

import numpy as np

from ..native import F64, I64, i64, kernel, parallel

#: Triangles per BVH leaf.
LEAF = 4

_leaf_size = kernel("bvh_leaf_size", [], i64)
_boxes = kernel("bvh_boxes", [F64, I64, i64, i64, F64, F64])
_kd_cells = kernel("bvh_kd_cells", [F64, I64, i64, i64, i64, i64])
_gather = kernel("bvh_gather", [I64, F64, F64, i64, i64, I64, I64, F64])
_gather_order = kernel("bvh_gather_order", [I64, F64, I64, i64, i64, I64, F64])
_nodes = kernel("bvh_nodes", [F64, i64, i64, i64, i64, i64, F64])
_top = kernel("bvh_top", [i64, F64])

#: Rows per thread of the build's passes at least.
_MIN_ROWS = 20_000
#: Levels of the kd ordering split breadth-first (then depth first per thread).
_KD_BREADTH = 6
#: Level of the subtrees whose node boxes are computed in parallel.
_NODE_LEVEL = 6


def checked_faces(faces, n_vertices: int) -> np.ndarray:
    """Faces as a C-contiguous (M, 3) int64 array, every index in [0, n_vertices).

    The kernels do not bounds-check: a bad index must fail here, not crash.
    """
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"face indices must lie in [0, {n_vertices}); got {f.min()}..{f.max()}")
    return f


def _kd_order(rows: np.ndarray, logp: int) -> None:
    """Reorder ``rows`` (centroid x, y, z, face id) by recursive median splits along the widest centroid extent.

    Node ranges of the implicit complete tree (capacity P*LEAF slots, halved
    at each level) are filled left first, so real triangles stay contiguous
    and every node is a kd-tree cell.
    """
    m = rows.shape[0]
    cap = (1 << logp) * LEAF
    cells = np.array([[0, m, cap]], dtype=np.int64)
    for _ in range(_KD_BREADTH):
        if cap <= LEAF:
            return
        cur = cells
        parallel(lambda a, b: _kd_cells(rows, cur, cur.shape[0], a, b, 1), m, min_items=_MIN_ROWS)
        s, e = cells[:, 0], cells[:, 1]
        cap //= 2
        k = np.minimum(e - s, cap)
        cells = np.stack([np.c_[s, s + k, np.full_like(s, cap)], np.c_[s + k, e, np.full_like(s, cap)]],
                         axis=1).reshape(-1, 3)
        cells = np.ascontiguousarray(cells[cells[:, 1] > cells[:, 0]])
    if cap > LEAF:
        parallel(lambda a, b: _kd_cells(rows, cells, cells.shape[0], a, b, 64), m, min_items=_MIN_ROWS)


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
    vertices : ndarray (N, 3)
        The vertices (float64, C-contiguous).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, order: np.ndarray | None = None):
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = checked_faces(faces, v.shape[0])
        m = f.shape[0]
        n_leaves = max(1, -(-m // LEAF))
        logp = self.log2_leaves = int(n_leaves - 1).bit_length()
        tb0 = np.empty((m, 6))
        rows = np.empty((m, 4))
        parallel(lambda a, b: _boxes(v, f, a, b, tb0, rows), m, min_items=_MIN_ROWS)
        fs = np.empty((m, 3), dtype=np.int64)
        tb = np.empty((m, 6))
        if order is None:
            _kd_order(rows, logp)
            order = np.empty(m, dtype=np.int64)
            parallel(lambda a, b: _gather(f, tb0, rows, a, b, order, fs, tb), m, min_items=_MIN_ROWS)
        else:
            # Any permutation gives a correct tree (a near-kd one a fast tree).
            order = np.ascontiguousarray(order, dtype=np.int64)
            if order.shape != (m,) or (m and (order.min() < 0 or order.max() >= m)):
                raise ValueError(f"order: a permutation of the {m} faces")
            parallel(lambda a, b: _gather_order(f, tb0, order, a, b, fs, tb), m, min_items=_MIN_ROWS)
        nb = np.empty((2 << logp, 6))
        level = min(logp, _NODE_LEVEL)
        first = 1 << level
        parallel(lambda a, b: _nodes(tb, m, logp, level, first + a, first + b, nb), first,
                 min_items=max(1, first * _MIN_ROWS // max(m, 1)))
        _top(level, nb)
        self.order, self.faces, self.tri_box, self.node_box, self.vertices = order, fs, tb, nb, v

