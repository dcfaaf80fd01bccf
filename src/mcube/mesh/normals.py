"""Vertex normals: from the mesh (area-weighted) or from the volume's gradient.

Gradient normals are the classic marching-cubes normals (Lorensen & Cline):
central differences of the voxel values at the grid points, interpolated
trilinearly to each vertex, mapped to world space and oriented outward. They
follow the underlying anatomy rather than the facets, which shades smoother
previews and gives renderers better lighting on decimated meshes.

Mesh normals are defined once, here (:func:`vertex_normals`); smoothing,
the guard and any stage that moves vertices recompute normals through it.
"""
from __future__ import annotations

import numpy as np

from ..model import Mesh, Volume
from ..native import F64, I64, i64, kernel


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


_area_weighted = kernel("area_weighted_normals", [F64, I64, i64, F64])
_unit_rows = kernel("unit_rows", [F64, i64])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (outward for outward winding).

    Each vertex sums the cross products (twice the area times the unit
    normal) of its faces, in face order, and the sums are scaled to unit
    length: two C passes, giving the numbers of numpy's cross product,
    bincounts and ``linalg.norm`` (which took 62 ms on 424 k faces). A vertex without a usable direction (no face, faces of zero
    area, or a NaN sum: a non-finite vertex nearby) gets the zero vector.

    Parameters
    ----------
    vertices : (N, 3) array of float
    faces : (M, 3) array of int

    Returns
    -------
    (N, 3) float64
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    vn = np.zeros_like(v)
    _area_weighted(v, f, f.shape[0], vn)
    _unit_rows(vn, vn.shape[0])
    return vn


def mesh_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted average of incident face normals (outward for outward winding): :func:`vertex_normals`."""
    return vertex_normals(mesh.vertices, mesh.faces)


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
