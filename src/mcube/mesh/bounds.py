"""Certified two-sided distance between a mesh and its simplification (decimation's ``max_error_mm``).

:func:`mcube.stages.decimate.decimate` bisects on the face count and asks,
for every candidate, whether it stays within the bound: a question about
one fixed input A against many outputs B that differ from A only where
collapses happened, so it is answered differently from
:mod:`mcube.mesh.deviation` (which measures two arbitrary surfaces):

* **A to B is bounded with certainty**, face by face: the distance to one
  triangle is convex, so over a face of A it peaks at a corner, and
  ``min_t max_corners d(corner, t)`` over faces ``t`` of B bounds every point
  of the face; faces straddling an edge of B are split until one face of B
  suffices (``dev_face_bound`` in ``native/deviation.c``).
* **B to A is measured** at lattice samples of B about one input edge apart,
  each against the faces around its six nearest input vertices: exact
  point-to-triangle distances to real faces, so every value is an upper
  bound for its sample; between samples the true value can exceed the
  maximum by at most the lattice cover (``spacing / sqrt 3``).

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

from ..native import F64, I64, f64, i64, kernel, parallel, threads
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


class BoundedDeviation:
    """Two-sided distance between a fixed input mesh A and candidate meshes B (see the module docs).

    ``spacing``: the lattice spacing of B's samples (about one input edge);
    ``rptr``/``ridx``: A's vertex-face lists when the caller has them.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, spacing: float, rptr=None, ridx=None):
        from scipy.spatial import cKDTree

        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.spacing = spacing
        self.vtree = cKDTree(self.V)
        if rptr is None:
            rptr, ridx = vertex_face_csr(self.F, self.V.shape[0])
        self.rptr = np.ascontiguousarray(rptr, dtype=np.int64)
        self.ridx = np.ascontiguousarray(ridx, dtype=np.int64)

    def __call__(self, V2: np.ndarray, F2: np.ndarray, cap: float = np.inf,
                 a_faces: np.ndarray | None = None, b_faces: np.ndarray | None = None,
                 rep: np.ndarray | None = None) -> float:
        """The larger of the two directions; stops early once it exceeds ``cap``.

        ``a_faces``/``b_faces``: masks of the faces of A and B to measure (the
        others are unchanged). ``rep``: for each vertex of A, the vertex of B
        it was merged into (-1 or None when unknown) - the first place to look
        for its nearest face.
        """
        from scipy.spatial import cKDTree

        V2 = np.ascontiguousarray(V2, dtype=np.float64)
        F2 = np.ascontiguousarray(F2, dtype=np.int64)
        FB = F2 if b_faces is None else F2[b_faces]
        FA = self.F if a_faces is None else self.F[a_faces]
        if FB.shape[0] == 0 or FA.shape[0] == 0:
            return 0.0
        S, _, _ = surface_samples(V2, FB, self.spacing)
        _, near = self.vtree.query(S, k=min(6, self.V.shape[0]), workers=threads())
        back = float(ring_bound(S, near, self.rptr, self.ridx, self.V, self.F).max())
        if back > cap:
            return back
        # Candidate faces of B for the corners of A's faces: owners of their nearest samples of B.
        S2, owner, _ = surface_samples(V2, F2, self.spacing)
        corners = np.unique(FA)
        _, ik = cKDTree(S2).query(self.V[corners], k=min(4, S2.shape[0]), workers=threads())
        ik = np.asarray(ik, np.int64).reshape(len(corners), -1)
        cand = np.zeros((self.V.shape[0], ik.shape[1]), np.int64)
        cand[corners] = owner[ik]
        rptr, ridx = vertex_face_csr(F2, V2.shape[0])
        if rep is None:
            rep = np.full(self.V.shape[0], -1, dtype=np.int64)
        fwd = float(face_bound(self.V, FA, cand, rep, V2, F2, rptr, ridx, float(cap), MAX_DEPTH).max())
        return max(back, fwd)
