"""Mesh topology primitives shared by the stages and by ``mcube check``.

All functions are vectorised over the face array (no Python loops over
faces), so they stay well under a second on million-face meshes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3M, 2) directed half-edges (a->b) in winding order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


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
    faces = np.asarray(faces, dtype=np.int64)
    if faces.size == 0:
        return EdgeStats(0, 0, 0, 0)
    nv = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    he = directed_edges(faces)
    keys = _edge_keys(he, nv)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    # Orientation: for an edge used twice, one half-edge must go lo->hi and the other hi->lo.
    forward = (he[:, 0] < he[:, 1])[order].astype(np.int64)
    fwd_sum = np.add.reduceat(forward, starts)
    two = counts == 2
    return EdgeStats(
        n_edges=int(starts.size),
        boundary_edges=int(np.count_nonzero(counts == 1)),
        nonmanifold_edges=int(np.count_nonzero(counts > 2)),
        misoriented_edges=int(np.count_nonzero(two & (fwd_sum != 1))),
    )


def nonmanifold_vertices(faces: np.ndarray, n_vertices: int) -> int:
    """Vertices whose incident faces do not form a single fan (a "bow tie").

    Delegates to the compiled kernel in :mod:`mcube.check` (a corner
    union-find), ~20x faster than a sparse-graph formulation on 1 M faces.
    """
    from .check import nonmanifold_vertex_count

    faces = np.asarray(faces, dtype=np.int64)
    return 0 if faces.size == 0 else nonmanifold_vertex_count(faces, n_vertices)


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of faces (sharing a vertex), via a sparse graph.

    Returns ``(n_components, label_per_face)``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    if faces.size == 0:
        return 0, np.zeros(0, dtype=np.int64)
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    g = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    n, vlab = connected_components(g, directed=False)
    flab = vlab[faces[:, 0]]
    # Renumber to the components that actually hold faces (isolated vertices form their own).
    uniq, flab = np.unique(flab, return_inverse=True)
    return int(uniq.size), flab.astype(np.int64)


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, rel_eps: float = 1e-12) -> np.ndarray:
    """Boolean mask of faces with a repeated index or (near-)zero area."""
    f = np.asarray(faces, dtype=np.int64)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    v = vertices
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    a2 = np.einsum("ij,ij->i", cr, cr)
    scale = np.ptp(v, axis=0).max() if v.size else 1.0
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
