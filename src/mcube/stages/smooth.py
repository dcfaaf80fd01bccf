"""Taubin lambda|mu smoothing with the uniform ("umbrella") Laplacian.

One *iteration* here is one shrinking lambda step followed by one inflating
mu step (trimesh's ``filter_taubin(iterations=n)`` counts single steps, so
our ``n`` equals its ``2n``). The neighbour lists are built once as CSR
arrays (one C pass over the faces); every pass is then one C kernel call
split over vertex ranges on all threads (double-buffered, boundary and
isolated vertices never written, so the result is the same on any number
of threads). It computes the same operator as the scipy.sparse
:func:`umbrella_operator` (equal to 1e-12 relative, tests/test_smooth.py)
at about 2x trimesh's per-pass speed, and the default 15 iterations take
less time than trimesh's 10 passes (``filter_taubin`` on the same mesh).

mu comes from the pass-band frequency ``k_pb = 1/lambda + 1/mu`` (Taubin
1995): frequencies below ``k_pb`` pass, the voxel terracing above it is
damped. Defaults were chosen by measuring enclosed-volume and area change on
terraced masks and CT bone (see tests/test_smooth.py and
benchmarks/bench_stages.py): with lambda = 0.5, k_pb = 0.1 and the default
15 iterations (:data:`mcube.options.DEFAULT_SMOOTH`) the volume moves by
well under 1 %.
"""
from __future__ import annotations

import ctypes
import math

import numpy as np

from ..errors import UsageError
from ..model import Mesh
from ..native import F64, I32, I64, U8, f64, i64, kernel, parallel
from ..options import DEFAULT_SMOOTH

#: Default number of lambda|mu iterations: the pipeline's (``options.DEFAULT_SMOOTH``).
DEFAULT_ITERATIONS = DEFAULT_SMOOTH
#: Vertices per thread chunk of a pass (below that, threads cost more than they save).
_MIN_CHUNK = 16_384

_csr = kernel("smooth_csr", [I64, i64, i64, I64, I32, U8], ctypes.c_int)
_pass = kernel("smooth_pass", [F64, F64, I64, I32, U8, f64, i64, i64])


def _edge_counts(faces: np.ndarray, n_vertices: int):
    """Symmetric sparse matrix: entry (i, j) = number of faces using edge i-j.

    The scipy reference for :func:`neighbour_lists` (kept for
    :func:`umbrella_operator` and the tests that compare the two).
    """
    from scipy.sparse import csr_matrix

    f = np.asarray(faces, dtype=np.int64)
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    H = csr_matrix((np.ones(a.size), (a, b)), shape=(n_vertices, n_vertices))
    return (H + H.T).tocsr()


def umbrella_operator(faces: np.ndarray, n_vertices: int, counts=None):
    """Sparse ``W`` with ``(W @ v)[i]`` = mean of the neighbours of vertex ``i``.

    Rows of isolated vertices are zero. A scipy.sparse reference: :func:`taubin`
    uses the same operator through :func:`neighbour_lists` and a C kernel.
    """
    A = (_edge_counts(faces, n_vertices) if counts is None else counts).copy()
    A.data[:] = 1.0  # an edge shared by two faces is still one neighbour
    deg = np.diff(A.indptr).astype(np.float64)
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    A.data *= np.repeat(inv, np.diff(A.indptr))
    return A


def neighbour_lists(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex adjacency as CSR lists, and the open-boundary vertices.

    Parameters
    ----------
    faces : (M, 3) array of int
    n_vertices : int

    Returns
    -------
    indptr : (N + 1,) int64
    indices : (indptr[-1],) int32
        Neighbours of vertex ``i`` are ``indices[indptr[i]:indptr[i + 1]]``,
        sorted, each once. A degenerate face with a repeated index makes that
        vertex its own neighbour, exactly as in :func:`umbrella_operator`.
    boundary : (N,) bool
        Vertices on an edge used by exactly one face.
    """
    f = _checked_faces(faces, n_vertices)
    n = int(n_vertices)
    indptr = np.empty(n + 1, dtype=np.int64)
    raw = np.empty(6 * f.shape[0], dtype=np.int32)
    boundary = np.empty(n, dtype=np.bool_)
    if _csr(f, f.shape[0], n, indptr, raw, boundary.view(np.uint8)):
        raise MemoryError("smoothing: no memory for the neighbour lists")
    return indptr, raw[:indptr[n]].copy(), boundary


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int, counts=None) -> np.ndarray:
    """Vertices on an edge used by exactly one face."""
    if counts is None:
        return neighbour_lists(faces, n_vertices)[2]
    rows = np.repeat(np.arange(n_vertices), np.diff(counts.indptr))
    out = np.zeros(n_vertices, dtype=bool)
    out[rows[counts.data == 1]] = True
    return out


def _checked_faces(faces, n_vertices: int) -> np.ndarray:
    # The kernels' dtype, and no out-of-range index reaches code that does
    # not bounds-check.
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"face indices must lie in [0, {n_vertices}); got {f.min()}..{f.max()}")
    if n_vertices >= 2**31:
        raise ValueError(f"{n_vertices} vertices is beyond the int32 neighbour lists")
    return f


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
    iterations : int, default :data:`mcube.options.DEFAULT_SMOOTH` (15)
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
        construction. Vertices used by no face are returned unchanged (the
        sparse version pulled them towards the centroid).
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
    indptr, indices, boundary = neighbour_lists(mesh.faces, n)
    fixed = boundary if fix_boundary else np.zeros(n, dtype=bool)
    # Centred: the update W v - v is a small difference of large patient-space
    # coordinates otherwise.
    v0 = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    c = v0.mean(axis=0)
    v = _taubin_passes(v0 - c, indptr, indices, fixed, float(lamb), float(mu), iterations)
    v += c
    # Bit-exact: no round trip through the centring for vertices that never move.
    still = fixed | (np.diff(indptr) == 0)
    v[still] = v0[still]
    normals = None
    if mesh.normals is not None:
        from ..mesh.normals import vertex_normals

        normals = vertex_normals(v, mesh.faces)
    return mesh.copy_with(vertices=v, normals=normals)


def _taubin_passes(v: np.ndarray, indptr, indices, fixed, lamb: float, mu: float, iterations: int) -> np.ndarray:
    """``iterations`` lambda|mu pairs of ``v += step (mean of neighbours - v)`` (``v`` is overwritten).

    Double-buffered: the lambda pass reads ``a`` and writes ``b``, the mu
    pass reads ``b`` and writes back into ``a``. Fixed and isolated vertices
    are never written, so both buffers keep their start value. Each pass is
    split over vertex ranges on all threads; a vertex reads only the other
    buffer, so the result does not depend on the number of threads.
    """
    a = np.ascontiguousarray(v, dtype=np.float64)
    b = a.copy()
    fx = np.ascontiguousarray(fixed, dtype=np.bool_).view(np.uint8)
    n = a.shape[0]
    for _ in range(iterations):
        for src, dst, step in ((a, b, lamb), (b, a, mu)):
            def run(s, e, src=src, dst=dst, step=step):
                _pass(src, dst, indptr, indices, fx, step, s, e)

            parallel(run, n, min_items=_MIN_CHUNK)
    return a


