"""Taubin lambda|mu smoothing with the uniform ("umbrella") Laplacian.

One *iteration* here is one shrinking lambda step followed by one inflating
mu step (trimesh's ``filter_taubin(iterations=n)`` counts single steps, so
our ``n`` equals its ``2n``). The Laplacian is a scipy.sparse matrix built
once; each step is one sparse product on all vertices at once.

mu comes from the pass-band frequency ``k_pb = 1/lambda + 1/mu`` (Taubin
1995): frequencies below ``k_pb`` pass, the voxel terracing above it is
damped. Defaults were chosen by measuring enclosed-volume and area change on
terraced masks and CT bone (see tests/test_stages.py and
benchmarks/bench_stages.py): with lambda = 0.5, k_pb = 0.1 and 10 iterations
the volume moves by well under 1 %.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import UsageError
from ..model import Mesh

#: Default number of lambda|mu iterations (see module docstring).
DEFAULT_ITERATIONS = 10


def _edge_counts(faces: np.ndarray, n_vertices: int):
    """Symmetric sparse matrix: entry (i, j) = number of faces using edge i-j.

    Built from the half-edges (a -> b in winding order) and their transpose:
    two sparse constructions instead of a sort of all edges.
    """
    from scipy.sparse import csr_matrix

    f = np.asarray(faces, dtype=np.int64)
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    H = csr_matrix((np.ones(a.size), (a, b)), shape=(n_vertices, n_vertices))
    return (H + H.T).tocsr()


def umbrella_operator(faces: np.ndarray, n_vertices: int, counts=None):
    """Sparse ``W`` with ``(W @ v)[i]`` = mean of the neighbours of vertex ``i``.

    Rows of isolated vertices are zero.
    """
    A = (_edge_counts(faces, n_vertices) if counts is None else counts).copy()
    A.data[:] = 1.0  # an edge shared by two faces is still one neighbour
    deg = np.diff(A.indptr).astype(np.float64)
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    A.data *= np.repeat(inv, np.diff(A.indptr))
    return A


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int, counts=None) -> np.ndarray:
    """Vertices on an edge used by exactly one face."""
    A = _edge_counts(faces, n_vertices) if counts is None else counts
    rows = np.repeat(np.arange(n_vertices), np.diff(A.indptr))
    out = np.zeros(n_vertices, dtype=bool)
    out[rows[A.data == 1]] = True
    return out


def mu_from_pass_band(lamb: float, pass_band: float) -> float:
    """mu for ``k_pb = 1/lambda + 1/mu`` (negative, with ``|mu| > lambda``)."""
    denom = pass_band - 1.0 / lamb
    if not denom < 0:
        raise UsageError(f"--pass-band must be below 1/lambda = {1.0 / lamb:g}, got {pass_band:g}")
    return 1.0 / denom


def taubin(
    mesh: Mesh,
    iterations: int = DEFAULT_ITERATIONS,
    *,
    lamb: float = 0.5,
    mu: float | None = None,
    pass_band: float = 0.1,
    fix_boundary: bool = True,
) -> Mesh:
    """Smooth a mesh with Taubin's lambda|mu filter (no shrinkage of low frequencies).

    Parameters
    ----------
    mesh : Mesh
    iterations : int, default 10
        lambda|mu pairs (one iteration = two passes; trimesh counts passes).
        0 returns the mesh unchanged.
    lamb : float, default 0.5
        Positive (shrinking) step, in (0, 1].
    mu : float, optional
        Negative (inflating) step; computed from ``pass_band`` when omitted.
    pass_band : float, default 0.1
        Pass-band frequency ``k_pb = 1/lambda + 1/mu``.
    fix_boundary : bool, default True
        Hold vertices on open boundaries fixed (a closed mesh has none), so
        open rims neither shrink nor curl.

    Returns
    -------
    Mesh
        Same faces, moved vertices; normals recomputed only if the input had
        them. Topology (closedness, manifoldness) is unchanged by
        construction.
    """
    iterations = int(iterations)
    if iterations < 0:
        raise UsageError(f"--smooth must be >= 0 iterations, got {iterations}")
    if not (0.0 < lamb <= 1.0) or not math.isfinite(lamb):
        raise UsageError(f"Taubin lambda must be in (0, 1], got {lamb}")
    if mu is None:
        if not (0.0 < pass_band) or not math.isfinite(pass_band):
            raise UsageError(f"--pass-band must be positive, got {pass_band}")
        mu = mu_from_pass_band(lamb, pass_band)
    elif not (mu < -lamb) or not math.isfinite(mu):
        raise UsageError(f"Taubin mu must be negative with |mu| > lambda ({lamb:g}), got {mu}")
    if iterations == 0 or mesh.is_empty:
        return mesh

    n = mesh.n_vertices
    counts = _edge_counts(mesh.faces, n)
    W = umbrella_operator(mesh.faces, n, counts)
    # Centred: the update W v - v is a small difference of large patient-space
    # coordinates otherwise.
    c = mesh.vertices.mean(axis=0)
    v = mesh.vertices - c
    fixed = boundary_vertex_mask(mesh.faces, n, counts) if fix_boundary else None
    if fixed is not None and not fixed.any():
        fixed = None
    if fixed is not None:
        keep = v[fixed].copy()
    for _ in range(iterations):
        for step in (lamb, mu):
            v += step * (W @ v - v)
            if fixed is not None:
                v[fixed] = keep
    v += c
    if fixed is not None:
        v[fixed] = mesh.vertices[fixed]  # bit-exact: no round trip through the centring
    normals = None
    if mesh.normals is not None:
        from .decimate import vertex_normals

        normals = vertex_normals(v, mesh.faces)
    return mesh.copy_with(vertices=v, normals=normals)
