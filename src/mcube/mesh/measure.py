"""Measurements of a mesh: volume (divergence theorem), area, bounding box."""
from __future__ import annotations

import numpy as np

from ..model import Mesh
from ..native import F64, I64, f64, i64, kernel
from .topology import extent


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume in mm³ (positive for an outward closed mesh).

    Coordinates are taken relative to the centroid first: patient-space meshes
    sit hundreds of mm from the origin, and the triple products would
    otherwise lose digits to cancellation. One C pass (every stage
    record of a million-face mesh calls this; numpy needed 3 gathers, a cross
    product and 70 MB of temporaries for it).
    """
    if faces.size == 0:
        return 0.0
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    o = np.array([v[:, k].mean() for k in range(3)])  # column by column: 5x faster than mean(axis=0)
    return float(_six_volume(v, f, f.shape[0], o) / 6.0)


_six_volume = kernel("six_volume", [F64, I64, i64, F64], f64)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = vertices
    cr = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return 0.5 * np.sqrt(np.einsum("ij,ij->i", cr, cr))


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    return float(face_areas(vertices, faces).sum()) if faces.size else 0.0


def centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centroid of the enclosed solid (not of the vertices), mm."""
    o = vertices.mean(axis=0)
    v = vertices - o
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    return o + (vol6[:, None] * (a + b + c)).sum(axis=0) / (4.0 * vol6.sum())


def measure(mesh: Mesh, check=None) -> dict:
    """Headline figures for the report; see README "Report keys".

    Topology (watertight, manifold, components) comes from ``check`` - a
    :class:`mcube.mesh.check.CheckResult` of this mesh - when given, so the final
    mesh is analysed once, not twice; otherwise it is computed here.
    """
    if check is None:
        from .check import check_mesh

        check = check_mesh(mesh, intersections=False)
    v, f = mesh.vertices, mesh.faces
    vol = signed_volume(v, f)
    # the check summed the same cross products already (with non-finite
    # vertices it leaves their faces out, where the area is undefined)
    area = check.area_mm2 if not check.nonfinite_vertices else surface_area(v, f)
    watertight = check.boundary_edges == 0 and check.nonmanifold_edges == 0 and f.size > 0
    return {
        "volume_mm3": vol,
        "volume_ml": vol / 1000.0,
        "surface_area_mm2": area,
        "faces": mesh.n_faces,
        "vertices": mesh.n_vertices,
        "components": int(check.shells),
        "cavities": int(check.cavities),
        "watertight": bool(watertight),
        "manifold": bool(watertight and check.nonmanifold_vertices == 0 and check.misoriented_edges == 0
                         and check.inconsistent_faces == 0),
        "boundary_edges": int(check.boundary_edges),
        "nonmanifold_edges": int(check.nonmanifold_edges),
        "nonmanifold_vertices": int(check.nonmanifold_vertices),
        "bbox_mm": [b.tolist() for b in extent(v)] if v.size else None,
    }
