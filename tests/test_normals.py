"""Gradient normals against analytic sphere normals (issue 8: mean error under 2 degrees)."""
from __future__ import annotations

import numpy as np

import phantoms as P
from mcube.model import Volume
from mcube.stages.extract import extract_surface
from mcube.stages.normals import gradient_normals, mesh_normals


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1, 1)))


def test_gradient_normals_match_sphere_on_oblique_anisotropic_grid():
    center = np.array([5.0, -7.0, 30.0])
    shape = (48, 40, 30)
    a = P.centered_affine(shape, (0.8, 1.0, 1.4), center, P.rotation(25, -10, 40) @ np.diag([1, -1, 1]))
    # A smooth intensity blob (CT-like: object brighter than background).
    r = np.linalg.norm(P.world_grid(shape, a) - center, axis=-1)
    data = (1000.0 / (1.0 + np.exp((r - 14.0) / 1.5)) - 500.0).astype(np.float32)
    vol = Volume(data, a)
    mesh = extract_surface(vol, 0.0)
    truth = P_unit = (mesh.vertices - center) / np.linalg.norm(mesh.vertices - center, axis=1, keepdims=True)
    g = gradient_normals(mesh, vol, inside="above")
    err = _angles_deg(g, truth)
    assert err.mean() < 2.0, err.mean()
    assert np.percentile(err, 99) < 6.0
    # Inside-below fields (SDF): outward is up the gradient.
    sdf = Volume((r - 14.0).astype(np.float32), a, kind="distance")
    m2 = extract_surface(sdf)
    t2 = (m2.vertices - center) / np.linalg.norm(m2.vertices - center, axis=1, keepdims=True)
    assert _angles_deg(gradient_normals(m2, sdf, inside="below"), t2).mean() < 2.0
    # Facet-based normals are outward too, but less accurate than the gradient on a coarse grid.
    assert _angles_deg(mesh_normals(mesh), truth).mean() < 5.0
