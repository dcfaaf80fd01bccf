"""Gradient normals against analytic sphere normals (issue 8: mean error under 2 degrees)."""
from __future__ import annotations

import numpy as np
import pytest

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


def _numpy_vertex_normals(V, F):
    """The plain-numpy definition: cross products summed per vertex in face order, then unit length."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    vn = np.stack([np.bincount(F.ravel(), weights=np.repeat(fn[:, c], 3), minlength=len(V)) for c in range(3)], 1)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)


def test_vertex_normals_equal_numpy_and_handle_edge_cases():
    from mcube.mesh.normals import vertex_normals

    rng = np.random.default_rng(2)
    V = rng.normal(scale=30.0, size=(500, 3)) + [1e6, -2e5, 3e3]
    F = rng.integers(0, 480, size=(1500, 3))  # 20 unused vertices: zero normals
    F[:10, 2] = F[:10, 1]  # zero-area faces add nothing
    got = vertex_normals(V, F)
    assert np.array_equal(got, _numpy_vertex_normals(V, F))
    assert not got[480:].any()
    assert np.array_equal(vertex_normals(V, F.astype(np.int32)), got)
    assert vertex_normals(V, F[:0]).shape == (500, 3) and not vertex_normals(V, F[:0]).any()
    assert vertex_normals(V[:0], F[:0]).shape == (0, 3)
    tri = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0]])
    assert np.array_equal(vertex_normals(tri, [[0, 1, 2]]), [[0, 0, 1.0]] * 3)
    deg = vertex_normals(tri, [[0, 1, 1]])
    assert not deg.any()
    nan = np.vstack([tri, [[np.nan, 0, 0]]])
    out = vertex_normals(nan, [[0, 1, 2], [0, 1, 3]])
    assert not out[[0, 1, 3]].any() and np.array_equal(out[2], [0, 0, 1.0])  # a NaN in the ring: zero, not NaN


def test_mesh_normals_and_signed_volume_equal_numpy():
    from mcube.mesh.measure import signed_volume
    from mcube.model import Mesh

    rng = np.random.default_rng(4)
    V = rng.normal(scale=5.0, size=(200, 3)) + 400.0
    F = rng.integers(0, 200, size=(600, 3))
    assert np.array_equal(mesh_normals(Mesh(V, F)), _numpy_vertex_normals(V, F))
    o = V.mean(axis=0)
    a, b, c = V[F[:, 0]] - o, V[F[:, 1]] - o, V[F[:, 2]] - o
    want = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert signed_volume(V, F) == pytest.approx(want, rel=1e-12)
    assert signed_volume(V, F[:0]) == 0.0
    assert signed_volume(V, F[:1]) == pytest.approx(np.dot(a[0], np.cross(b[0], c[0])) / 6, rel=1e-12)
