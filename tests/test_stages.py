"""Mesh post-processing stages: connected components and cleanup, Taubin on real CT.

Taubin's own tests are in test_smooth.py, decimation's in test_decimate.py,
shared meshes and measuring helpers in meshes.py. Geometry comes from
analytic phantoms on anisotropic/oblique grids, so every number below is
compared with a closed-form value or an independent measurement.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import shared_path
from meshes import closed_manifold, mask_mesh, sdf_mesh, vol
from phantoms import rotation, sphere_sdf
from mcube.model import Mesh
from mcube.stages import clean, smooth
from mcube.stages.extract import extract_surface
from mcube.mesh.topology import degenerate_faces, edge_stats, face_components


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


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
# real CT (decimation: tests/test_decimate.py)
# ----------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.slow
def test_real_ct_bone_smoothing():
    """ct-pancreas at iso 300 (spine, ribs, pelvis): Taubin smoothing keeps the volume.

    (Its decimation is tested in tests/test_decimate.py.)
    """
    from mcube.io.load import load_volume

    v = load_volume(shared_path("ct-pancreas", "series"))
    m = extract_surface(v, 300)
    s = smooth.taubin(m)
    assert abs(vol(s) / vol(m) - 1) < 0.01


def test_compiled_any_corner_and_grow_match_numpy():
    """topology.any_corner / grow take a compiled pass from 100 k faces: the same answers."""
    from mcube.mesh import topology

    rng = np.random.default_rng(3)
    n = 60_000
    f = rng.integers(0, n, size=(150_000, 3))
    mask = rng.random(n) < 0.01
    before = mask.copy()
    ref = mask[f[:, 0]] | mask[f[:, 1]] | mask[f[:, 2]]
    assert np.array_equal(topology.any_corner(mask, f), ref)
    assert np.array_equal(topology.any_corner(mask, f[:1000]), ref[:1000])  # (numpy below the threshold)
    grown = mask.copy()
    for _ in range(2):
        touching = grown[f[:, 0]] | grown[f[:, 1]] | grown[f[:, 2]]
        grown[f[touching].ravel()] = True
    out = topology.grow(mask, f, 2)
    assert np.array_equal(out, grown) and not np.array_equal(out, mask)
    assert np.array_equal(mask, before)  # (the input is not changed in place)
    assert np.array_equal(topology.grow(mask, f.astype(np.int32), 2), grown)


# ----------------------------------------------------------------------------
# the C kernels of the cleanup against plain numpy
# ----------------------------------------------------------------------------


def _random_soup(rng, nv=300, nf=900, scale=10.0, offset=0.0):
    V = rng.normal(scale=scale, size=(nv, 3)) + offset
    F = rng.integers(0, nv, size=(nf, 3))
    F[:20, 1] = F[:20, 0]  # index-degenerate faces
    V[F[20:30, 2]] = (V[F[20:30, 0]] + V[F[20:30, 1]]) / 2  # collinear (zero-area) faces
    return V, F


@pytest.mark.parametrize("offset", [0.0, 1e9])
def test_component_volumes_match_numpy(offset):
    rng = np.random.default_rng(7)
    V, F = _random_soup(rng, offset=offset)
    n = 6
    lab = rng.integers(0, n - 1, size=F.shape[0])  # the last component has no face
    want = np.zeros(n)
    for q in range(n - 1):
        f = F[lab == q]
        c = V[f].reshape(-1, 3).mean(axis=0)
        a, b, d = V[f[:, 0]] - c, V[f[:, 1]] - c, V[f[:, 2]] - c
        want[q] = np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6
    got = clean.component_volumes(V, F, lab, n)
    # 1e9 mm from the origin the coordinates carry ~1e-7 mm: centred, the volumes keep ~6 digits
    # (uncentred triple products would be off by ~1e11 mm³)
    rtol = 1e-9 if offset == 0 else 1e-5
    assert np.allclose(got, want, rtol=rtol, atol=rtol * np.abs(want).max()) and got[-1] == 0.0
    assert clean.component_volumes(V, F[:0], lab[:0], 0).size == 0
    one = clean.component_volumes(V, F[40:41], np.zeros(1, np.int64), 1)  # a lone triangle: its cone from its centroid
    assert one[0] == pytest.approx(0.0, abs=1e-9 * (1 + offset))


def _crossings_reference(P, V, F, axis):
    """Brute force over every point and triangle, the same strict-inside rule."""
    u, v = (axis + 1) % 3, (axis + 2) % 3
    count = np.zeros(len(P), np.int64)
    for i, j, k in F:
        a, b, c = V[i], V[j], V[k]
        area = (b[u] - a[u]) * (c[v] - a[v]) - (b[v] - a[v]) * (c[u] - a[u])
        if area == 0.0:
            continue
        pu, pv = P[:, u], P[:, v]
        e0 = (b[u] - a[u]) * (pv - a[v]) - (b[v] - a[v]) * (pu - a[u])
        e1 = (c[u] - b[u]) * (pv - b[v]) - (c[v] - b[v]) * (pu - b[u])
        e2 = (a[u] - c[u]) * (pv - c[v]) - (a[v] - c[v]) * (pu - c[u])
        inside = ((e0 > 0) & (e1 > 0) & (e2 > 0)) | ((e0 < 0) & (e1 < 0) & (e2 < 0))
        w = (e1 * a[axis] + e2 * b[axis] + e0 * c[axis]) / area
        count += inside & (w > P[:, axis])
    return count


def test_ray_crossings_match_brute_force():
    rng = np.random.default_rng(11)
    V, F = _random_soup(rng, nv=200, nf=400)
    P = rng.normal(scale=8.0, size=(500, 3))
    P[:50, 1] = np.round(P[:50, 1])  # ties in the sorted coordinate
    V[:40, 1] = np.round(V[:40, 1])
    for ax in range(3):
        assert np.array_equal(clean.ray_crossings(P, V, F, ax), _crossings_reference(P, V, F, ax))
    assert clean.ray_crossings(P[:0], V, F, 0).size == 0
    assert not clean.ray_crossings(P, V, F[:0], 2).any()
    assert not clean.points_inside(P[:0], V, F).size


def test_shell_stats_match_numpy():
    rng = np.random.default_rng(5)
    V, F = _random_soup(rng)
    F[100:110] = F[100]  # equal areas: the lowest face index wins
    n = 5
    lab = np.sort(rng.integers(0, n, size=F.shape[0]))
    lab[100:110] = lab[100]
    lo, hi, first = clean._shell_stats(V, F, lab, n)
    corners = V[F]
    want_lo, want_hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    np.minimum.at(want_lo, lab, corners.min(axis=1))
    np.maximum.at(want_hi, lab, corners.max(axis=1))
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    area = np.einsum("ij,ij->i", cr, cr)
    order = np.lexsort((-area, lab))
    want_first = order[np.searchsorted(lab[order], np.arange(n))]
    assert np.array_equal(lo, want_lo) and np.array_equal(hi, want_hi) and np.array_equal(first, want_first)
    # a component of ten copies of its largest face: the first copy
    big = np.full(F.shape[0], 0)
    F2 = np.vstack([F[:5], np.repeat(F[5:6] * 0 + [[0, 1, 2]], 10, axis=0)])
    V2 = V.copy()
    V2[:3] = [[0, 0, 0], [100, 0, 0], [0, 100, 0]]
    assert clean._shell_stats(V2, F2, big[:len(F2)], 1)[2][0] == 5
