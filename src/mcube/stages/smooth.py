"""Taubin lambda|mu smoothing with the uniform ("umbrella") Laplacian.

One *iteration* here is one shrinking lambda step followed by one inflating
mu step (trimesh's ``filter_taubin(iterations=n)`` counts single steps, so
our ``n`` equals its ``2n``). The neighbour lists are built once as CSR
arrays and all passes run in one numba kernel (prange over vertices,
double-buffered, boundary and isolated vertices never written); it computes
the same operator as the scipy.sparse :func:`umbrella_operator` (equal to
1e-12 relative, tests/test_smooth.py) at about 2x trimesh's per-pass speed
(``filter_taubin`` on the same mesh, same process), and the whole default
15 iterations take less time than trimesh's 10 passes.

mu comes from the pass-band frequency ``k_pb = 1/lambda + 1/mu`` (Taubin
1995): frequencies below ``k_pb`` pass, the voxel terracing above it is
damped. Defaults were chosen by measuring enclosed-volume and area change on
terraced masks and CT bone (see tests/test_smooth.py and
benchmarks/bench_stages.py): with lambda = 0.5, k_pb = 0.1 and 10 iterations
the volume moves by well under 1 %.
"""
from __future__ import annotations

import math

import numpy as np
from .._numba import njit, prange

from ..errors import UsageError
from ..model import Mesh

#: Default number of lambda|mu iterations (see module docstring).
DEFAULT_ITERATIONS = 10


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
    uses the same operator through :func:`neighbour_lists` and a numba kernel.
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
    return _csr_kernel(f, int(n_vertices))


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int, counts=None) -> np.ndarray:
    """Vertices on an edge used by exactly one face."""
    if counts is None:
        return neighbour_lists(faces, n_vertices)[2]
    rows = np.repeat(np.arange(n_vertices), np.diff(counts.indptr))
    out = np.zeros(n_vertices, dtype=bool)
    out[rows[counts.data == 1]] = True
    return out


def _checked_faces(faces, n_vertices: int) -> np.ndarray:
    # One dtype for the kernels (one compiled specialisation), and no
    # out-of-range index reaches code that does not bounds-check.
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
    v = _taubin_kernel(v0 - c, indptr, indices, fixed, float(lamb), float(mu), iterations)
    v += c
    # Bit-exact: no round trip through the centring for vertices that never move.
    still = fixed | (np.diff(indptr) == 0)
    v[still] = v0[still]
    normals = None
    if mesh.normals is not None:
        from .decimate import vertex_normals

        normals = vertex_normals(v, mesh.faces)
    return mesh.copy_with(vertices=v, normals=normals)


# --------------------------------------------------------------------------
# numba kernels (compiled once, cached on disk; one signature each: int64
# faces, int64/int32 CSR, float64 coordinates)
# --------------------------------------------------------------------------


@njit(cache=True)
def _sort_small(a, s, e):
    """Insertion sort of ``a[s:e]`` (vertex rows are ~12 long; long rows use np.sort)."""
    if e - s > 32:
        a[s:e] = np.sort(a[s:e])
        return
    for i in range(s + 1, e):
        x = a[i]
        j = i - 1
        while j >= s and a[j] > x:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = x


@njit(cache=True, nogil=True)
def _csr_kernel(F, n):
    """Neighbour CSR and boundary flags from the faces (see :func:`neighbour_lists`).

    Every face edge a-b appends b to row a and a to row b, so after sorting a
    row, the run length of neighbour j is the number of faces using edge i-j
    (the (i, j) entry of :func:`_edge_counts`). Serial on purpose: loading a
    cached ``parallel=True`` kernel costs 0.05-0.1 s per process, more than
    the ~40 ms this takes on an 848 k-face surface. Both kernels here run
    without the GIL: the decimation's kernels load in a thread meanwhile
    (:func:`mcube.stages.guard.smooth_and_decimate`).
    """
    m = F.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    for t in range(m):
        for k in range(3):
            start[F[t, k] + 1] += 2  # each corner is on two of the face's edges
    for i in range(n):
        start[i + 1] += start[i]
    raw = np.empty(start[n], dtype=np.int32)
    pos = start[:-1].copy()
    for t in range(m):
        for k in range(3):
            a = F[t, k]
            b = F[t, (k + 1) % 3]
            raw[pos[a]] = b
            pos[a] += 1
            raw[pos[b]] = a
            pos[b] += 1
    count = np.zeros(n + 1, dtype=np.int64)
    boundary = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        s = start[i]
        e = start[i + 1]
        _sort_small(raw, s, e)
        w = s  # unique neighbours compacted to the front of the row
        j = s
        while j < e:
            r = j + 1
            while r < e and raw[r] == raw[j]:
                r += 1
            if r - j == 1:
                boundary[i] = True
            raw[w] = raw[j]
            w += 1
            j = r
        count[i + 1] = w - s
    indptr = np.cumsum(count)
    indices = np.empty(indptr[n], dtype=np.int32)
    for i in range(n):
        s = start[i]
        d = indptr[i]
        for q in range(indptr[i + 1] - d):
            indices[d + q] = raw[s + q]
    return indptr, indices, boundary


@njit(cache=True, inline="always")
def _umbrella_step(src, dst, i, indptr, indices, step):
    """``dst[i] = src[i] + step * (mean of src over i's neighbours - src[i])``."""
    s = indptr[i]
    e = indptr[i + 1]
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for p in range(s, e):
        j = indices[p]
        sx += src[j, 0]
        sy += src[j, 1]
        sz += src[j, 2]
    inv = 1.0 / (e - s)
    dst[i, 0] = src[i, 0] + step * (sx * inv - src[i, 0])
    dst[i, 1] = src[i, 1] + step * (sy * inv - src[i, 1])
    dst[i, 2] = src[i, 2] + step * (sz * inv - src[i, 2])


@njit(cache=True, parallel=True, nogil=True)
def _taubin_kernel(v, indptr, indices, fixed, lamb, mu, iterations):
    """``iterations`` lambda|mu pairs of ``v += step (mean of neighbours - v)``.

    Double-buffered: the lambda pass reads ``a`` and writes ``b``, the mu pass
    reads ``b`` and writes back into ``a`` (swapping the two names instead
    measured 3x slower in numba). Fixed and isolated vertices are never
    written, so both buffers keep their start value.
    """
    n = v.shape[0]
    a = v.copy()
    b = v.copy()
    for _ in range(iterations):
        for i in prange(n):
            if not fixed[i] and indptr[i + 1] > indptr[i]:
                _umbrella_step(a, b, i, indptr, indices, lamb)
        for i in prange(n):
            if not fixed[i] and indptr[i + 1] > indptr[i]:
                _umbrella_step(b, a, i, indptr, indices, mu)
    return a
