"""Vertex normals: from the mesh (area-weighted) or from the volume's gradient.

Gradient normals are the classic marching-cubes normals (Lorensen & Cline):
central differences of the voxel values at the grid points, interpolated
trilinearly to each vertex, mapped to world space and oriented outward. They
follow the underlying anatomy rather than the facets, which shades smoother
previews and gives renderers better lighting on decimated meshes.
"""
from __future__ import annotations

import numpy as np

from ..model import Mesh, Volume


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def mesh_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted average of incident face normals (outward for outward winding)."""
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    return _unit(_area_weighted_kernel()(v, f))


_KERNEL = None


def _area_weighted_kernel():
    # One compiled pass (numpy's cross product and three bincounts over
    # repeated weights took 62 ms on 424 k faces); the sums run in face order,
    # as bincount's did.
    global _KERNEL
    if _KERNEL is None:
        from .._numba import njit

        @njit(cache=True, nogil=True)
        def area_weighted(V, F):  # pragma: no cover - compiled
            out = np.zeros((V.shape[0], 3))
            for t in range(F.shape[0]):
                a, b, c = F[t, 0], F[t, 1], F[t, 2]
                ux, uy, uz = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
                wx, wy, wz = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
                nx = uy * wz - uz * wy  # length = 2 * area
                ny = uz * wx - ux * wz
                nz = ux * wy - uy * wx
                for q in range(3):
                    i = F[t, q]
                    out[i, 0] += nx
                    out[i, 1] += ny
                    out[i, 2] += nz
            return out

        _KERNEL = area_weighted
    return _KERNEL


def gradient_normals(mesh: Mesh, volume: Volume, *, inside: str = "above", margin: int = 2) -> np.ndarray:
    """Outward unit normals from the volume gradient at each vertex.

    Parameters
    ----------
    mesh : Mesh
        World-space (LPS) mesh extracted from ``volume``.
    volume : Volume
        The scalar field; only the bounding box of the mesh (plus ``margin``
        voxels) is read, so memory stays proportional to the object.
    inside : {"above", "below"}
        Which side is the object; outward is down the gradient for "above".
    """
    from scipy.ndimage import map_coordinates

    ijk = volume.world_to_index(mesh.vertices)
    lo = np.maximum(np.floor(ijk.min(0)).astype(int) - margin, 0)
    hi = np.minimum(np.ceil(ijk.max(0)).astype(int) + margin + 1, volume.shape)
    crop = volume.data[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)
    local = (ijk - lo).T
    # Gradient in index space, interpolated to the vertices one component at a time.
    g_idx = np.empty((mesh.n_vertices, 3))
    for ax in range(3):
        g = np.gradient(crop, axis=ax) if crop.shape[ax] > 1 else np.zeros_like(crop)
        g_idx[:, ax] = map_coordinates(g, local, order=1, mode="nearest")
        del g
    # d f / d x_world = inv(A)^T d f / d ijk  (chain rule through ijk = inv(A) x).
    inv = np.linalg.inv(volume.affine[:3, :3])
    g_world = g_idx @ inv
    n = -g_world if inside == "above" else g_world
    n = _unit(n)
    # Where the gradient vanishes (flat plateaus, pads) fall back to the facet normal.
    flat = np.linalg.norm(g_world, axis=1) < 1e-12
    if flat.any():
        n[flat] = mesh_normals(mesh)[flat]
    return n
