"""Certified two-sided distance between a mesh and its simplification (decimation's ``max_error_mm``).

:func:`mcube.stages.decimate.decimate` asks where a decimation B of an
input A is farther from A than allowed, face by face, and after undoing the
collapses there asks again about the faces that changed: a question about
one fixed input against outputs that differ from it only where collapses
happened, so it is answered differently from :mod:`mcube.mesh.deviation`
(which measures two arbitrary surfaces):

* **A to B is bounded with certainty**, face by face: the distance to one
  triangle is convex, so over a face of A it peaks at a corner, and
  ``min_t max_corners d(corner, t)`` over faces ``t`` of B bounds every point
  of the face; faces straddling an edge of B are split until one face of B
  suffices (``dev_face_bound`` in ``native/deviation.c``).
* **B to A is measured** at lattice samples of B about one input edge apart
  (corners included), exactly, on A's nearest-triangle grid; between samples
  the true value can exceed the maximum by at most the lattice cover
  (``spacing / sqrt 3``).

Faces known to be unchanged are skipped: they lie on both surfaces.

Both use the deviation's exact point-to-triangle distance and its face
lattice (:func:`mcube.mesh.deviation.lattice_points`): one closest-point
routine and one sampling routine for both measurements. The kernels are
independent per sample and per face, so they run on all cores through
:func:`mcube.native.parallel` with the same values on any number of threads.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np

from ..native import F64, I64, f64, i64, kernel, parallel
from .deviation import face_stats, lattice_points

#: Largest number of lattice divisions of one face edge in :func:`surface_samples`.
MAX_DIVISIONS = 64
#: Face splits (1 to 4) at most per face of A in the A-to-B bound.
MAX_DEPTH = 4

_ring_bound_k = kernel("dev_ring_bound", [F64, I64, i64, I64, I64, F64, I64, i64, i64, F64])
_face_bound_k = kernel("dev_face_bound", [F64, I64, I64, i64, I64, F64, I64, i64, I64, I64, f64, i64, i64, i64,
                                          F64], ctypes.c_int)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Points covering a triangle mesh: its vertices, face centroids and a barycentric lattice on each face.

    Each face is cut into ``m x m`` similar sub-triangles with
    ``m = ceil(longest edge / spacing)`` (at most :data:`MAX_DIVISIONS`); the
    lattice points (:func:`mcube.mesh.deviation.lattice_points`), the used
    vertices and the face centroids are returned with the index of a face
    they lie on.

    Returns
    -------
    points : ndarray (P, 3)
    owner : ndarray (P,) int64
    cover : float
        Every point of the surface lies within ``cover`` mm of a sample: a
        point of a triangle with longest edge ``l`` is within ``l / sqrt(3)``
        of one of its corners, and sub-triangle edges are ``<= l / m``.
    """
    V = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise IndexError(f"face indices must lie in [0, {V.shape[0]}); got {F.min()}..{F.max()}")
    longest = face_stats(V, F)[0]
    m = np.clip(np.ceil(longest / spacing), 1, MAX_DIVISIONS).astype(np.int64)
    cover = float(np.max(longest / m) / math.sqrt(3.0)) if F.shape[0] else 0.0
    vf = np.full(V.shape[0], -1, np.int64)
    vf[F.ravel()] = np.repeat(np.arange(F.shape[0]), 3)
    vused = np.flatnonzero(vf >= 0)
    centroids = (V[F[:, 0]] + V[F[:, 1]] + V[F[:, 2]]) / 3.0
    lattice, owner = lattice_points(V, F, m)
    return (np.concatenate([V[vused], centroids, lattice]),
            np.concatenate([vf[vused], np.arange(F.shape[0], dtype=np.int64), owner]), cover)


def vertex_face_csr(F: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """The faces around each vertex: vertex ``v``'s are ``idx[ptr[v]:ptr[v + 1]]``, in face order."""
    order = np.argsort(F.ravel(), kind="stable")
    counts = np.bincount(F.ravel(), minlength=nv)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return ptr, (order // 3).astype(np.int64)


def ring_bound(points: np.ndarray, near: np.ndarray, rptr: np.ndarray, ridx: np.ndarray, V: np.ndarray,
               F: np.ndarray) -> np.ndarray:
    """Distance from each point to the faces around its nearest mesh vertices (``near``, a row per point).

    An exact distance to real faces, hence an upper bound on the distance to
    the surface (and equal to it whenever the nearest face is in those rings).
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    near = np.ascontiguousarray(near, dtype=np.int64).reshape(P.shape[0], -1)
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    out = np.empty(P.shape[0])

    def run(a, b):
        _ring_bound_k(P, near, near.shape[1], rptr, ridx, V, F, a, b, out)

    parallel(run, P.shape[0], min_items=4096)
    return out


def face_bound(VA, FA, cand, rep, VB, FB, rptr, ridx, cap: float = np.inf, max_depth: int = MAX_DEPTH) -> np.ndarray:
    """Upper bound on the distance from every point of each face of A to surface B.

    Candidate faces of B per vertex of A: ``cand`` (a row per vertex) and the
    faces around ``rep`` (the vertex of B it was merged into, -1 if unknown);
    B's vertex-face lists ``rptr``/``ridx`` widen them where they do not
    suffice. Pieces are split until bounded below ``cap``, or tightly (within
    10 %) when ``cap`` is infinite. See ``dev_face_bound``.
    """
    VA = np.ascontiguousarray(VA, dtype=np.float64)
    FA = np.ascontiguousarray(FA, dtype=np.int64)
    cand = np.ascontiguousarray(cand, dtype=np.int64)
    rep = np.ascontiguousarray(rep, dtype=np.int64)
    VB = np.ascontiguousarray(VB, dtype=np.float64)
    FB = np.ascontiguousarray(FB, dtype=np.int64)
    out = np.empty(FA.shape[0])

    def run(a, b):
        return _face_bound_k(VA, FA, cand, cand.shape[1], rep, VB, FB, FB.shape[0], rptr, ridx, float(cap),
                             int(max_depth), a, b, out)

    if any(rc != 0 for rc in parallel(run, FA.shape[0], min_items=1024)):
        raise MemoryError("out of memory in the face bound kernel")
    return out


class FaceErrors:
    """Per-face two-sided distances between a fixed input mesh A and candidate decimations B of it.

    For the error-bounded decimation, which needs to know *where* a candidate
    is too far from its input, not only how far: for each face asked about,
    the largest exact distance from its samples - its corners, centroid and a
    lattice about one input edge apart (:func:`surface_samples`) - to the
    other surface, found on that surface's nearest-triangle grid
    (:mod:`mcube.mesh.deviation`; A's is built once). Between samples the
    distance can exceed a face's figure by at most the lattice cover, as for
    the report's deviation. (A certified bound for A's faces,
    :func:`face_bound`, costs 18 s on the 828 k-face pancreas bone against
    0.6 s for both sampled directions: faces that straddle an edge of B need
    splitting to be certified.)
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, spacing: float):
        from .deviation import TriangleGrid

        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.spacing = float(spacing)
        self.grid = TriangleGrid(self.V, self.F, face_stats(self.V, self.F)[0])

    def errors(self, V2: np.ndarray, F2: np.ndarray, a_faces: np.ndarray,
               b_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(err_a, err_b)``: one value per face of A and of B (0 where not asked: masks ``a_faces``, ``b_faces``)."""
        from .deviation import TriangleGrid

        V2 = np.ascontiguousarray(V2, dtype=np.float64)
        F2 = np.ascontiguousarray(F2, dtype=np.int64)
        err_a = np.zeros(self.F.shape[0])
        err_b = np.zeros(F2.shape[0])
        fb = np.flatnonzero(b_faces)
        if fb.size:
            pts, owner, _ = surface_samples(V2, F2[fb], self.spacing)
            np.maximum.at(err_b, fb[owner], self.grid.distances(np.ascontiguousarray(pts)))
        fa = np.flatnonzero(a_faces)
        if fa.size and F2.shape[0]:
            grid_b = TriangleGrid(V2, F2, face_stats(V2, F2)[0])
            pts, owner, _ = surface_samples(self.V, self.F[fa], self.spacing)
            np.maximum.at(err_a, fa[owner], grid_b.distances(np.ascontiguousarray(pts)))
        return err_a, err_b
