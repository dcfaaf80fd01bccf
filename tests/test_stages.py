"""Mesh post-processing stages: components, Taubin smoothing, tear-free decimation.

Geometry comes from analytic phantoms on anisotropic/oblique grids, so every
number below is compared with a closed-form value or an independent
measurement (brute-force point-to-triangle distances written here).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from conftest import shared_path
from phantoms import (
    centered_affine,
    rotation,
    sphere_sdf,
    torus_area,
    torus_sdf,
    torus_volume,
    world_grid,
)
from mcube.errors import UsageError
from mcube.model import Mesh, Volume
from mcube.stages import clean, decimate as dec, smooth
from mcube.stages.extract import extract_surface
from mcube.stages.measure import signed_volume, surface_area
from mcube.topology import degenerate_faces, edge_stats, face_components, nonmanifold_vertices


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


def closed_manifold(mesh: Mesh) -> bool:
    es = edge_stats(mesh.faces, mesh.n_vertices)
    return (es.closed and es.edge_manifold and es.oriented
            and nonmanifold_vertices(mesh.faces, mesh.n_vertices) == 0)


def vol(mesh):
    return signed_volume(mesh.vertices, mesh.faces)


def area(mesh):
    return surface_area(mesh.vertices, mesh.faces)


def mask_mesh(mask_fn, shape, spacing, center, rot=None):
    a = centered_affine(shape, spacing, center, rot=rot)
    mask = mask_fn(world_grid(shape, a)).astype(np.uint8)
    return extract_surface(Volume(mask, a, kind="mask"))


def sdf_mesh(field_fn, shape, spacing, center, rot=None):
    a = centered_affine(shape, spacing, center, rot=rot)
    return extract_surface(Volume(field_fn(world_grid(shape, a)).astype(np.float32), a, kind="distance"))


def _tri_d2(P, A, B, C):
    """Brute-force squared point-triangle distance (Ericson), broadcasting - independent of mcube."""
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = P - B
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = P - C
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(all="ignore"):
        den = va + vb + vc
        q = A + ab * (vb / den)[..., None] + ac * (vc / den)[..., None]
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None], B + (C - B) * t[..., None], q)
        t = d2 / (d2 - d6)
        q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], A + ac * t[..., None], q)
        t = d1 / (d1 - d3)
        q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], A + ab * t[..., None], q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], C, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], B, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], A, q)
    return ((P - q) ** 2).sum(-1)


def capped_distance(P, mesh, cap):
    """Exact point-to-mesh distance where it is <= ``cap`` (else inf), by brute force on nearby faces.

    A face with a point within ``cap`` of p has its centroid within
    ``cap + R`` of p (R: largest centroid-to-corner distance), so the ball
    query cannot miss it.
    """
    from scipy.spatial import cKDTree

    V, F = mesh.vertices, mesh.faces
    tri = V[F]
    cen = tri.mean(axis=1)
    R = np.linalg.norm(tri - cen[:, None], axis=2).max()
    near = cKDTree(cen).query_ball_point(P, cap + R)
    out = np.full(len(P), np.inf)
    for i, fs in enumerate(near):
        if fs:
            t = tri[fs]
            d = np.sqrt(_tri_d2(P[i][None], t[:, 0], t[:, 1], t[:, 2]).min())
            out[i] = d if d <= cap else np.inf
    return out


def random_surface_points(mesh, n, rng):
    V, F = mesh.vertices, mesh.faces
    w = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    f = rng.choice(len(F), n, p=w / w.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    u, v, t = 1 - r1, r1 * (1 - r2), r1 * r2
    return V[F[f, 0]] * u[:, None] + V[F[f, 1]] * v[:, None] + V[F[f, 2]] * t[:, None]


def ct_like_bone(seed=0) -> Volume:
    """int16 'CT' of a wavy cortical tube with end plates, a marrow cavity, a 1.2 mm fin and noise.

    At iso 300 its surface has an outer shell, marrow walls, a thin fin and
    ~1100 noise specks: the cases that make plain quadric decimation tear.
    """
    shape, sp = (72, 72, 48), (0.7, 0.7, 1.0)
    a = centered_affine(shape, sp, (12, -30, 100), rot=rotation(10, 5, 20))
    p = world_grid(shape, a) - np.array([12.0, -30.0, 100.0])
    r = np.hypot(p[..., 0], p[..., 1])
    R = 14 + 1.5 * np.sin(p[..., 2] / 4.0)
    cortex = (r < R) & (r > R - 2.5) & (np.abs(p[..., 2]) < 20)
    plates = (r < R) & (np.abs(np.abs(p[..., 2]) - 19) < 1.2)
    fin = (np.abs(p[..., 1]) < 0.6) & (p[..., 0] > R) & (p[..., 0] < R + 8) & (np.abs(p[..., 2]) < 15)
    hu = np.where(cortex | plates | fin, 1200.0, np.where(r < R, 150.0, 0.0))
    hu = ndimage.gaussian_filter(hu, 0.8) + np.random.default_rng(seed).normal(0, 90, shape)
    return Volume(np.round(hu).astype(np.int16), a)


@pytest.fixture(scope="module")
def bone_mesh():
    return extract_surface(ct_like_bone(), 300)


@pytest.fixture(scope="module")
def terraced_sphere():
    """Binary-mask sphere, r = 15 voxels in-plane, anisotropic 0.7 x 0.7 x 1.2 mm, oblique grid."""
    R = 15 * 0.7
    c = (5.0, -7.0, 20.0)
    m = mask_mesh(lambda x: sphere_sdf(x, c, R) < 0, (38, 38, 24), (0.7, 0.7, 1.2), c, rot=rotation(0, 0, 17))
    return m, R, np.asarray(c)


# ----------------------------------------------------------------------------
# components
# ----------------------------------------------------------------------------


SPHERES = [((0.0, 0.0, 0.0), 8.0), ((22.0, 0.0, 0.0), 5.0), ((0.0, 18.0, 5.0), 1.3)]


def _spheres(which=(0, 1, 2)):
    fn = lambda x: np.any([sphere_sdf(x, *SPHERES[i]) < 0 for i in which], axis=0)
    return mask_mesh(fn, (50, 40, 26), (0.9, 0.9, 1.0), (9.0, 5.0, 2.0))


def _two_spheres_and_speck():
    return _spheres()


def test_component_volumes_match_each_body_alone():
    m = _two_spheres_and_speck()
    c = clean.components(m)
    assert c["n"] == 3
    v = np.sort(c["volumes"])[::-1]
    alone = [vol(_spheres((i,))) for i in range(3)]  # the same voxels, meshed one body at a time
    assert np.allclose(v, alone, rtol=1e-9)
    # and near the analytic balls (binary masks at ~9 and ~5 voxels radius)
    assert v[0] == pytest.approx(4 / 3 * math.pi * 8**3, rel=0.02)
    assert v[1] == pytest.approx(4 / 3 * math.pi * 5**3, rel=0.05)
    assert v.sum() == pytest.approx(vol(m), rel=1e-9)  # per-component sum = whole-mesh divergence theorem
    assert np.all(c["parent"] == -1)


def test_keep_largest_and_min_volume():
    m = _two_spheres_and_speck()
    big = clean.remove_components(m, keep_largest=True)
    assert face_components(big.faces, big.n_vertices)[0] == 1
    assert vol(big) == pytest.approx(vol(_spheres((0,))), rel=1e-9)
    assert closed_manifold(big)
    no_speck = clean.remove_components(m, min_volume_mm3=50.0)  # speck ~ 9 mm³, small sphere ~ 524 mm³
    assert face_components(no_speck.faces, no_speck.n_vertices)[0] == 2
    assert vol(no_speck) == pytest.approx(vol(_spheres((0, 1))), rel=1e-9)
    assert clean.remove_components(m, min_volume_mm3=1e6).is_empty
    assert clean.remove_components(m) is m  # nothing asked: untouched


def test_hollow_sphere_keeps_its_cavity_wall():
    """Outer r=10 with a cavity r=6, a ball r=2.5 loose in the cavity, a speck outside."""
    c = np.array([3.0, -4.0, 8.0])
    fn = lambda x: (((sphere_sdf(x, c, 10) < 0) & (sphere_sdf(x, c, 6) > 0))
                    | (sphere_sdf(x, c, 2.5) < 0) | (sphere_sdf(x, c + [0, 15, 0], 1.4) < 0))
    m = mask_mesh(fn, (34, 44, 30), (0.8, 0.8, 0.9), c + [0, 3, 0], rot=rotation(5, 0, 30))
    comp = clean.components(m)
    assert comp["n"] == 4
    cav = np.flatnonzero(comp["volumes"] < 0)
    assert cav.size == 1
    assert comp["volumes"][cav[0]] == pytest.approx(-4 / 3 * math.pi * 6**3, rel=0.02)
    outer = np.argmax(comp["volumes"])
    assert comp["parent"][cav[0]] == outer  # grouped with the shell that encloses it, not the ball inside it
    kept = clean.remove_components(m, keep_largest=True)
    assert face_components(kept.faces, kept.n_vertices)[0] == 2  # outer wall + cavity wall
    assert vol(kept) == pytest.approx(4 / 3 * math.pi * (10**3 - 6**3), rel=0.015)
    assert closed_manifold(kept)
    # min_volume above the cavity's |volume| (905 mm³) still keeps the cavity: it is judged with its shell
    big_only = clean.remove_components(m, min_volume_mm3=1000.0)
    assert vol(big_only) == pytest.approx(vol(kept), rel=1e-12)


def test_points_inside_matches_analytic_sphere():
    m = sdf_mesh(lambda x: sphere_sdf(x, (1, 2, 3), 9.0), (30, 30, 30), (0.8, 0.8, 0.8), (1, 2, 3))
    rng = np.random.default_rng(3)
    p = rng.uniform(-12, 12, (4000, 3)) + [1, 2, 3]
    r = np.linalg.norm(p - [1, 2, 3], axis=1)
    far = np.abs(r - 9.0) > 0.2  # the MC surface is within ~0.05 mm of the sphere
    got = clean.points_inside(p[far], m.vertices, m.faces)
    assert np.array_equal(got, r[far] < 9.0)


def test_drop_degenerate_repairs_needle_cap_and_double_wall():
    m = sdf_mesh(lambda x: sphere_sdf(x, (0, 0, 0), 6.0), (18, 18, 18), (1.0, 1.0, 1.0), (0, 0, 0))
    V, F = m.vertices.copy(), m.faces.copy()
    v0 = vol(m)
    # Cap: split edge (a, b) of face 0 at its midpoint on one side only, closing with a zero-area (b, mid, a).
    a, b, c = F[0]
    mid = V.shape[0]
    V = np.vstack([V, (V[a] + V[b]) / 2])
    F = np.vstack([F[1:], [[a, mid, c], [mid, b, c], [b, mid, a]]])
    # Needle: split edge (p, q) of another face at a point coinciding with p, on both sides.
    i = 10
    p_, q_, r_ = F[i]
    twin = np.flatnonzero(np.any((F == q_), 1) & np.any((F == p_), 1))
    twin = twin[twin != i][0]
    s_ = [x for x in F[twin] if x not in (p_, q_)][0]
    nid = V.shape[0]
    V = np.vstack([V, V[p_]])
    keep = np.ones(len(F), bool)
    keep[[i, twin]] = False
    F = np.vstack([F[keep], [[p_, nid, r_], [nid, q_, r_], [q_, nid, s_], [nid, p_, s_]]])
    broken = Mesh(V, F, label=3, name="x", color=(1, 2, 3))
    assert closed_manifold(broken)  # topologically fine, geometrically degenerate
    assert degenerate_faces(broken.vertices, broken.faces).sum() == 3  # cap + two needles
    fixed = clean.drop_degenerate(broken)
    assert closed_manifold(fixed)
    assert degenerate_faces(fixed.vertices, fixed.faces).sum() == 0
    assert vol(fixed) == pytest.approx(v0, rel=1e-9)
    assert fixed.n_faces == m.n_faces + 2  # the needles merge away; the cap's split edge keeps its two new faces
    assert (fixed.label, fixed.name, fixed.color) == (3, "x", (1, 2, 3))


def _box_triangles(idx, pts):
    """12 outward triangles of the hexahedron with corner ids ``idx[x, y, z]``."""
    tris = []
    for ax in range(3):
        for side in (0, 1):
            q = np.moveaxis(idx, ax, 0)[side]
            quad = [q[0, 0], q[1, 0], q[1, 1], q[0, 1]]
            for t in ([quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]):
                n = np.cross(pts[t[1]] - pts[t[0]], pts[t[2]] - pts[t[0]])
                out = pts[t].mean(0) - pts[idx.ravel()].mean(0)
                tris.append(t if n @ out > 0 else t[::-1])
    return tris


def test_drop_degenerate_cancels_an_internal_double_wall():
    """Two cubes glued on a face: the shared square appears twice, opposite-wound; both copies go."""
    g = np.stack(np.meshgrid(np.arange(3), np.arange(2), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    pts = g * [1.5, 2.0, 2.5] + [100.0, -50.0, 20.0]
    ids = np.arange(12).reshape(3, 2, 2)
    F = np.array(_box_triangles(ids[:2], pts) + _box_triangles(ids[1:], pts))
    two = Mesh(pts, F)
    assert edge_stats(two.faces, two.n_vertices).nonmanifold_edges == 5  # the glued square's rim and diagonal
    fixed = clean.drop_degenerate(two)
    assert fixed.n_faces == 20 and closed_manifold(fixed)
    assert vol(fixed) == pytest.approx(2 * 1.5 * 2.0 * 2.5, rel=1e-12)


# ----------------------------------------------------------------------------
# Taubin smoothing
# ----------------------------------------------------------------------------


def test_mu_from_pass_band():
    mu = smooth.mu_from_pass_band(0.5, 0.1)
    assert 1 / 0.5 + 1 / mu == pytest.approx(0.1)
    assert mu == pytest.approx(-0.526316, abs=1e-6)
    with pytest.raises(UsageError):
        smooth.mu_from_pass_band(0.5, 2.5)


def test_taubin_default_keeps_volume_and_fixes_terracing(terraced_sphere):
    m, R, c = terraced_sphere
    V0, A0 = 4 / 3 * math.pi * R**3, 4 * math.pi * R**2
    raw_area_err = area(m) / A0 - 1
    assert raw_area_err > 0.08  # terracing, as the field notes measured
    s = smooth.taubin(m)
    assert abs(vol(s) / V0 - 1) < 0.01
    assert abs(vol(s) / vol(m) - 1) < 0.01
    area_err = abs(area(s) / A0 - 1)
    assert area_err < 0.03 and area_err < raw_area_err / 3  # measured: 11.3 % -> 2.1 %
    # radii closer to R: the staircase is flattened, not just shrunk
    rad = lambda mm: np.linalg.norm(mm.vertices - c, axis=1)
    assert np.std(rad(s)) < 0.6 * np.std(rad(m))  # measured 0.116 vs 0.202 mm
    assert closed_manifold(s) and np.array_equal(s.faces, m.faces)


def test_taubin_iteration_is_one_lambda_and_one_mu_pass(terraced_sphere):
    """Our n iterations equal trimesh's filter_taubin with 2n passes (same umbrella operator)."""
    import trimesh
    from trimesh.smoothing import filter_taubin

    m = terraced_sphere[0]
    mu = smooth.mu_from_pass_band(0.5, 0.1)
    ours = smooth.taubin(m, 3, lamb=0.5, mu=mu)
    tm = trimesh.Trimesh(m.vertices.copy(), m.faces.copy(), process=False)
    filter_taubin(tm, lamb=0.5, nu=-mu, iterations=6)
    assert np.abs(ours.vertices - tm.vertices).max() < 1e-9


def test_taubin_on_ct_like_bone_keeps_volume(bone_mesh):
    s = smooth.taubin(bone_mesh)
    assert abs(vol(s) / vol(bone_mesh) - 1) < 0.01
    assert area(s) < area(bone_mesh)  # noise and terraces removed
    assert np.isfinite(s.vertices).all()


def test_taubin_holds_open_boundary_fixed(terraced_sphere):
    m = terraced_sphere[0]
    cz = np.median(m.vertices[:, 2])
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] < cz  # a bowl: the lower half
    bowl = clean._subset(m, keep)
    rim = smooth.boundary_vertex_mask(bowl.faces, bowl.n_vertices)
    assert rim.sum() > 20
    s = smooth.taubin(bowl, 10)
    assert np.array_equal(s.vertices[rim], bowl.vertices[rim])
    assert not np.allclose(s.vertices[~rim], bowl.vertices[~rim])


def test_taubin_rejects_bad_parameters(terraced_sphere):
    m = terraced_sphere[0]
    with pytest.raises(UsageError):
        smooth.taubin(m, -1)
    with pytest.raises(UsageError):
        smooth.taubin(m, 5, mu=-0.3)  # |mu| must exceed lambda
    with pytest.raises(UsageError):
        smooth.taubin(m, 5, lamb=1.5)
    assert smooth.taubin(m, 0) is m


# ----------------------------------------------------------------------------
# decimation
# ----------------------------------------------------------------------------


def _thin_plate():
    """A 40 x 30 mm plate 1.6 mm thick (about two voxels) with rounded rim, oblique grid."""
    def fn(x):
        p = x - [0.0, 0.0, 0.0]
        q = np.abs(p) - [20.0, 15.0, 0.8]
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    return sdf_mesh(fn, (56, 44, 12), (0.8, 0.8, 0.8), (0, 0, 0), rot=rotation(20, 10, 0))


DECIMATION_CASES = {
    "sphere": lambda: sdf_mesh(lambda x: sphere_sdf(x, (4, 5, 6), 12.0), (34, 34, 24), (0.8, 0.8, 1.1), (4, 5, 6)),
    "torus": lambda: sdf_mesh(lambda x: torus_sdf(x, (0, 0, 0), 15.0, 5.0), (52, 52, 40), (0.8, 0.8, 0.9), (0, 0, 0),
                              rot=rotation(30, 0, 10)),
    "thin_plate": _thin_plate,
}


@pytest.mark.parametrize("case", list(DECIMATION_CASES))
def test_decimate_90_percent_closed_manifold_and_volume(case):
    m = DECIMATION_CASES[case]()
    res = dec.decimate(m, reduction=0.9)
    out = res.mesh
    assert closed_manifold(out)
    assert out.n_faces == pytest.approx(0.1 * m.n_faces, rel=0.02)
    assert res.reduction == pytest.approx(1 - out.n_faces / m.n_faces)
    assert abs(vol(out) / vol(m) - 1) < 0.01
    assert face_components(out.faces, out.n_vertices)[0] == face_components(m.faces, m.n_vertices)[0]
    if case == "torus":
        assert vol(out) == pytest.approx(torus_volume(15, 5), rel=0.015)
        assert area(out) == pytest.approx(torus_area(15, 5), rel=0.015)


def test_decimate_ct_like_bone_never_tears(bone_mesh):
    import fast_simplification

    m = bone_mesh
    assert closed_manifold(m)
    # The failure this stage exists for: plain fast-simplification pinches this surface.
    p, f = fast_simplification.simplify(m.vertices, m.faces, 0.9)
    es = edge_stats(f, len(p))
    assert es.nonmanifold_edges + nonmanifold_vertices(f, len(p)) > 0
    n_comp = face_components(m.faces, m.n_vertices)[0]
    assert n_comp > 1000  # noise specks
    for red in (0.5, 0.9):
        res = dec.decimate(m, reduction=red)
        out = res.mesh
        assert closed_manifold(out), red
        assert face_components(out.faces, out.n_vertices)[0] == n_comp  # no speck vanished or fused
        assert abs(vol(out) / vol(m) - 1) < 0.01
        assert res.skipped_collapses > 0
    # At 90 % the ~1100 specks, each at least a tetrahedron, hold 4 faces apiece: said, not hidden.
    counts = np.bincount(face_components(out.faces, out.n_vertices)[1])
    assert out.n_faces <= 0.1 * m.n_faces * 1.01 + 4 * np.count_nonzero(counts == 4)
    assert "specks are down to 4 faces" in res.warnings[0]
    # Without the specks the target is met.
    body = clean.remove_components(m, min_volume_mm3=5.0)
    res = dec.decimate(body, reduction=0.9)
    assert closed_manifold(res.mesh) and res.warnings == []
    assert res.mesh.n_faces == pytest.approx(0.1 * body.n_faces, rel=0.01)
    assert abs(vol(res.mesh) / vol(body) - 1) < 0.01


def test_decimate_replay_reproduces_fast_simplification_when_nothing_is_refused():
    """On a sphere, the replay accepts every collapse: vertices land where fast-simplification puts them."""
    import fast_simplification

    m = DECIMATION_CASES["sphere"]()
    c = m.vertices.mean(axis=0)
    target = m.n_faces // 2
    p, f = fast_simplification.simplify(m.vertices - c, m.faces, target_count=target)
    res = dec.decimate(m, target_faces=target)
    assert res.skipped_collapses == 0 and res.mesh.n_faces == f.shape[0]
    assert np.abs(np.sort(res.mesh.vertices - c, axis=0) - np.sort(p, axis=0)).max() < 1e-9


def test_decimate_max_error_is_respected():
    m = sdf_mesh(lambda x: torus_sdf(x, (0, 0, 0), 12.0, 4.5), (40, 40, 14), (0.8, 0.8, 0.9), (0, 0, 0))
    tol = 0.25
    res = dec.decimate(m, max_error_mm=tol)
    out = res.mesh
    assert closed_manifold(out)
    assert res.max_error_mm <= tol
    assert res.reduction > 0.7  # a torus at 0.8 mm voxels carries little detail
    rng = np.random.default_rng(7)
    d_out = capped_distance(np.vstack([random_surface_points(out, 3000, rng), out.vertices]), m, tol)
    d_in = capped_distance(np.vstack([random_surface_points(m, 3000, rng), m.vertices]), out, tol)
    worst = max(d_out.max(), d_in.max())
    assert worst <= tol  # every sample found a face within the tolerance
    assert worst > 0.6 * tol  # and the budget was used (measured 0.22 of 0.25 mm)
    # combined with a face target, the stricter of the two wins
    res2 = dec.decimate(m, reduction=0.5, max_error_mm=tol)
    assert res2.mesh.n_faces == pytest.approx(0.5 * m.n_faces, rel=0.01)


def test_decimate_never_returns_a_broken_mesh(monkeypatch):
    """If a round ever produced a torn mesh, the last valid one is returned (with a warning)."""
    m = DECIMATION_CASES["sphere"]()
    real = dec._one_round

    def tearing_round(*args, **kw):
        state, refused = real(*args, **kw)
        state.F = state.F[1:]  # a hole
        return state, refused

    monkeypatch.setattr(dec, "_one_round", tearing_round)
    res = dec.decimate(m, reduction=0.8)
    assert closed_manifold(res.mesh)
    assert res.mesh.n_faces == m.n_faces
    assert any("stopped at 0.0%" in w for w in res.warnings)


def test_decimate_open_and_nonmanifold_input_gets_no_worse():
    m = DECIMATION_CASES["sphere"]()
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] < 8.0  # cut the cap off: an open bowl
    bowl = clean._subset(m, keep)
    es0 = edge_stats(bowl.faces, bowl.n_vertices)
    res = dec.decimate(bowl, reduction=0.7)
    es = edge_stats(res.mesh.faces, res.mesh.n_vertices)
    assert es.boundary_edges <= es0.boundary_edges and es.nonmanifold_edges == 0 and es.oriented
    assert nonmanifold_vertices(res.mesh.faces, res.mesh.n_vertices) == 0
    assert any("not closed" in w for w in res.warnings)
    assert res.mesh.n_faces < 0.4 * bowl.n_faces


def test_decimate_carries_identity_and_rejects_bad_values():
    m = DECIMATION_CASES["sphere"]().copy_with(label=7, name="liver", color=(200, 10, 10), space="RAS")
    out = dec.decimate(m, reduction=0.5).mesh
    assert (out.label, out.name, out.color, out.space) == (7, "liver", (200, 10, 10), "RAS")
    assert dec.decimate(m).mesh.n_faces == m.n_faces  # nothing asked: nothing removed
    for bad in (dict(reduction=1.0), dict(reduction=-0.1), dict(target_faces=2), dict(max_error_mm=0.0)):
        with pytest.raises(UsageError):
            dec.decimate(m, **bad)


@pytest.mark.shared
@pytest.mark.slow
def test_real_ct_bone_decimation_and_smoothing():
    """ct-pancreas at iso 300 (spine, ribs, pelvis): smooth + decimate 90 %, closed and manifold."""
    from mcube.io.load import load_volume

    v = load_volume(shared_path("ct-pancreas", "series"))
    m = extract_surface(v, 300)
    s = smooth.taubin(m)
    assert abs(vol(s) / vol(m) - 1) < 0.01
    res = dec.decimate(s, reduction=0.9)
    out = res.mesh
    assert closed_manifold(out)
    assert out.n_faces <= 0.1 * m.n_faces * 1.01 + 2
    assert abs(vol(out) / vol(s) - 1) < 0.015
