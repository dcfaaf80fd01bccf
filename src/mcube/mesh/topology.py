"""Mesh topology primitives shared by the stages and by ``mcube check``.

All functions are vectorised over the face array or delegate to the
compiled kernels of :mod:`mcube.mesh.check` (imported on first use, so importing
this module stays cheap); on a million faces they take well under 0.1 s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3M, 2) directed half-edges (a->b) in winding order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


#: From this many faces, :func:`any_corner` and :func:`grow` use a compiled pass.
_KERNEL_FROM = 100_000


def any_corner(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face: is ``mask`` set at any of its three vertices?

    ``mask[faces].any(axis=1)`` reduces over a length-3 axis, which NumPy
    does 3-4x slower than three gathers and two ORs (measured 23 vs 6 ms on
    850 k faces); the guard does this a dozen times per repair round, on the
    critical path, so big meshes take one compiled pass (1 ms).
    """
    if len(faces) >= _KERNEL_FROM and mask.dtype == np.bool_:
        from .check import _any_corner_kernel

        return _any_corner_kernel(np.ascontiguousarray(mask), np.ascontiguousarray(faces, dtype=np.int64))
    return mask[faces[:, 0]] | mask[faces[:, 1]] | mask[faces[:, 2]]


def grow(region: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """``region`` (bool per vertex) plus ``rings`` rings of neighbouring vertices (through shared faces)."""
    region = np.array(region, dtype=bool)
    if len(faces) >= _KERNEL_FROM:
        from .check import _grow_kernel

        return _grow_kernel(region, np.ascontiguousarray(faces, dtype=np.int64), int(rings))
    for _ in range(rings):
        touching = any_corner(region, faces)
        region[faces[touching].ravel()] = True
    return region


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


def all_corners(mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face: is ``mask`` set at all three of its vertices? (see :func:`any_corner`)"""
    return mask[faces[:, 0]] & mask[faces[:, 1]] & mask[faces[:, 2]]


def _edge_keys(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    lo = np.minimum(edges[:, 0], edges[:, 1])
    hi = np.maximum(edges[:, 0], edges[:, 1])
    return lo * np.int64(n_vertices) + hi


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
    """Edge counts of a triangle mesh (one compiled pass, :func:`mcube.mesh.check.topology_counts`)."""
    from .check import topology_counts

    faces = np.asarray(faces, dtype=np.int64)
    if faces.size == 0:
        return EdgeStats(0, 0, 0, 0)
    nv = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    c = topology_counts(faces, nv)
    return EdgeStats(c.n_edges, c.boundary_edges, c.nonmanifold_edges, c.misoriented_edges)


def nonmanifold_vertices(faces: np.ndarray, n_vertices: int) -> int:
    """Vertices whose incident faces do not form a single fan (a "bow tie").

    Degenerate faces (a repeated index) are not part of any fan. Delegates
    to the compiled per-vertex pass of :func:`mcube.mesh.check.topology_counts`.
    """
    from .check import topology_counts

    faces = np.asarray(faces, dtype=np.int64)
    return 0 if faces.size == 0 else topology_counts(faces, n_vertices).nonmanifold_vertices


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of faces (sharing a vertex).

    Returns ``(n_components, label_per_face)``; labels are numbered in order
    of each component's lowest vertex index. A compiled union-find
    (:func:`mcube.mesh.check._face_components_kernel`): 0.02-0.03 s for 848 k
    faces, where the sparse-graph version took 0.12 s.
    """
    from .check import _face_components_kernel

    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size == 0:
        return 0, np.zeros(0, dtype=np.int64)
    n, lab = _face_components_kernel(faces, int(n_vertices))
    return int(n), lab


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
    """Boolean mask marking the second and later copies of the same vertex triple."""
    f = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    _, first = np.unique(f, axis=0, return_index=True)
    dup = np.ones(f.shape[0], dtype=bool)
    dup[first] = False
    return dup


def compact(vertices: np.ndarray, faces: np.ndarray, keep_faces: np.ndarray | None = None):
    """Drop faces (by mask) and the vertices no face uses; returns (V, F, vertex_map)."""
    f = faces if keep_faces is None else faces[keep_faces]
    used = np.zeros(vertices.shape[0], dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[f], np.flatnonzero(used)
