"""Surface deviation: exact point-to-mesh distances, trustworthy sampling, known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

import phantoms as P
from mcube.model import Mesh, Volume
from mcube.stages.deviation import deviation_details, point_mesh_distance, surface_deviation
from mcube.stages.extract import extract_surface

CENTER = np.array([12.3, -31.7, 104.2])


def icosphere(subdiv=4, radius=20.0, center=CENTER):
    import trimesh

    s = trimesh.creation.icosphere(subdiv, radius=radius)
    return Mesh(s.vertices + center, s.faces)


def brute_force_distance(points, v, f):
    """Independent reference: plane projection when it falls inside the face,
    otherwise the nearest of the three edges as segments (no Voronoi regions)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        h = np.einsum("ij,ij->i", p - a, n)
        q = p - h[:, None] * n
        # Barycentric signs of the projection by sub-triangle orientations.
        s1 = np.einsum("ij,ij->i", np.cross(b - a, q - a), n)
        s2 = np.einsum("ij,ij->i", np.cross(c - b, q - b), n)
        s3 = np.einsum("ij,ij->i", np.cross(a - c, q - c), n)
        inside = (s1 >= 0) & (s2 >= 0) & (s3 >= 0)
        best = np.where(inside, np.abs(h), np.inf)
        for x, y in ((a, b), (b, c), (c, a)):
            e = y - x
            t = np.clip(np.einsum("ij,ij->i", p - x, e) / np.einsum("ij,ij->i", e, e), 0, 1)
            best = np.minimum(best, np.linalg.norm(p - (x + t[:, None] * e), axis=1))
        out[i] = best.min()
    return out


def test_point_mesh_distance_matches_brute_force():
    rng = np.random.default_rng(5)
    m = icosphere(2, 10.0)
    v = m.vertices + rng.normal(scale=0.8, size=m.vertices.shape)  # bumpy: non-convex, varied faces
    pts = CENTER + rng.normal(scale=9.0, size=(400, 3))  # inside, near and outside the surface
    got = point_mesh_distance(pts, v, m.faces)
    want = brute_force_distance(pts, v, m.faces)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert got.min() < 0.5 and got.max() > 10  # the sample really spans near and far


def test_scaled_sphere_known_answer():
    r = 20.0
    a = icosphere(4, r)
    b = a.copy_with(vertices=CENTER + 1.01 * (a.vertices - CENTER))
    d = deviation_details(a, b)
    # B's vertices sit 0.01 r outside A's vertices along the radius (the radial
    # direction lies in a convex inscribed polyhedron's normal cone): the maximum.
    assert d.max_mm == pytest.approx(0.01 * r, rel=1e-9)
    assert d.max_b_to_a == pytest.approx(0.01 * r, rel=1e-9)
    # Inside B, A's points are 0.01 x (their face's plane distance) from B: between
    # 0.01 x inradius of the faces and 0.01 r.
    fa = a.faces
    nrm = np.cross(a.vertices[fa[:, 1]] - a.vertices[fa[:, 0]], a.vertices[fa[:, 2]] - a.vertices[fa[:, 0]])
    plane_d = np.einsum("ij,ij->i", a.vertices[fa[:, 0]] - CENTER, nrm / np.linalg.norm(nrm, axis=1)[:, None])
    assert 0.01 * plane_d.min() - 1e-9 <= d.mean_a_to_b <= 0.01 * r
    assert d.mean_mm == pytest.approx(0.01 * plane_d.mean(), rel=0.01)
    assert surface_deviation(a, b) == pytest.approx((d.max_mm, d.mean_mm))


def test_identical_meshes_deviate_by_zero():
    m = icosphere(3)
    dmax, dmean = surface_deviation(m, m)
    assert 0.0 <= dmean <= dmax < 1e-12  # lattice points are interpolated: rounding only


def test_normal_bump_known_answer():
    # A fine sphere and the same mesh with a smooth bump pushed out along the normals.
    r, height, width = 20.0, 0.5, 6.0
    a = icosphere(5, r)
    u = (a.vertices - CENTER) / r
    pole = np.array([0.0, 0.0, 1.0])
    geo = r * np.arccos(np.clip(u @ pole, -1, 1))  # geodesic distance from the pole, mm
    bump = height * np.exp(-0.5 * (geo / width) ** 2)
    b = a.copy_with(vertices=a.vertices + bump[:, None] * u)
    d = deviation_details(a, b)
    # Apex: 0.5 mm straight out (the bump is flat there); elsewhere less.
    assert d.max_mm == pytest.approx(height, rel=0.01)
    # Mean: the bump's area integral over the surface's area (slopes <= 0.05 rad
    # make the normal offset and the distance agree to 0.1 %). On the sphere,
    # with e(t) the bump profile at polar angle t: a->b weights by the sphere's
    # area, b->a by the bumped surface's, (1 + h e / r)^2 larger.
    t = np.linspace(0, math.pi, 20001)
    e = np.exp(-0.5 * (r * t / width) ** 2)
    want_ab = height * np.trapezoid(e * np.sin(t), t) / 2.0
    w = (1 + height * e / r) ** 2
    want_ba = height * np.trapezoid(e * w * np.sin(t), t) / np.trapezoid(w * np.sin(t), t)
    assert d.mean_a_to_b == pytest.approx(want_ab, rel=0.01)
    assert d.mean_b_to_a == pytest.approx(want_ba, rel=0.01)


def test_sampling_bound_holds_against_dense_reference():
    # The Lipschitz argument: true max - estimate <= covering radius. Reference:
    # a dense lattice (spacing 0.05 mm) on a small, coarse mesh vs a bumpy one.
    rng = np.random.default_rng(2)
    coarse = icosphere(1, 8.0)
    fine = icosphere(3, 8.0)
    fine = fine.copy_with(vertices=fine.vertices + rng.normal(scale=0.15, size=fine.vertices.shape))
    d = deviation_details(coarse, fine, samples_per_mm2=0.5)
    assert d.covering_radius_mm == pytest.approx(1 / math.sqrt(0.5) / math.sqrt(3))
    dense = deviation_details(coarse, fine, samples_per_mm2=400.0)
    assert dense.max_mm - d.covering_radius_mm <= d.max_mm <= dense.max_mm + 1e-12
    # The mean has no such bound; it converges with the spacing (measured: -5.5 %
    # at 0.5 samples/mm^2, -3.5 % at the default, -1.4 % at 16, -0.3 % at 100).
    assert d.mean_mm == pytest.approx(dense.mean_mm, rel=0.08)
    assert deviation_details(coarse, fine).mean_mm == pytest.approx(dense.mean_mm, rel=0.05)
    assert deviation_details(coarse, fine, samples_per_mm2=16).mean_mm == pytest.approx(dense.mean_mm, rel=0.02)


def test_raw_vs_smoothed_marching_cubes():
    # The pipeline's use: raw MC of a mask vs a smoothed copy; the deviation is
    # sub-voxel and both directions are reported.
    from mcube.stages.hollow import _taubin

    shape = (40, 40, 40)
    aff = P.centered_affine(shape, (0.9, 0.9, 1.1), CENTER + 0.3, P.rotation(10, 20, 30))
    vol = Volume((P.sphere_sdf(P.world_grid(shape, aff), CENTER, 14.0) < 0).astype(np.uint8), aff, kind="mask")
    raw = extract_surface(vol)
    smooth = raw.copy_with(vertices=_taubin(raw.vertices, raw.faces, iterations=10))
    d = deviation_details(smooth, raw)
    moved = np.linalg.norm(smooth.vertices - raw.vertices, axis=1)
    # Vertices move at most this much, and the deviation can be no larger.
    assert 0.05 < d.max_mm <= moved.max() + 1e-9 < 1.1
    assert 0.01 < d.mean_mm < d.max_mm


def test_max_samples_is_respected():
    a, b = icosphere(4), icosphere(3)
    d = deviation_details(a, b, samples_per_mm2=100.0, max_samples=20_000)
    assert d.samples <= 2 * 20_000 + a.n_vertices + b.n_vertices
    assert d.covering_radius_mm > 1 / math.sqrt(100.0) / math.sqrt(3)


def test_bad_input():
    m = icosphere(1)
    with pytest.raises(ValueError):
        surface_deviation(m, Mesh(np.zeros((0, 3)), np.zeros((0, 3), int)))
    with pytest.raises(ValueError):
        surface_deviation(m, m, samples_per_mm2=0.0)
