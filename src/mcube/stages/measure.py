"""Measurements of a mesh: volume (divergence theorem), area, bounding box."""
from __future__ import annotations

import numpy as np

from ..model import Mesh


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume in mm³ (positive for an outward closed mesh).

    Coordinates are taken relative to the centroid first: patient-space meshes
    sit hundreds of mm from the origin, and the triple products would
    otherwise lose digits to cancellation.
    """
    if faces.size == 0:
        return 0.0
    v = vertices - vertices.mean(axis=0)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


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


def measure(mesh: Mesh) -> dict:
    """Headline figures for the report; see README "Report keys"."""
    from ..topology import edge_stats, face_components, nonmanifold_vertices

    v, f = mesh.vertices, mesh.faces
    es = edge_stats(f, mesh.n_vertices)
    ncomp = face_components(f, mesh.n_vertices)[0]
    nm_v = nonmanifold_vertices(f, mesh.n_vertices) if f.size else 0
    vol = signed_volume(v, f)
    return {
        "volume_mm3": vol,
        "volume_ml": vol / 1000.0,
        "surface_area_mm2": surface_area(v, f),
        "faces": mesh.n_faces,
        "vertices": mesh.n_vertices,
        "components": ncomp,
        "watertight": bool(es.closed and es.edge_manifold and f.size > 0),
        "manifold": bool(es.edge_manifold and es.oriented and nm_v == 0 and f.size > 0),
        "boundary_edges": es.boundary_edges,
        "nonmanifold_edges": es.nonmanifold_edges,
        "nonmanifold_vertices": nm_v,
        "bbox_mm": [v.min(axis=0).tolist(), v.max(axis=0).tolist()] if v.size else None,
    }
