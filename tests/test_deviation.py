"""Surface deviation: exact point-to-mesh distances, trustworthy sampling, known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

import phantoms as P
from mcube.model import Mesh, Volume
from mcube.mesh.deviation import deviation_details, point_mesh_distance, surface_deviation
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
    from mcube.stages.smooth import taubin

    shape = (40, 40, 40)
    aff = P.centered_affine(shape, (0.9, 0.9, 1.1), CENTER + 0.3, P.rotation(10, 20, 30))
    vol = Volume((P.sphere_sdf(P.world_grid(shape, aff), CENTER, 14.0) < 0).astype(np.uint8), aff, kind="mask")
    raw = extract_surface(vol)
    smooth = taubin(raw, 10, lamb=0.5, mu=-0.53)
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


# ----------------------------------------------------------------------------
# the hashed-grid search (issue #6): both paths exact, order does not matter
# ----------------------------------------------------------------------------


def test_far_points_take_the_bvh_path_exactly():
    from mcube.mesh import deviation as dev

    rng = np.random.default_rng(11)
    m = icosphere(3, 10.0)
    v = m.vertices + rng.normal(scale=0.3, size=m.vertices.shape)
    f = np.asarray(m.faces, dtype=np.int64)
    u = rng.normal(size=(300, 3))
    near = CENTER + u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(8.5, 11.5, size=(300, 1))
    far = CENTER + 400.0 * rng.normal(size=(50, 3)) / 1.7  # hundreds of cells away
    grid = dev.TriangleGrid(v, f, dev.face_stats(v, f)[0])
    got_near = grid.distances(near)
    assert grid._bvh is None  # all answered by the grid
    got = grid.distances(np.vstack([near, far]))
    assert grid._bvh is not None  # the far ones went to the BVH
    want = brute_force_distance(np.vstack([near, far]), v, f)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(got[:300], got_near)
    assert got[300:].min() > 50


def test_mesh_of_one_point_and_non_finite_vertices():
    # All faces collapse to one point (zero-size grid cells) ...
    p0 = np.array([1.0, 2.0, 3.0])
    v = np.tile(p0, (3, 1))
    pts = p0 + np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, -2.5]])
    np.testing.assert_allclose(point_mesh_distance(pts, v, [[0, 1, 2]]), [0.0, 5.0, 2.5], atol=1e-15)
    # ... and faces with a non-finite corner are ignored by the deviation.
    a = icosphere(2)
    bad = a.copy_with(vertices=np.vstack([a.vertices, [np.nan, 0, 0]]),
                      faces=np.vstack([a.faces, [[0, 1, a.n_vertices]]]))
    assert surface_deviation(bad, a) == pytest.approx(surface_deviation(a, a), abs=1e-12)


def test_result_does_not_depend_on_vertex_or_face_order():
    rng = np.random.default_rng(3)
    a = icosphere(4, 20.0)
    b = a.copy_with(vertices=a.vertices + rng.normal(scale=0.2, size=a.vertices.shape))
    pv, pf = rng.permutation(b.n_vertices), rng.permutation(b.n_faces)
    inv = np.empty_like(pv)
    inv[pv] = np.arange(pv.size)
    b2 = Mesh(b.vertices[pv], inv[b.faces[pf]])
    d1, d2 = deviation_details(a, b), deviation_details(a, b2)
    assert d1.max_mm == d2.max_mm and d1.samples == d2.samples
    assert d1.mean_mm == pytest.approx(d2.mean_mm, rel=1e-12)
    assert 0.3 < d1.max_mm < 1.5


@pytest.mark.slow
@pytest.mark.shared
def test_grid_equals_bvh_on_real_ct():
    """ct-pancreas bone (848 k faces): the grid search returns the BVH's distances bit for bit."""
    from conftest import shared_path
    from mcube.io.load import load_volume
    from mcube.mesh.bvh import LEAF, TriangleBVH
    from mcube.mesh import deviation as dev

    m = extract_surface(load_volume(shared_path("ct-pancreas", "series")), 300, inside="above", engine="fast")
    v, f = dev._spatial_order(*dev._finite(m))
    rng = np.random.default_rng(0)
    pts = v[rng.choice(len(v), 40_000, replace=False)] + rng.normal(scale=0.5, size=(40_000, 3))
    pts = np.vstack([pts, v.mean(axis=0) + rng.normal(scale=80.0, size=(200, 3))])  # some far ones
    got = point_mesh_distance(pts, m.vertices, m.faces)
    bvh = TriangleBVH(v, f)
    want = np.sqrt(dev._bvh_nearest(pts, v, bvh.faces, bvh.node_box, bvh.log2_leaves, LEAF, np.full(len(pts), np.inf)))
    np.testing.assert_array_equal(got, want)
    assert np.median(got[:40_000]) < 1.0 < got.max()


def test_one_huge_triangle_does_not_blow_up_the_grid():
    # A fine sphere plus one 2 m oblique triangle: binned at the sphere's edge
    # length it would touch ~10^9 cells; the grid coarsens instead.
    from mcube.mesh import deviation as dev

    a = icosphere(4, 20.0)
    big = CENTER + np.array([[-1000.0, -1000.0, -1000.0], [1000.0, -900.0, 1000.0], [0.0, 1000.0, 0.0]])
    v = np.vstack([a.vertices, big])
    f = np.vstack([a.faces, [[a.n_vertices, a.n_vertices + 1, a.n_vertices + 2]]]).astype(np.int64)
    grid = dev.TriangleGrid(v, f, dev.face_stats(v, f)[0])
    assert grid.items.size <= dev._MAX_ITEMS_PER_TRI * (f.shape[0] + 4096)
    rng = np.random.default_rng(4)
    pts = CENTER + rng.normal(scale=25.0, size=(200, 3))
    np.testing.assert_allclose(grid.distances(pts), brute_force_distance(pts, v, f), rtol=1e-12, atol=1e-12)


def test_prepared_reference_gives_the_same_figures():
    """A reference prepared ahead, also in another thread: same numbers, bit for bit."""
    from concurrent.futures import ThreadPoolExecutor

    from mcube.mesh.deviation import PreparedSurface

    pool = ThreadPoolExecutor(2)

    def prepare_in_background(mesh):
        return pool.submit(PreparedSurface, mesh)

    shape = (30, 30, 30)
    aff = P.centered_affine(shape, (1.0, 0.9, 1.3), (0.0, 0.0, 0.0))
    sdf = P.sphere_sdf(P.world_grid(shape, aff), (0.0, 0.0, 0.0), 10.0).astype(np.float32)
    b = extract_surface(Volume(sdf, aff, kind="distance"), 0.0, inside="below")
    a = b.copy_with(vertices=b.vertices * 1.02)  # every point 2 % of its radius out
    plain = deviation_details(a, b)
    ahead = deviation_details(a, b, prepared_b=PreparedSurface(b))
    threaded = deviation_details(a, b, prepared_b=prepare_in_background(b).result())
    both = deviation_details(a, b, prepared_a=prepare_in_background(a).result(), prepared_b=PreparedSurface(b))
    pool.shutdown()
    assert plain == ahead == threaded == both
    # a preparation made for another sample budget still gives that budget's spacing
    small = deviation_details(a, b, max_samples=2000)
    assert deviation_details(a, b, max_samples=2000, prepared_a=PreparedSurface(a)) == small
    assert small.covering_radius_mm > plain.covering_radius_mm
    assert plain.max_mm == pytest.approx(0.2, rel=0.15)


def test_own_order_is_kept_only_when_coherent():
    """A coherent order (a few edge lengths per step) is kept; a shuffled mesh is
    Morton-ordered; the deviation is the same either way."""
    import mcube.mesh.deviation as dev

    def sphere_mesh(radius):
        shape = (60, 60, 60)
        aff = P.centered_affine(shape, (0.8, 0.8, 0.8), CENTER)
        sdf = P.sphere_sdf(P.world_grid(shape, aff), CENTER, radius).astype(np.float32)
        return extract_surface(Volume(sdf, aff, kind="distance"), 0.0, inside="below")

    b = sphere_mesh(20.3)
    v, f = dev._spatial_order(np.ascontiguousarray(sphere_mesh(20.0).vertices),
                              np.ascontiguousarray(sphere_mesh(20.0).faces, dtype=np.int64))
    a = Mesh(v, f)
    assert dev._coherent(v, f)
    kept = dev._spatial_order(v, f)
    assert kept[0] is v and kept[1] is f
    rng = np.random.default_rng(4)
    perm = rng.permutation(len(v))
    shuffled = Mesh(v[perm], np.argsort(perm)[f][rng.permutation(len(f))])
    sv, sf = np.ascontiguousarray(shuffled.vertices), np.ascontiguousarray(shuffled.faces, dtype=np.int64)
    assert not dev._coherent(sv, sf)
    ov, of = dev._spatial_order(sv, sf)
    assert dev._coherent(ov, of) and not np.array_equal(ov, sv)
    d1, d2 = deviation_details(a, b), deviation_details(shuffled, b)
    assert d1.max_mm == pytest.approx(d2.max_mm, abs=1e-12) and d1.mean_mm == pytest.approx(d2.mean_mm, rel=1e-9)


# ----------------------------------------------------------------------------
# the C kernels (native/deviation.c) against plain numpy, and edge cases
# ----------------------------------------------------------------------------


def test_distances_on_edge_case_meshes():
    rng = np.random.default_rng(21)
    # one face
    v = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 2.0, 1.0]]) + CENTER
    f = np.array([[0, 1, 2]])
    pts = CENTER + rng.normal(scale=3.0, size=(300, 3))
    np.testing.assert_allclose(point_mesh_distance(pts, v, f), brute_force_distance(pts, v, f), rtol=1e-12,
                               atol=1e-12)
    # no faces, no points
    assert np.all(point_mesh_distance(pts[:5], v, np.zeros((0, 3), int)) == np.inf)
    assert point_mesh_distance(np.zeros((0, 3)), v, f).shape == (0,)
    # degenerate faces on a closed surface (a repeated corner, three collinear corners
    # along an edge, a point) change nothing: each is an attained distance, never below the surface's
    m = icosphere(2, 10.0)
    sv, sf = m.vertices, np.asarray(m.faces)
    a, b = sf[0, 0], sf[0, 1]
    mid = 0.5 * (sv[a] + sv[b])
    dv = np.vstack([sv, mid])
    df = np.vstack([sf, [[a, b, a], [a, b, len(sv)], [b, b, b]]])
    pts = CENTER + rng.normal(scale=8.0, size=(400, 3))
    want = brute_force_distance(pts, sv, sf)
    np.testing.assert_allclose(point_mesh_distance(pts, dv, df), want, rtol=1e-12, atol=1e-12)
    # huge (but finite) coordinates: the same answers, to the digits the offset leaves
    far = np.array([3e5, -2e5, 4e5])
    got = point_mesh_distance(pts + far, sv + far, sf)
    np.testing.assert_allclose(got, want, atol=1e-7)
    with pytest.raises(ValueError):
        point_mesh_distance(pts, sv, sf + len(sv))


def test_results_do_not_depend_on_the_thread_count():
    from mcube import native

    rng = np.random.default_rng(8)
    a = icosphere(4, 20.0)
    b = a.copy_with(vertices=a.vertices + rng.normal(scale=0.2, size=a.vertices.shape))
    pts = CENTER + rng.normal(scale=30.0, size=(5000, 3))  # near and far (BVH) points
    try:
        runs = []
        for n in (1, 2, 3, 7):
            native.set_threads(n)
            runs.append((deviation_details(a, b), point_mesh_distance(pts, b.vertices, b.faces)))
    finally:
        native.set_threads(None)
    for d, dist in runs[1:]:
        assert d == runs[0][0]
        np.testing.assert_array_equal(dist, runs[0][1])


def test_morton_order_kernels_match_numpy():
    from mcube.mesh import deviation as dev

    rng = np.random.default_rng(9)
    keys = rng.integers(0, 1 << 30, size=5000)
    keys[::7] = keys[0]  # ties: the sort is stable
    np.testing.assert_array_equal(dev._radix_argsort(keys), np.argsort(keys, kind="stable"))
    assert dev._radix_argsort(np.zeros(0, dtype=np.int64)).shape == (0,)

    x = rng.normal(scale=50.0, size=(3000, 3))
    x[5] = [np.nan, 0.0, 0.0]
    lo, inv = dev._morton_frame(x)
    ok = np.isfinite(x).all(axis=1)
    np.testing.assert_array_equal(lo, x[ok].min(axis=0))
    assert inv == pytest.approx(1023.0 / (x[ok].max(axis=0) - x[ok].min(axis=0)).max(), rel=1e-15)
    cells = np.where((x - lo) * inv > 0, np.minimum((x - lo) * inv, 1023), 0)
    cells = np.nan_to_num(cells).astype(np.int64)
    want = np.zeros(len(x), dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            want |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    np.testing.assert_array_equal(dev._morton_keys(x, lo, inv), want)
    assert dev._morton_frame(np.full((2, 3), np.nan))[1] == 1.0

    # renumbering keeps every triangle (corner order included), only the numbers change
    m = icosphere(2)
    v, f = np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces, dtype=np.int64)
    ov, of = dev._spatial_order(v, f)
    assert sorted(map(tuple, ov[of].reshape(-1, 9).round(12))) == sorted(map(tuple, v[f].reshape(-1, 9).round(12)))
    np.testing.assert_array_equal(np.sort(ov, axis=0), np.sort(v, axis=0))


def _spacing_reference(longest, budget):
    """The sampling budget's bisection in plain Python (as the numba kernel had it)."""
    def over(c, h):
        total = 0.0
        for x in c:
            n = max(1.0, math.ceil(x / h))
            total += (n + 1.0) * (n + 2.0) / 2.0 - 3.0
            if total > budget:
                return True
        return False

    lo, hi = 1e-6, float(np.max(longest)) + 1e-6
    if not over(longest, lo):
        return lo
    cand = longest
    while hi / lo > 1.02:
        mid = math.sqrt(lo * hi)
        if not over(cand, mid):
            hi = mid
        else:
            lo = mid
            cand = cand[cand > lo]
    return hi


def test_per_face_kernels_match_numpy():
    from mcube.mesh import deviation as dev

    rng = np.random.default_rng(10)
    v = rng.normal(scale=5.0, size=(60, 3))
    f = rng.integers(0, 60, size=(200, 3))
    f[:3] = [[1, 1, 2], [4, 4, 4], [5, 6, 5]]  # degenerate faces
    longest, first, area = dev.face_stats(v, f)
    e = [np.linalg.norm(v[f[:, (k + 1) % 3]] - v[f[:, k]], axis=1) for k in range(3)]
    np.testing.assert_allclose(longest, np.max(e, axis=0), rtol=1e-15)
    np.testing.assert_allclose(first, e[0], rtol=1e-15)
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    np.testing.assert_allclose(area, 0.5 * np.linalg.norm(cr, axis=1), rtol=1e-12, atol=1e-12)
    assert area[1] == 0 and longest[1] == 0

    for budget in (0, 50, 2000, 10**9):
        assert dev._spacing_for_budget(longest, budget) == _spacing_reference(longest, budget)

    n = rng.integers(1, 6, size=len(f))
    pts, owner = dev.lattice_points(v, f, n)
    want_p, want_o = [], []
    for t in range(len(f)):
        for i in range(n[t] + 1):
            for j in range(n[t] + 1 - i):
                if (i, j) in ((0, 0), (n[t], 0), (0, n[t])):
                    continue
                u, w = i / n[t], j / n[t]
                want_p.append((1.0 - u - w) * v[f[t, 0]] + u * v[f[t, 1]] + w * v[f[t, 2]])
                want_o.append(t)
    np.testing.assert_array_equal(pts, np.array(want_p).reshape(-1, 3))
    np.testing.assert_array_equal(owner, want_o)
    assert dev.lattice_points(v, f, np.ones(len(f), dtype=np.int64))[0].shape == (0, 3)

    dist_v = rng.uniform(size=len(v))
    dist_l = rng.uniform(size=len(pts))
    weighted, total, plain = dev._quadrature(f, n, dist_v, owner, dist_l, area)
    face_mean = (dist_v[f].sum(axis=1) + np.bincount(owner, dist_l, minlength=len(f))) / ((n + 1) * (n + 2) // 2)
    assert weighted == pytest.approx((face_mean * area).sum(), rel=1e-12)
    assert total == pytest.approx(area.sum(), rel=1e-12) and plain == pytest.approx(face_mean.mean(), rel=1e-12)

    tb, lo, hi = dev._triangle_boxes(v, f)
    np.testing.assert_array_equal(tb, np.hstack([v[f].min(axis=1), v[f].max(axis=1)]))
    np.testing.assert_array_equal(lo, v[f].reshape(-1, 3).min(axis=0))
    np.testing.assert_array_equal(hi, v[f].reshape(-1, 3).max(axis=0))


def test_grid_lists_every_triangle_in_every_cell_its_box_touches():
    from mcube.mesh import deviation as dev

    rng = np.random.default_rng(12)
    m = icosphere(2, 10.0)
    v = np.ascontiguousarray(m.vertices + rng.normal(scale=0.5, size=m.vertices.shape))
    f = np.ascontiguousarray(m.faces, dtype=np.int64)
    g = dev.TriangleGrid(v, f, dev.face_stats(v, f)[0])
    eps = 1e-9 * g.cell
    cells = {}
    for t in range(len(f)):
        c0 = np.clip(np.floor((g.tri_box[t, :3] - eps - g.origin) / g.cell), 0, g.dims - 1).astype(int)
        c1 = np.clip(np.floor((g.tri_box[t, 3:] + eps - g.origin) / g.cell), 0, g.dims - 1).astype(int)
        for ix in range(c0[0], c1[0] + 1):
            for iy in range(c0[1], c1[1] + 1):
                for iz in range(c0[2], c1[2] + 1):
                    cells.setdefault((ix, iy, iz), []).append(t)
    assert g.items.size == sum(len(x) for x in cells.values())
    _, d1, d2 = (g.dims + 3) >> 2
    for (ix, iy, iz), want in cells.items():
        slot = g.blockmap[((ix >> 2) * d1 + (iy >> 2)) * d2 + (iz >> 2)]
        b = (int(slot) << 6) | ((ix & 3) << 4) | ((iy & 3) << 2) | (iz & 3)
        assert list(g.items[g.start[b]:g.start[b + 1]]) == want
