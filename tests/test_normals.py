"""Gradient normals against analytic sphere normals (issue 8: mean error under 2 degrees)."""
from __future__ import annotations

import numpy as np

import phantoms as P
from mcube.model import Volume
from mcube.stages.extract import extract_surface
from mcube.mesh.normals import gradient_normals, mesh_normals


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


def test_vertex_normals_only_for_formats_that_store_them(tmp_path, monkeypatch):
    """STL (facet normals from the winding) and 3MF store no vertex normals: none are computed."""
    from pathlib import Path

    import mcube.mesh.normals as normals
    from mcube.job import run_extract
    from mcube.options import ExtractOptions

    calls = []
    real = normals.mesh_normals
    monkeypatch.setattr(normals, "mesh_normals", lambda m: calls.append(m.n_faces) or real(m))
    sample = Path(__file__).resolve().parents[1] / "sample_data" / "ct_phantom.nii.gz"
    for ext, expect in ((".stl", 0), (".3mf", 0), (".ply", 1)):
        calls.clear()
        run_extract(sample, tmp_path / f"m{ext}", ExtractOptions(iso=300, smooth=0, decimate=0),
                    report=tmp_path / f"m{ext}.json")
        assert len(calls) == expect, ext
    ply = (tmp_path / "m.ply").read_bytes()
    assert b"property float nx" in ply
