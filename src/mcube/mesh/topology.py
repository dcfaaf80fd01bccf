"""Mesh topology: incidence, edge and vertex counts, components, welding, masks.

The bottom of the mesh layer (:mod:`mcube.mesh.bvh`,
:mod:`mcube.mesh.selfintersect` and :mod:`mcube.mesh.check` build on it; it
imports none of them). The per-element passes are C kernels
(``native/topology.c``), everything else is vectorised NumPy.

The central structure is the vertex -> corner incidence in CSR form
(:func:`vertex_face_incidence`): every count of :func:`topology_counts` is one
pass over it, grouping the ~6 corners of each vertex instead of sorting the
3M half-edges (0.08 s for 848 k faces on two cores, where the sort-based
counts took 0.29 s), and the flat-fan test of the self-intersection search
reads the same arrays.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..native import F64, I64, U8, i64, kernel, parallel

_corner_csr = kernel("topo_corner_csr", [I64, i64, i64, I64, I64, I64, I64])
_counts_block = kernel("topo_counts_block", [i64, i64, i64, I64, I64, I64, I64, U8, i64, I64], i64)
_components = kernel("topo_face_components", [I64, i64, i64, I64], i64)
_any_corner = kernel("topo_any_corner", [U8, I64, i64, i64, U8])
_grow = kernel("topo_grow", [U8, I64, i64, i64], i64)
_canonical = kernel("topo_canonical_ids", [F64, i64, I64], i64)

#: From this many faces, :func:`any_corner` and :func:`grow` use a compiled pass.
_KERNEL_FROM = 100_000
#: Vertices per thread of :func:`topology_counts` at least.
_COUNTS_CHUNK = 20_000


def _faces64(faces) -> np.ndarray:
    return np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)


def _ok(code: int) -> None:
    if code < 0:
        raise MemoryError("out of memory in a topology kernel")


# --------------------------------------------------------------------------
# Incidence and the one-pass counts
# --------------------------------------------------------------------------


class Incidence(NamedTuple):
    """Vertex -> corner incidence (CSR) of :func:`vertex_face_incidence`.

    The corners of vertex ``v`` are ``start[v]:start[v + 1]``, faces
    ascending; per corner its id ``corner = 3 t + q`` (face ``t``, position
    ``q``) and the next and previous vertex of face ``t`` (``nxt``, ``prv``).
    """

    start: np.ndarray
    corner: np.ndarray
    nxt: np.ndarray
    prv: np.ndarray


def vertex_face_incidence(faces: np.ndarray, n_vertices: int) -> Incidence:
    """The vertex -> corner (face) incidence of a triangle mesh in CSR form (one compiled pass)."""
    f = _faces64(faces)
    nv, m = int(n_vertices), f.shape[0]
    if m and (f.min() < 0 or f.max() >= nv):
        raise ValueError(f"face indices must lie in [0, {nv}); got {f.min()}..{f.max()}")
    start = np.empty(nv + 1, dtype=np.int64)
    corner, nxt, prv = (np.empty(3 * m, dtype=np.int64) for _ in range(3))
    _corner_csr(f, m, nv, start, corner, nxt, prv)
    return Incidence(start, corner, nxt, prv)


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
    #: The :class:`Incidence` the counts were made from (``()`` for no faces).
    incidence: tuple = ()


def topology_counts(faces: np.ndarray, n_vertices: int) -> TopologyCounts:
    """All edge and vertex topology counts of a triangle mesh in one compiled pass.

    Boundary edges are used by one face, non-manifold edges by three or
    more, misoriented edges by two in the same direction (the counts of
    :func:`edge_stats`); a non-manifold vertex has more than one fan of
    non-degenerate faces (:func:`nonmanifold_vertices`); duplicate faces
    repeat an earlier face's vertex set (the count of
    :func:`duplicate_faces`). Vertex blocks run in parallel.
    """
    f = _faces64(faces)
    nv = int(n_vertices)
    open_face = np.zeros(f.shape[0], dtype=np.bool_)
    if f.shape[0] == 0:
        return TopologyCounts(0, 0, 0, 0, 0, 0, open_face)
    inc = vertex_face_incidence(f, nv)
    kmax = int(np.diff(inc.start).max()) if nv else 0
    marks = open_face.view(np.uint8)

    def block(a, b):
        out = np.zeros(6, dtype=np.int64)
        _ok(_counts_block(a, b, nv, inc.start, inc.corner, inc.nxt, inc.prv, marks, kmax, out))
        return out

    c = np.sum(parallel(block, nv, min_items=_COUNTS_CHUNK), axis=0)
    return TopologyCounts(*(int(x) for x in c), open_face, inc)


@dataclass(frozen=True)
class EdgeStats:
    """Edge-level topology counts of a triangle mesh.

    ``boundary_edges``: used by one face (holes). ``nonmanifold_edges``: used by
    three or more faces. ``misoriented_edges``: used by exactly two faces that
    traverse it in the same direction (inconsistent winding).
    """

    n_edges: int
    boundary_edges: int
    nonmanifold_edges: int
    misoriented_edges: int

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0

    @property
    def edge_manifold(self) -> bool:
        return self.nonmanifold_edges == 0

    @property
    def oriented(self) -> bool:
        return self.misoriented_edges == 0


def edge_stats(faces: np.ndarray, n_vertices: int | None = None) -> EdgeStats:
    """Edge counts of a triangle mesh (from :func:`topology_counts`)."""
    faces = np.asarray(faces, dtype=np.int64)
    if faces.size == 0:
        return EdgeStats(0, 0, 0, 0)
    nv = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    c = topology_counts(faces, nv)
    return EdgeStats(c.n_edges, c.boundary_edges, c.nonmanifold_edges, c.misoriented_edges)


def nonmanifold_vertices(faces: np.ndarray, n_vertices: int) -> int:
    """Vertices whose incident faces do not form a single fan (a "bow tie").

    Degenerate faces (a repeated index) are not part of any fan (the count
    of :func:`topology_counts`).
    """
    faces = np.asarray(faces, dtype=np.int64)
    return 0 if faces.size == 0 else topology_counts(faces, n_vertices).nonmanifold_vertices


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of faces (sharing a vertex).

    Returns ``(n_components, label_per_face)``; labels are numbered in order
    of each component's lowest vertex index (scipy.sparse.csgraph's order,
    renumbered to the components holding faces). A compiled union-find over
    the vertices.
    """
    f = _faces64(faces)
    if f.size == 0:
        return 0, np.zeros(0, dtype=np.int64)
    lab = np.empty(f.shape[0], dtype=np.int64)
    n = _components(f, f.shape[0], int(n_vertices), lab)
    _ok(n)
    return int(n), lab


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


# --------------------------------------------------------------------------
# Welding, per-face masks
# --------------------------------------------------------------------------


def canonical_vertex_ids(vertices: np.ndarray) -> np.ndarray:
    """Map each vertex to the smallest index of a vertex at the identical position.

    One pass through an open-addressing hash table keyed by the coordinates'
    bit patterns (O(N); a hash-and-argsort took 4x longer on 424 k vertices).
    Candidates are compared exactly, so a hash collision never merges two
    distinct vertices; -0.0 equals 0.0 and NaN matches nothing.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    out = np.empty(v.shape[0], dtype=np.int64)
    if v.shape[0]:
        _ok(_canonical(v, v.shape[0], out))
    return out


def any_corner(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face: is ``mask`` set at any of its three vertices?

    ``mask[faces].any(axis=1)`` reduces over a length-3 axis, which NumPy
    does 3-4x slower than three gathers and two ORs; the guard does this a
    dozen times per repair round, on the critical path, so big meshes take
    one compiled pass.
    """
    if len(faces) >= _KERNEL_FROM and mask.dtype == np.bool_:
        f = _faces64(faces)
        out = np.empty(f.shape[0], dtype=np.bool_)
        _any_corner(np.ascontiguousarray(mask).view(np.uint8), f, 0, f.shape[0], out.view(np.uint8))
        return out
    return mask[faces[:, 0]] | mask[faces[:, 1]] | mask[faces[:, 2]]


def grow(region: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """``region`` (bool per vertex) plus ``rings`` rings of neighbouring vertices (through shared faces)."""
    region = np.array(region, dtype=bool)
    if len(faces) >= _KERNEL_FROM:
        f = _faces64(faces)
        _ok(_grow(region.view(np.uint8), f, f.shape[0], int(rings)))
        return region
    for _ in range(rings):
        touching = any_corner(region, faces)
        region[faces[touching].ravel()] = True
    return region


def all_corners(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face: is ``mask`` set at all three of its vertices? (see :func:`any_corner`)"""
    return mask[faces[:, 0]] & mask[faces[:, 1]] & mask[faces[:, 2]]


def finite_rows(vertices: np.ndarray) -> np.ndarray:
    """Per vertex: are all three coordinates finite? (per column: see :func:`any_corner`)"""
    return np.isfinite(vertices[:, 0]) & np.isfinite(vertices[:, 1]) & np.isfinite(vertices[:, 2])


def extent(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis minimum and maximum of (N, 3) points (column by column: 10x
    faster than ``min(axis=0)`` on a C-ordered array; exactly the same values)."""
    lo = np.array([vertices[:, k].min() for k in range(3)])
    hi = np.array([vertices[:, k].max() for k in range(3)])
    return lo, hi


def largest_span(vertices: np.ndarray) -> float:
    """The bounding box's longest side (see :func:`extent`)."""
    lo, hi = extent(vertices)
    return float((hi - lo).max())


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, rel_eps: float = 1e-12, *,
                     among=None, scale: float | None = None) -> np.ndarray:
    """Boolean mask of faces with a repeated index or (near-)zero area.

    Parameters
    ----------
    vertices, faces : ndarray
        The mesh.
    rel_eps : float
        Zero area means twice the area is at most ``rel_eps * scale**2``.
    among : array_like of int or bool mask, optional
        Test only these faces (the result is still one entry per face, False
        elsewhere), at a cost in proportion to their number.
    scale : float, optional
        The mesh extent (largest side of the vertex bounding box), when the
        caller knows it; computing it is the one O(N) step with ``among``.
    """
    f = np.asarray(faces, dtype=np.int64)
    v = vertices
    if scale is None:
        scale = largest_span(v) if v.size else 1.0
    if among is not None:
        out = np.zeros(f.shape[0], dtype=bool)
        idx = np.asarray(among)
        idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64).ravel()
        out[idx] = degenerate_faces(v, f[idx], rel_eps, scale=scale)
        return out
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    a2 = np.einsum("ij,ij->i", cr, cr)
    return rep | (a2 <= (rel_eps * scale * scale) ** 2)


def duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Boolean mask marking the second and later copies (in face order) of the same vertex set.

    Either winding counts as the same face; the number of marks is
    :attr:`TopologyCounts.duplicate_faces`. Below 2^21 vertices the sorted
    triples pack into one int64 key each (a 1-D stable sort is ~5x faster
    than NumPy's row-wise unique).
    """
    f = np.sort(np.asarray(faces, dtype=np.int64).reshape(-1, 3), axis=1)
    dup = np.zeros(f.shape[0], dtype=bool)
    if f.shape[0] < 2:
        return dup
    if f[:, 0].min() >= 0 and f[:, 2].max() < (1 << 21):
        key = (f[:, 0] << 42) | (f[:, 1] << 21) | f[:, 2]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        dup[order[1:][ks[1:] == ks[:-1]]] = True
        return dup
    _, first = np.unique(f, axis=0, return_index=True)
    dup[:] = True
    dup[first] = False
    return dup


def compact(vertices: np.ndarray, faces: np.ndarray, keep_faces: np.ndarray | None = None):
    """Drop faces (by mask) and the vertices no face uses; returns (V, F, vertex_map)."""
    f = faces if keep_faces is None else faces[keep_faces]
    used = np.zeros(vertices.shape[0], dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[f], np.flatnonzero(used)
